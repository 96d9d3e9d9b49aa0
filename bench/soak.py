"""Soak: 64 C172s stepped continuously over the bus for minutes; resident memory must stay flat.

``--bridges`` ``skybridge bridge`` processes (default 4) host ``--count`` C172s each (default
16) behind an embedded router in this process; one client process per bridge steps all of its
instances with a ``RemoteVectorEnv`` (lockstep, autoreset, small random actions around
cruise) for ``--duration`` seconds. Every ``--interval`` seconds the resident memory (VmRSS
from /proc) of every bridge and client process is sampled. Printed: a table of each process's
RSS at the end of the ``--warmup``, its peak after it and at the end, the ratio end / warm-up,
the steps each client made and any error. Exits 1 on an error (a client's exception, a
process that died) or when a process's peak after the warm-up is more than ``--max-growth``
above its RSS at the warm-up's end.

    python bench/soak.py [--duration 180] [--warmup 30] [--bridges 4] [--count 16]
"""

from __future__ import annotations

import argparse
import multiprocessing
import sys
import time
from contextlib import ExitStack
from pathlib import Path

import numpy as np
from hosts import start_bridge

from bridge.client import RemoteVectorEnv
from bridge.session import open_session


def rss_kib(pid: int) -> int:
    """Resident memory of process ``pid`` in KiB (``VmRSS`` in /proc/PID/status)."""
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1])
    raise RuntimeError(f"process {pid} has no VmRSS")


def step_continuously(
    router: str, bridge: str, count: int, seed: int, until: float, results
) -> None:
    """A client process: step every instance of ``bridge`` until the wall clock ``until``."""
    try:
        envs = RemoteVectorEnv(
            "c172", count, connect=[router], bridges=[bridge], discover_timeout=60
        )
        rng = np.random.default_rng(seed)
        steps = 0
        try:
            envs.reset(seed=0)
            while time.time() < until:
                actions = rng.uniform(-0.05, 0.05, size=(count, 4))
                actions[:, 3] += 0.5
                envs.step(actions)
                steps += 1
        finally:
            envs.close()
        results.put((bridge, steps * count, ""))
    except Exception as exc:  # reported by the parent, which exits 1
        results.put((bridge, 0, f"{type(exc).__name__}: {exc}"))


def main() -> int:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--duration", type=float, default=180.0, help="seconds of stepping")
    parser.add_argument("--warmup", type=float, default=30.0, help="seconds before the baseline")
    parser.add_argument("--interval", type=float, default=1.0, help="seconds between samples")
    parser.add_argument("--bridges", type=int, default=4, help="bridge and client processes")
    parser.add_argument("--count", type=int, default=16, help="C172s per bridge")
    parser.add_argument("--max-growth", type=float, default=0.10, help="allowed RSS growth")
    parser.add_argument("--router", default="tcp/127.0.0.1:17518", help="where the router listens")
    args = parser.parse_args()
    if not 0 < args.warmup < args.duration:
        parser.error("need 0 < --warmup < --duration")
    names = [f"soak-{k}" for k in range(args.bridges)]
    context = multiprocessing.get_context("spawn")
    results = context.Queue()
    with ExitStack() as stack:
        router = open_session("router", connect=[], listen=[args.router])
        stack.callback(router.close)
        bridges = {}
        for name in names:
            bridges[name] = start_bridge(args.router, name, args.count, stderr=None)
            stack.callback(bridges[name].wait, 10)
            stack.callback(bridges[name].terminate)
        # Clients start when every bridge is up, so the clock measures stepping only.
        probe = RemoteVectorEnv(
            "c172", args.bridges, connect=[args.router], bridges=names, discover_timeout=120
        )
        probe.close()
        started = time.time()
        clients = {}
        for seed, name in enumerate(names):
            clients[name] = context.Process(
                target=step_continuously,
                args=(args.router, name, args.count, seed, started + args.duration, results),
            )
            clients[name].start()
            stack.callback(clients[name].join, 30)
        processes = {
            **{f"bridge {n}": p.pid for n, p in bridges.items()},
            **{f"client {n}": p.pid for n, p in clients.items()},
        }
        samples: dict[str, list[tuple[float, int]]] = {label: [] for label in processes}
        errors: list[str] = []
        while time.time() < started + args.duration:
            for label, pid in processes.items():
                try:
                    samples[label].append((time.time() - started, rss_kib(pid)))
                except (OSError, RuntimeError):
                    errors.append(f"{label} (pid {pid}) is gone")
            if errors:
                break
            print(
                f"\r{time.time() - started:5.0f} / {args.duration:.0f} s", end="", file=sys.stderr
            )
            time.sleep(args.interval)
        print(file=sys.stderr)
        steps: dict[str, int] = {}
        for _ in clients:
            bridge, made, error = results.get(timeout=60)
            steps[bridge] = made
            if error:
                errors.append(f"client {bridge}: {error}")
        errors += [f"bridge {n} exited {p.returncode}" for n, p in bridges.items() if p.poll()]
    print(
        f"{args.bridges} bridges x {args.count} C172s, {args.bridges} clients, "
        f"{args.duration:.0f} s (warm-up {args.warmup:.0f} s), RSS every {args.interval:g} s"
    )
    print(
        f"{'process':<18} {'RSS warm (MiB)':>15} {'peak (MiB)':>11} {'end (MiB)':>10} "
        f"{'end/warm':>9} {'steps':>10}"
    )
    worst = 0.0
    for label, series in samples.items():
        warm = [rss for t, rss in series if t >= args.warmup]
        if not warm:
            errors.append(f"{label}: no sample after the warm-up")
            continue
        ratio = warm[-1] / warm[0]
        worst = max(worst, max(warm) / warm[0] - 1.0)  # the peak counts, not only the end
        made = steps.get(label.split()[-1], 0) if label.startswith("client") else None
        print(
            f"{label:<18} {warm[0] / 1024:>15.1f} {max(warm) / 1024:>11.1f} "
            f"{warm[-1] / 1024:>10.1f} {ratio:>9.3f} {'' if made is None else f'{made:,}':>10}"
        )
    total = sum(steps.values())
    print(f"total steps {total:,} ({total / args.duration:,.0f} steps/s)")
    print(
        f"largest RSS growth after warm-up (peak / warm): {100 * worst:+.1f} % "
        f"(limit {100 * args.max_growth:.0f} %)"
    )
    print("errors: " + ("; ".join(errors) if errors else "none"))
    return 1 if errors or worst > args.max_growth else 0


if __name__ == "__main__":
    sys.exit(main())
