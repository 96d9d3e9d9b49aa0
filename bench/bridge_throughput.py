"""Bridged vector env against the local vector env, side by side, for N = 1, 4, 16, 64.

The local env is ``gymnasium.make_vec("skybridge/C172-v0", N)`` (synchronous, in this
process). The bridged env is ``RemoteVectorEnv`` talking over TCP loopback to ``skybridge
bridge`` processes through an embedded router in this process. Both fly the same seeded
episodes with the same actions; rounds alternate local / bridged and the ratio quoted is the
median of the per-round ratios. Also measured: one vector env spanning two bridge processes
(each hosting N/2), which lets the two cores step in parallel: what the bus can gain.

Where a bridged step's time goes, per step: the trainer's CPU (this process's, Zenoh's threads
included: the router runs as a process of its own, ``skybridge router``), and the first
bridge's time serving the query (decode, validate, step the instances, encode; its
``diagnostics`` key's ``busy_s`` over its ``served_queries``). The rest of the wall time is
the transport and the wake-ups on both sides.

    python bench/bridge_throughput.py [--sizes 1 4 16 64] [--rounds 5] [--seconds 1.5] [--router EP]
"""

from __future__ import annotations

import argparse
import os
import statistics
import subprocess
import sys
import threading
import time
from contextlib import ExitStack

import gymnasium as gym
import numpy as np
from hosts import start_bridge

import sim
from bridge.client import RemoteVectorEnv
from bridge.protocol import Diagnostics, Keys, decode
from bridge.session import open_session


class BridgeLoad:
    """The latest ``(served_queries, busy_s)`` of bridge ``name``'s diagnostics."""

    def __init__(self, session, name: str) -> None:
        self.latest: tuple[int, float] | None = None
        self._new = threading.Event()
        key = Keys("c172", name, "skybridge").verb("diagnostics")
        self._subscriber = session.declare_subscriber(key, self._on_sample)

    def _on_sample(self, sample) -> None:
        message = decode(sample.payload.to_bytes(), Diagnostics)
        self.latest = (message.served_queries, message.busy_s)
        self._new.set()

    def next(self, timeout: float = 3.0) -> tuple[int, float] | None:
        """The next publication (one a second), or the latest after ``timeout``."""
        self._new.clear()
        self._new.wait(timeout)
        return self.latest


def run(
    env: gym.vector.VectorEnv, actions: np.ndarray, seconds: float
) -> tuple[float, list[float], float]:
    """Vector steps per second over about ``seconds``, every step's latency, and this
    process's CPU seconds per step."""
    env.reset(seed=0)
    latencies = []
    start, cpu = time.perf_counter(), time.process_time()
    while time.perf_counter() - start < seconds:
        for action in actions:
            t = time.perf_counter()
            env.step(action)
            latencies.append(time.perf_counter() - t)
    cpu_per_step = (time.process_time() - cpu) / len(latencies)
    return len(latencies) / (time.perf_counter() - start), latencies, cpu_per_step


def compare(make_remote, n: int, rounds: int, seconds: float, load: BridgeLoad) -> dict[str, float]:
    rng = np.random.default_rng(0)
    actions = rng.uniform(-0.05, 0.05, size=(50, n, 4)).astype(np.float32)
    actions[..., 3] += 0.5
    local = gym.make_vec(sim.C172_ENV_ID, num_envs=n, vectorization_mode="sync")
    remote = make_remote(n)
    ratios, local_rates, remote_rates, latencies, cpu = [], [], [], [], []
    before = load.next()
    for _ in range(rounds):
        local_rate, _, _ = run(local, actions, seconds)
        remote_rate, lat, cpu_per_step = run(remote, actions, seconds)
        ratios.append(remote_rate / local_rate)
        local_rates.append(local_rate)
        remote_rates.append(remote_rate)
        latencies += lat
        cpu.append(cpu_per_step)
    after = load.next()
    local.close()
    remote.close()
    served = after[0] - before[0] if before and after else 0
    return {
        "trainer_cpu_ms": statistics.median(cpu) * 1e3,
        "bridge_busy_ms": (after[1] - before[1]) / served * 1e3 if served else float("nan"),
        "local": statistics.median(local_rates) * n,
        "remote": statistics.median(remote_rates) * n,
        "ratio": statistics.median(ratios),
        "p50_ms": float(np.percentile(latencies, 50) * 1e3),
        "p99_ms": float(np.percentile(latencies, 99) * 1e3),
    }


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--sizes", type=int, nargs="+", default=[1, 4, 16, 64])
    parser.add_argument("--rounds", type=int, default=5)
    parser.add_argument("--seconds", type=float, default=1.5, help="per loop per round")
    parser.add_argument("--router", default="tcp/127.0.0.1:17517", help="where the router listens")
    args = parser.parse_args()
    router_endpoint = args.router
    biggest = max(args.sizes)
    with ExitStack() as stack:
        router = subprocess.Popen(
            [sys.executable, "-m", "skybridge", "router", "--listen", router_endpoint],
            stdout=subprocess.DEVNULL,
            stderr=subprocess.DEVNULL,
        )
        stack.callback(router.wait, 10)
        stack.callback(router.terminate)
        session = open_session(connect=[router_endpoint])
        stack.callback(session.close)
        load = BridgeLoad(session, "bench-a")
        bridges = [
            start_bridge(router_endpoint, "bench-a", biggest),
            start_bridge(router_endpoint, "bench-b", max(1, biggest // 2)),
        ]
        for process in bridges:
            stack.callback(process.wait, 10)
            stack.callback(process.terminate)

        def one_bridge(n: int) -> RemoteVectorEnv:
            return RemoteVectorEnv(
                "c172", n, connect=[router_endpoint], bridges=["bench-a"], discover_timeout=30
            )

        def two_bridges(n: int) -> RemoteVectorEnv:  # half on each: the two step in parallel
            return RemoteVectorEnv(
                "c172",
                n,
                connect=[router_endpoint],
                bridges=["bench-a", "bench-b"],
                discover_timeout=30,
            )

        print(
            f"bridge_throughput: c172p at 10 Hz agent / 120 Hz sim, {args.rounds} rounds x "
            f"{args.seconds} s per loop, TCP loopback, {os.cpu_count()} cores"
        )
        header = (
            "N",
            "setup",
            "local env-steps/s",
            "bridged env-steps/s",
            "ratio",
            "p50 ms",
            "p99 ms",
            "trainer CPU ms",
            "bridge busy ms",
        )
        print("{:>4} {:<22} {:>18} {:>20} {:>6} {:>7} {:>7} {:>14} {:>14}".format(*header))
        setups = [(n, "one bridge process", one_bridge) for n in args.sizes]
        setups += [(n, "two bridge processes", two_bridges) for n in args.sizes if n >= 2]
        for n, setup, make_remote in setups:
            r = compare(make_remote, n, args.rounds, args.seconds, load)
            print(
                f"{n:>4} {setup:<22} {r['local']:>18.0f} {r['remote']:>20.0f} {r['ratio']:>6.2f} "
                f"{r['p50_ms']:>7.2f} {r['p99_ms']:>7.2f} {r['trainer_cpu_ms']:>14.3f} "
                f"{r['bridge_busy_ms']:>14.3f}"
            )


if __name__ == "__main__":
    main()
