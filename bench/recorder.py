"""The MCAP recorder under load: sustained message rate without drops, and what recording
costs a training loop.

1. **Rate.** A publisher process sends ``States`` messages of one real C172 ``State`` each
   (``C172Env.telemetry()``, about 1 KB of JSON) on the ``state`` keys of 16 bridges, through
   an embedded router in this process, at each offered rate for ``--seconds`` (``max``: as
   fast as it can). The recorder (:class:`recordings.recorder.Recorder`, what ``skybridge
   record`` runs, Foxglove channels included) runs in this process and writes a real zstd
   MCAP file. Reported: what was sent, received and written per second, drops (queue full)
   and messages lost on the way (sent - received), and how long the writer needed after the
   last message to have everything on disk.
2. **Training.** Real training: PPO (``agent.trainer.Trainer``, ``make_config("ppo",
   num_envs=--envs)``, the C172 observation bounds and progress shaping, torch on one thread)
   on a lockstep ``RemoteVectorEnv`` of ``--envs`` C172s hosted by a ``skybridge bridge
   --sim c172:hold`` process, in three variants: without a recorder; with the recorder that
   ``--record`` starts (``recordings.process.recording_process``: ``skybridge record`` in a
   child process, started before the slot, finished with SIGTERM after it); and with a
   subscriber process that receives the same messages and does nothing with them, which
   splits what the bus costs (the bridge builds a ``State`` per aircraft and step, and sends
   them in one ``States`` message per step, once anyone subscribes) from what recording them
   costs; and with the live Foxglove server (``skybridge foxglove`` in a process of its own)
   serving one real Foxglove client (``tests/foxglove_client.js --count-only``, Foxglove's
   ``@foxglove/ws-protocol`` on Node, which ``make test`` installs) subscribed to the bridge's
   ``state`` channel and the first aircraft's derived ``location``; the CPU seconds the server
   and the client used while their slots trained are reported beside. Each round runs every
   variant once, in an order that rotates from round to round,
   and every variant trains ``--updates`` updates from the same point (weights, optimiser,
   random state, seeded resets of the envs), so all do the very same work and a difference
   between them is the variant's alone; the rotating order spreads any drift of the machine
   over all of them instead of charging it to the variant that always runs last. The bench
   checks that every slot ended with the same weights (recording changes nothing the trainer
   sees). Reported: every round's env steps per second (rollouts and updates together, the
   slot's first reset left out), the medians, and the median of the per-round ratios, so
   noise on a shared machine shows.

    python bench/recorder.py [--rates 25000 50000 max] [--seconds 4] [--envs 16] [--rounds 15]
                             [--updates 3]
"""

from __future__ import annotations

import argparse
import copy
import json
import os
import socket
import statistics
import subprocess
import sys
import tempfile
import time
from collections.abc import Iterator
from contextlib import ExitStack, contextmanager
from pathlib import Path
from typing import Any

import torch
import zenoh
from hosts import start_bridge

from agent.agent_sims import C172_OBSERVATION_BOUNDS, c172_progress
from agent.trainer import Trainer, make_config
from bridge.client import RemoteVectorEnv
from bridge.health import alive_tokens
from bridge.protocol import DEFAULT_PREFIX as PREFIX
from bridge.session import open_session
from recordings.inspect import inspect_recording
from recordings.process import recording_process
from recordings.recorder import Recorder

KEYS = 16
PUBLISHER = """
import json, sys, time
import zenoh
from bridge.protocol import State, States, encode
from bridge.session import open_session
from sim.c172 import C172Env

router, rate, seconds, keys = sys.argv[1], float(sys.argv[2]), float(sys.argv[3]), int(sys.argv[4])
env = C172Env("hold"); env.reset(seed=0); telemetry = env.telemetry(); env.close()
session = open_session(connect=[router])
pubs = [session.declare_publisher(f"skybridge/c172/bench-{i}/state",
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
        state = State(f"bench-{i}", 0, 1, sent // keys, False, time.time_ns(), telemetry)
        pubs[i].put(encode(States(f"bench-{i}", time.time_ns(), [state])))
        sent += 1
    if rate > 0:
        time.sleep(0.0005)
state = State("bench-0", 0, 1, 0, False, time.time_ns(), telemetry)
size = len(encode(States("bench-0", time.time_ns(), [state])))
print(json.dumps({"sent": sent, "seconds": time.perf_counter() - start, "bytes": size}))
session.close()
"""
# Receives everything under the prefix and does nothing with it; says "ready" on stdout once
# subscribed, stops at the end of stdin.
NULL_SUBSCRIBER = """
import sys
from bridge.session import open_session

session = open_session(connect=[sys.argv[1]])
subscriber = session.declare_subscriber(sys.argv[2] + "/**", lambda sample: None)
print("ready", flush=True)
sys.stdin.read()
subscriber.undeclare()
session.close()
"""


@contextmanager
def null_subscriber(router: str, session: zenoh.Session) -> Iterator[None]:
    """:data:`NULL_SUBSCRIBER` in a process, for the duration of the block, which starts once
    its subscription reaches ``session``."""
    process = subprocess.Popen(
        [sys.executable, "-c", NULL_SUBSCRIBER, router, PREFIX],
        stdin=subprocess.PIPE,
        stdout=subprocess.PIPE,
        text=True,
    )
    probe = session.declare_publisher(f"{PREFIX}/bench/probe")
    try:
        if process.stdout.readline().strip() != "ready":
            raise RuntimeError("the null subscriber did not start")
        deadline = time.monotonic() + 30
        while not probe.matching_status.matching:
            if time.monotonic() > deadline:
                raise RuntimeError("the null subscriber did not reach the bus in 30 s")
            time.sleep(0.01)
        yield
    finally:
        probe.undeclare()
        process.communicate("", timeout=30)


@contextmanager
def live_foxglove(router: str, session: zenoh.Session, out: Path) -> Iterator[dict[str, float]]:
    """``skybridge foxglove`` and a Foxglove client subscribed to the bench bridge's state and
    its first aircraft's location, for the block; the client's counts go to ``out``. Yields a
    dict that holds, after the block, the CPU seconds each process used."""
    port = free_port()
    server = subprocess.Popen(
        [sys.executable, "-m", "skybridge", "foxglove", "--port", str(port), "--connect", router],
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
    )
    client = None
    try:
        if not alive_tokens(session, f"{PREFIX}/service/foxglove/foxglove", timeout=30.0):
            raise RuntimeError("skybridge foxglove did not declare its token in 30 s")
        topics = [f"{PREFIX}/c172/bench-rec/state", "foxglove/c172/bench-rec/0/location"]
        with out.open("w") as lines:
            url = f"ws://127.0.0.1:{port}"
            client = subprocess.Popen(
                ["node", str(FOXGLOVE_CLIENT), url, "1e12", "3600", "--count-only", *topics],
                stdout=lines,
                env={**os.environ, "NODE_PATH": str(NODE_MODULES)},
            )
        time.sleep(0.5)  # connected: the server advertises channels as the bridge publishes
        started = {"server": process_cpu_s(server.pid), "client": process_cpu_s(client.pid)}
        cpu_s: dict[str, float] = {}
        yield cpu_s
        # What each used while the slot trained (their start-up left out).
        cpu_s.update(
            server=process_cpu_s(server.pid) - started["server"],
            client=process_cpu_s(client.pid) - started["client"],
        )
    finally:
        for process in (client, server):
            if process is not None:
                process.terminate()
                process.wait(timeout=30)


def process_cpu_s(pid: int) -> float:
    """User and system CPU seconds of a running process, its threads included (Linux)."""
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def _received(path: Path) -> list[str]:
    """The counts line(s) the count-only client printed into the slot's file."""
    lines = path.with_suffix(".jsonl").read_text().splitlines()
    return [line for line in lines if line.startswith('{"received"')]


def free_port() -> int:
    with socket.socket() as probe:
        probe.bind(("127.0.0.1", 0))
        return probe.getsockname()[1]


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


VARIANTS = ("without", "record", "null", "foxglove")
ROOT = Path(__file__).resolve().parents[1]
FOXGLOVE_CLIENT = ROOT / "tests" / "foxglove_client.js"
NODE_MODULES = ROOT / ".venv" / "node" / "node_modules"


def train_rate(trainer: Trainer, updates: int) -> float:
    """Env steps per second over ``updates`` PPO updates (rollouts and updates together; the
    first reset of the trainer's rollout collector is not counted)."""
    done = len(trainer.history)
    trainer.train(trainer.global_step + updates * trainer.config.batch_size)
    records = trainer.history[done:]  # each update's batch over its own duration
    return len(records) / sum(1.0 / r["steps_per_s"] for r in records)


@contextmanager
def variant(name: str, router: str, session: zenoh.Session, path: Path) -> Iterator[Any]:
    """The block runs ``without`` anything more on the bus, with ``--record``'s recorder
    (yields its :class:`~recordings.process.RecorderProcess`), with a ``null`` subscriber or
    with the live ``foxglove`` server and its client (yields their CPU seconds, filled in
    once the block ends)."""
    if name == "without":
        yield None
    elif name == "null":
        with null_subscriber(router, session):
            yield None
    elif name == "foxglove":
        with live_foxglove(router, session, path.with_suffix(".jsonl")) as cpu_s:
            yield cpu_s
    else:
        with recording_process(path, session, [f"--connect={router}"], PREFIX) as recorder:
            yield recorder


def training_run(router: str, n: int, rounds: int, updates: int, folder: Path) -> dict:
    """Rounds of PPO training: in each, every variant trains the same updates from the same
    point (weights, optimiser, random state and the seeded resets of the envs), so each does
    the very same work; the order of the variants rotates from round to round."""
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
    start = trainer.state_dict()
    rates: dict[str, list[float]] = {name: [] for name in VARIANTS}
    outcomes: set[tuple[float, ...]] = set()  # what each slot's training ended with
    written = dropped = served = 0
    live_cpu_s = {"server": 0.0, "client": 0.0}
    live_s = 0.0  # the foxglove slots' training time
    for k in range(rounds):
        turn = k % len(VARIANTS)
        for name in VARIANTS[turn:] + VARIANTS[:turn]:
            slot = Trainer.from_state(copy.deepcopy(start), envs, shaping=c172_progress)
            path = folder / f"record-{k}.mcap"
            with variant(name, router, envs.bus.session, path) as extra:
                rates[name].append(train_rate(slot, updates))
            if name == "record":
                summary = extra.close()
                written, dropped = written + summary.written, dropped + summary.dropped
                summary.path.unlink()
            if name == "foxglove":
                (counts,) = [json.loads(line)["received"] for line in _received(path)]
                served += sum(counts.values())
                for process, seconds in extra.items():
                    live_cpu_s[process] += seconds
                live_s += updates * trainer.config.batch_size / rates[name][-1]
            outcomes.add(tuple(p.sum().item() for p in slot.model.parameters()))
    envs.close()
    ratios = {
        name: [r / b for r, b in zip(rates[name], rates["without"], strict=True)]
        for name in VARIANTS[1:]
    }
    return {
        "rates": rates,
        "median": {name: statistics.median(r) for name, r in rates.items()},
        "ratios": ratios,
        "ratio": {name: statistics.median(r) for name, r in ratios.items()},
        "written": written,
        "dropped": dropped,
        "served": served,
        "live_cpu_s": live_cpu_s,
        "live_s": live_s,
        "batch": trainer.config.batch_size,
        "identical": len(outcomes) == 1,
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
    parser.add_argument("--rounds", type=int, default=15)
    parser.add_argument("--updates", type=int, default=3, help="PPO updates per round")
    parser.add_argument("--router", default="tcp/127.0.0.1:17518", help="where the router listens")
    args = parser.parse_args()
    torch.set_num_threads(1)  # as the trainer's CLI runs; the cores are the bridge's too
    with ExitStack() as stack:
        folder = Path(stack.enter_context(tempfile.TemporaryDirectory(prefix="bench-rec-")))
        router = open_session("router", connect=[], listen=[args.router])
        stack.callback(router.close)
        print(
            f"recorder: one-State messages on {KEYS} keys, publisher in another process, embedded "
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
            f"{args.rounds} rounds x {len(VARIANTS)} variants (order rotating) x "
            f"{args.updates} updates x {t['batch']} env steps, each from the same start"
        )
        same = "the same" if t["identical"] else "DIFFERENT"
        print(f"  every variant's training ended with {same} weights")
        print(
            "  per round, env-steps/s: without | --record (ratio) | null subscriber (ratio) | "
            "foxglove (ratio)"
        )
        for k, (base, *others) in enumerate(zip(*t["rates"].values(), strict=True)):
            shown = " ".join(f"{rate:>9.0f} ({rate / base:.3f})" for rate in others)
            print(f"    round {k + 1:>2}: {base:>9.0f} {shown}")
        print(f"  without a recorder : {t['median']['without']:>9.0f} env-steps/s (median)")
        print(
            f"  with --record      : {t['median']['record']:>9.0f} env-steps/s (median), recorded "
            f"{t['written']} messages in all, {t['dropped']} dropped"
        )
        print(
            f"  a null subscriber  : {t['median']['null']:>9.0f} env-steps/s (median): the "
            "messages sent, none recorded"
        )
        print(
            f"  live foxglove      : {t['median']['foxglove']:>9.0f} env-steps/s (median), "
            f"{t['served']} messages reached the Foxglove client in all; CPU while they trained "
            f"({t['live_s']:.0f} s): server {t['live_cpu_s']['server']:.1f} s "
            f"({100 * t['live_cpu_s']['server'] / t['live_s']:.1f} % of a core), client "
            f"{t['live_cpu_s']['client']:.1f} s "
            f"({100 * t['live_cpu_s']['client'] / t['live_s']:.1f} %)"
        )
        print(f"  ratio with / without: {t['ratio']['record']:.3f} (median of the rounds' ratios)")
        print(f"  ratio null / without: {t['ratio']['null']:.3f}")
        print(f"  ratio foxglove / without: {t['ratio']['foxglove']:.3f}")


if __name__ == "__main__":
    main()
