"""The MCAP recorder under load: sustained message rate without drops, and what recording
costs a training loop.

1. **Rate.** A publisher process sends real C172 ``State`` records (``C172Env.telemetry()``,
   about 1 KB of JSON each) on 16 instance keys, through an embedded router in this process,
   at each offered rate for ``--seconds`` (``max``: as fast as it can). The recorder runs in
   this process as ``skybridge record`` and ``--record`` run it (Foxglove channels included)
   and writes a real zstd MCAP file. Reported: what was sent, received and written per
   second, drops (queue full) and messages lost on the way (sent - received), and how long
   the writer needed after the last message to have everything on disk.
2. **Training.** Real training: PPO (``agent.trainer.Trainer``, ``make_config("ppo",
   num_envs=--envs)``, the C172 observation bounds and progress shaping, torch on one thread)
   on a lockstep ``RemoteVectorEnv`` of ``--envs`` C172s hosted by a ``skybridge bridge
   --sim c172:hold`` process. Rounds of ``--updates`` updates alternate: without a recorder;
   with ``skybridge record`` in its own process, as a user runs it beside training (started
   before the round, stopped with SIGTERM after it); and with ``recording(session, path)``
   on the trainer's own session (what ``--record`` does). Reported: every round's env steps
   per second (rollouts and updates together), the medians, and the medians of the per-round
   ratios to the round without, so noise on a shared machine shows.

    python bench/recorder.py [--rates 25000 50000 max] [--seconds 4] [--envs 16] [--rounds 5]
                             [--updates 6]
"""

from __future__ import annotations

import argparse
import json
import os
import re
import statistics
import subprocess
import sys
import tempfile
import time
from contextlib import ExitStack
from pathlib import Path

import torch
from hosts import start_bridge

from agent.sims import C172_OBSERVATION_BOUNDS, c172_progress
from agent.trainer import Trainer, make_config
from bridge.client import RemoteVectorEnv
from bridge.session import open_session
from recordings.inspect import inspect_recording
from recordings.recorder import Recorder, recording

KEYS = 16
SUBSCRIBE_S = 0.5  # for a new subscriber to reach the bridge before a round starts
VARIANTS = ("without", "process", "in_process")
LABELS = {"without": "without", "process": "skybridge record", "in_process": "in-process --record"}
PUBLISHER = """
import json, sys, time
import zenoh
from bridge.protocol import State, encode
from bridge.session import open_session
from sim.c172 import C172Env

router, rate, seconds, keys = sys.argv[1], float(sys.argv[2]), float(sys.argv[3]), int(sys.argv[4])
env = C172Env("hold"); env.reset(seed=0); telemetry = env.telemetry(); env.close()
session = open_session(connect=[router])
pubs = [session.declare_publisher(f"skybridge/c172/bench/{i}/state",
        congestion_control=zenoh.CongestionControl.BLOCK) for i in range(keys)]
while not all(p.matching_status.matching for p in pubs):
    time.sleep(0.01)
time.sleep(0.3)
sent, start = 0, time.perf_counter()
while (elapsed := time.perf_counter() - start) < seconds:
    due = elapsed * rate if rate > 0 else sent + 1000  # max: check the clock every 1000
    while sent < due:
        i = sent % keys
        telemetry["time_s"] = (sent // keys) * 0.1
        pubs[i].put(encode(State("bench", i, 1, sent // keys, False, time.time_ns(), telemetry)))
        sent += 1
    if rate > 0:
        time.sleep(0.0005)
print(json.dumps({"sent": sent, "seconds": time.perf_counter() - start, "bytes": len(encode(
    State("bench", 0, 1, 0, False, time.time_ns(), telemetry)))}))
session.close()
"""


def rate_run(router: str, rate: float, seconds: float, folder: Path) -> dict[str, float]:
    session = open_session(connect=[router])
    path = folder / f"rate-{int(rate)}.mcap"
    recorder = Recorder(session, path).start()
    publisher = subprocess.run(
        [sys.executable, "-c", PUBLISHER, router, str(rate), str(seconds), str(KEYS)],
        capture_output=True,
        text=True,
        timeout=seconds + 120,
        check=True,
    )
    sent = json.loads(publisher.stdout)
    done = time.perf_counter()
    deadline = done + 60
    while recorder.stats().received < sent["sent"] and time.perf_counter() < deadline:
        time.sleep(0.01)  # the last messages are on their way
    stats = recorder.close()
    drain_s = time.perf_counter() - done
    session.close()
    found = inspect_recording(path)
    on_disk = sum(t.messages for t in found.topics if t.source == "bus")
    result = {
        "offered": rate,
        "sent_per_s": sent["sent"] / sent["seconds"],
        "received": stats.received,
        "written": stats.written,
        "on_disk": on_disk,
        "dropped": stats.dropped,
        "lost": sent["sent"] - stats.received,
        "drain_s": drain_s,
        "bytes": sent["bytes"],
        "mb": path.stat().st_size / 1e6,
    }
    path.unlink()
    return result


class RecordProcess:
    """``skybridge record`` in its own process, as a user runs it beside training."""

    def __init__(self, router: str, path: Path) -> None:
        self.log = path.with_suffix(".log")
        command = [sys.executable, "-m", "sim.cli", "record", "-o", str(path)]
        with open(self.log, "w") as log:
            self.process = subprocess.Popen(
                [*command, "--connect", router], stdout=subprocess.PIPE, stderr=log, text=True
            )
        deadline = time.monotonic() + 60
        while "recording " not in self.log.read_text():  # its first line: it has subscribed
            if self.process.poll() is not None or time.monotonic() > deadline:
                raise RuntimeError(f"skybridge record did not start: {self.log.read_text()}")
            time.sleep(0.05)
        time.sleep(SUBSCRIBE_S)  # the bridge sees the subscriber and starts publishing State

    def close(self) -> tuple[int, int]:
        """SIGTERM (the file is finished); the messages it wrote and dropped."""
        self.process.terminate()
        out, _ = self.process.communicate(timeout=60)
        found = re.search(r"recorded (\d+) messages .*?, (\d+) dropped", out)
        if self.process.returncode != 0 or found is None:
            raise RuntimeError(f"skybridge record failed: {out} {self.log.read_text()}")
        return int(found[1]), int(found[2])


def train_rate(trainer: Trainer, updates: int) -> float:
    """Env steps per second over ``updates`` PPO updates (rollouts and updates together)."""
    start_step, start = trainer.global_step, time.perf_counter()
    trainer.train(start_step + updates * trainer.config.batch_size)
    return (trainer.global_step - start_step) / (time.perf_counter() - start)


def training_run(router: str, n: int, rounds: int, updates: int, folder: Path) -> dict:
    """Rounds of PPO training: without a recorder; with ``skybridge record`` in its own
    process; with ``recording(session, path)`` in the trainer's process (``--record``)."""
    envs = RemoteVectorEnv("c172", n, connect=[router], bridges=["bench-rec"], discover_timeout=60)
    trainer = Trainer(
        envs,
        "ppo",
        make_config("ppo", num_envs=n),
        seed=0,
        observation_bounds=C172_OBSERVATION_BOUNDS,
        shaping=c172_progress,
    )
    train_rate(trainer, 1)  # warm up: the first reset, torch's first passes
    rates: dict[str, list[float]] = {name: [] for name in VARIANTS}
    written = dict.fromkeys(VARIANTS, 0)
    dropped = dict.fromkeys(VARIANTS, 0)
    for k in range(rounds):
        rates["without"].append(train_rate(trainer, updates))
        recorder = RecordProcess(router, folder / f"process-{k}.mcap")
        try:
            rates["process"].append(train_rate(trainer, updates))
        finally:
            counts = recorder.close()
        written["process"] += counts[0]
        dropped["process"] += counts[1]
        with recording(envs.bus.session, folder / f"inproc-{k}.mcap") as in_process:
            time.sleep(SUBSCRIBE_S)
            rates["in_process"].append(train_rate(trainer, updates))
        stats = in_process.stats()
        written["in_process"] += stats.written
        dropped["in_process"] += stats.dropped
        for path in folder.glob("*-*.mcap"):
            path.unlink()
    envs.close()
    base = rates["without"]
    ratios = {
        name: [r / b for r, b in zip(rates[name], base, strict=True)]
        for name in VARIANTS
        if name != "without"
    }
    return {
        "rates": rates,
        "median": {name: statistics.median(r) for name, r in rates.items()},
        "ratios": ratios,
        "ratio": {name: statistics.median(r) for name, r in ratios.items()},
        "written": written,
        "dropped": dropped,
        "batch": trainer.config.batch_size,
    }


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument(
        "--rates", nargs="+", default=["25000", "50000", "max"], help="offered msg/s, or max"
    )
    parser.add_argument("--seconds", type=float, default=4.0, help="per rate run")
    parser.add_argument("--envs", type=int, default=16)
    parser.add_argument("--rounds", type=int, default=5)
    parser.add_argument("--updates", type=int, default=6, help="PPO updates per round")
    parser.add_argument("--router", default="tcp/127.0.0.1:17518", help="where the router listens")
    args = parser.parse_args()
    torch.set_num_threads(1)  # as the trainer's CLI runs; the cores are the bridge's too
    with ExitStack() as stack:
        folder = Path(stack.enter_context(tempfile.TemporaryDirectory(prefix="bench-rec-")))
        router = open_session("router", connect=[], listen=[args.router])
        stack.callback(router.close)
        print(
            f"recorder: State messages on {KEYS} keys, publisher in another process, embedded "
            f"router, TCP loopback, {os.cpu_count()} cores, {args.seconds:g} s per rate"
        )
        header = ("offered/s", "sent/s", "received", "written", "dropped", "lost", "drain s")
        print("{:>10} {:>9} {:>9} {:>9} {:>8} {:>6} {:>8}  file".format(*header))
        for rate in args.rates:
            offered = 0.0 if rate == "max" else float(rate)
            r = rate_run(args.router, offered, args.seconds, folder)
            label = "max" if offered == 0 else f"{offered:.0f}"
            print(
                f"{label:>10} {r['sent_per_s']:>9.0f} {r['received']:>9} {r['written']:>9} "
                f"{r['dropped']:>8} {r['lost']:>6} {r['drain_s']:>8.2f}  "
                f"{r['mb']:.1f} MB ({r['bytes']} B per message, {r['on_disk']} on disk)"
            )
        bridge = start_bridge(args.router, "bench-rec", args.envs, "--sim", "c172:hold")
        stack.callback(bridge.wait, 10)
        stack.callback(bridge.terminate)
        t = training_run(args.router, args.envs, args.rounds, args.updates, folder)
        print(
            f"training: PPO (agent.trainer.Trainer) on a lockstep RemoteVectorEnv of "
            f"{args.envs} C172s, bridge in another process, torch on 1 thread; "
            f"{args.rounds} alternating rounds x {args.updates} updates x {t['batch']} env steps"
        )
        print("  per round, env-steps/s: " + " | ".join(LABELS[name] for name in VARIANTS))
        for k, row in enumerate(zip(*(t["rates"][name] for name in VARIANTS), strict=True)):
            print(f"    round {k + 1}: " + " ".join(f"{rate:>9.0f}" for rate in row))
        print(f"  without a recorder      : {t['median']['without']:>9.0f} env-steps/s (median)")
        for name in VARIANTS[1:]:
            print(
                f"  {LABELS[name]:<24}: {t['median'][name]:>9.0f} env-steps/s, "
                f"recorded {t['written'][name]} messages in all, {t['dropped'][name]} dropped"
            )
        for name in VARIANTS[1:]:
            print(
                f"  ratio with / without    : {t['ratio'][name]:>9.3f} {LABELS[name]} (rounds: "
                + " ".join(f"{r:.3f}" for r in t["ratios"][name])
                + ")"
            )


if __name__ == "__main__":
    main()
