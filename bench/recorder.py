"""The MCAP recorder under load: sustained message rate without drops, and what recording
costs a training loop.

1. **Rate.** A publisher process sends real C172 ``State`` records (``C172Env.telemetry()``,
   about 1 KB of JSON each) on 16 instance keys, through an embedded router in this process,
   at each offered rate for ``--seconds`` (``max``: as fast as it can). The recorder runs in
   this process as ``skybridge record`` and ``--record`` run it (Foxglove channels included)
   and writes a real zstd MCAP file. Reported: what was sent, received and written per
   second, drops (queue full) and messages lost on the way (sent - received), and how long
   the writer needed after the last message to have everything on disk.
2. **Training.** A lockstep ``RemoteVectorEnv`` of ``--envs`` C172s on a bridge process,
   stepped with random actions, stands in for training (the agent's trainer does not exist
   yet: this measures the stepping loop only, the worst case, with no policy update to
   dilute the cost). Rounds alternate: without a subscriber; with a subscriber that does
   nothing (the bridge then builds and publishes a ``State`` per instance and step, which is
   what any subscriber costs); and with ``recording(env.bus.session, path)`` on the loop's
   own session (what ``--record`` does). Ratios are medians of the per-round ratios.

    python bench/recorder.py [--rates 25000 50000 max] [--seconds 4] [--envs 16] [--rounds 5]
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
import time
from contextlib import ExitStack
from pathlib import Path

import numpy as np

from bridge.client import RemoteVectorEnv
from bridge.session import open_session
from recordings.inspect import inspect_recording
from recordings.recorder import Recorder, recording

KEYS = 16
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


def start_bridge(router: str, name: str, count: int) -> subprocess.Popen:
    command = [sys.executable, "-m", "sim.cli", "bridge", "--count", str(count), "--name", name]
    return subprocess.Popen(
        [*command, "--connect", router], stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL
    )


def steps_per_s(envs: RemoteVectorEnv, actions: np.ndarray, seconds: float) -> float:
    steps, start = 0, time.perf_counter()
    while time.perf_counter() - start < seconds:
        for action in actions:
            envs.step(action)
            steps += 1
    return steps / (time.perf_counter() - start)


def training_run(router: str, n: int, rounds: int, seconds: float, folder: Path) -> dict:
    """Rounds of: no subscriber; a subscriber that does nothing (what the bridge pays to
    publish ``State`` for anyone); ``--record``. Medians of the ratios to the first."""
    envs = RemoteVectorEnv("c172", n, connect=[router], bridges=["bench-rec"], discover_timeout=60)
    envs.reset(seed=0)
    rng = np.random.default_rng(0)
    actions = rng.uniform(-0.3, 0.3, size=(64, n, 4)).astype(np.float32)
    steps_per_s(envs, actions, 0.5)  # warm up
    session = envs.bus.session
    rates: dict[str, list[float]] = {"without": [], "subscriber": [], "with": []}
    written = dropped = 0
    for k in range(rounds):
        rates["without"].append(steps_per_s(envs, actions, seconds))
        subscriber = session.declare_subscriber("skybridge/**", lambda sample: None)
        time.sleep(0.2)  # the bridge sees the subscriber and starts publishing State
        rates["subscriber"].append(steps_per_s(envs, actions, seconds))
        subscriber.undeclare()
        path = folder / f"train-{k}.mcap"
        with recording(session, path) as recorder:
            time.sleep(0.2)
            rates["with"].append(steps_per_s(envs, actions, seconds))
        stats = recorder.stats()
        written += stats.written
        dropped += stats.dropped
        path.unlink()
    envs.close()
    base = rates["without"]
    return {
        **{name: statistics.median(r) * n for name, r in rates.items()},
        "ratio": statistics.median(w / b for w, b in zip(rates["with"], base, strict=True)),
        "ratios": [w / b for w, b in zip(rates["with"], base, strict=True)],
        "subscriber_ratio": statistics.median(
            s / b for s, b in zip(rates["subscriber"], base, strict=True)
        ),
        "written": written,
        "dropped": dropped,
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
    parser.add_argument("--train-seconds", type=float, default=2.0, help="per loop per round")
    parser.add_argument("--router", default="tcp/127.0.0.1:17518", help="where the router listens")
    args = parser.parse_args()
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
        bridge = start_bridge(args.router, "bench-rec", args.envs)
        stack.callback(bridge.wait, 10)
        stack.callback(bridge.terminate)
        t = training_run(args.router, args.envs, args.rounds, args.train_seconds, folder)
        print(
            f"training stand-in: lockstep RemoteVectorEnv, N={args.envs}, random actions, "
            f"{args.rounds} alternating rounds x {args.train_seconds:g} s"
        )
        print(f"  without --record      : {t['without']:>9.0f} env-steps/s")
        print(
            f"  bare subscriber       : {t['subscriber']:>9.0f} env-steps/s "
            f"(ratio {t['subscriber_ratio']:.3f}: the bridge publishing State at every step)"
        )
        print(f"  with --record         : {t['with']:>9.0f} env-steps/s")
        print(
            f"  ratio with / without  : {t['ratio']:>9.3f} (rounds: "
            + " ".join(f"{r:.3f}" for r in t["ratios"])
            + f"); recorded {t['written']} messages, {t['dropped']} dropped"
        )


if __name__ == "__main__":
    main()
