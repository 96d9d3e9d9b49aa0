"""``skybridge bridge``: host N instances of a sim on the bus (:class:`bridge.server.Bridge`).

With ``--workers K`` the instances are spread over K bridge processes, ``NAME-0`` ..
``NAME-K-1``, so that K cores step them (JSBSim holds Python's GIL: one process steps its
instances one after the other); this process watches them, stops them on SIGINT / SIGTERM,
and stops them all and fails when one of them does. A vector env over the bus spreads its
instances over every bridge it finds, so a trainer needs no change.
"""

from __future__ import annotations

import argparse
import contextlib
import os
import socket
import subprocess
import sys
import threading
from collections.abc import Iterator, Sequence

from rich.console import Console

from bridge.options import add_bus_arguments, bus_argv, open_bus_session, stop_on_signals
from bridge.protocol import check_name
from bridge.server import Bridge
from bridge.sims import SIMS, parse_sim
from skybridge.console import error, failed

WATCH_S = 1.0  # how often the command asks the bridge whether it still serves
# A real-time bridge's episodes have no time limit unless --episode-s gives one: X-Plane has
# none. This is the longest a task takes (sim.tasks), a day.
REALTIME_EPISODE_S = 86_400.0


def register(subparsers: argparse._SubParsersAction) -> None:
    parser = subparsers.add_parser(
        "bridge",
        help="host N instances of a sim on the bus",
        description="Host COUNT instances of a sim on the bus: lockstep (pause-per-step) by "
        "default, or free-running in real time with --realtime.",
    )
    parser.add_argument(
        "--sim",
        default="c172",
        metavar="NAME[:VARIANT]",
        help="sim to host: "
        + "; ".join(f"{name} (variants {', '.join(spec.variants)})" for name, spec in SIMS.items()),
    )
    parser.add_argument("--count", type=int, default=1, help="number of instances (default 1)")
    parser.add_argument(
        "--workers",
        type=int,
        default=1,
        metavar="K",
        help="spread the instances over K bridge processes, NAME-0 .. NAME-K-1, one a core "
        f"(default 1; this machine has {os.cpu_count()} cores)",
    )
    parser.add_argument(
        "--name",
        default=None,
        help="bridge name on the bus (default HOST-PID); name it to let clients resume after a "
        "restart",
    )
    parser.add_argument(
        "--realtime",
        type=float,
        default=None,
        metavar="SPEED",
        help="free-run at SPEED x wall clock (1.0 = real time) instead of lockstep",
    )
    parser.add_argument(
        "--seed", type=int, default=None, help="real time: seed of the first resets"
    )
    parser.add_argument(
        "--episode-s",
        type=float,
        default=None,
        metavar="S",
        help="every episode's time limit, simulated seconds (c172; default: the variant's in "
        "lockstep, none (a day) in real time, where an ended episode holds the aircraft until a "
        "reset)",
    )
    parser.add_argument(
        "--terrain-ft",
        type=float,
        default=None,
        metavar="FT",
        help="the ground's elevation under the flight, ft MSL (c172; default: sea level; the "
        "start's airport, KSEA, is 433)",
    )
    add_bus_arguments(parser)
    parser.set_defaults(handler=run_bridge)


def run_bridge(args: argparse.Namespace) -> int:
    console = Console(stderr=True)
    name = args.name or f"{socket.gethostname()}-{os.getpid()}"
    if not 1 <= args.workers <= args.count:
        return error(console, f"--workers must be 1..--count ({args.count}), got {args.workers}")
    if args.workers > 1:
        return run_workers(args, name, console)
    try:
        spec, variant = parse_sim(args.sim)
        if args.episode_s is not None:
            spec = spec.with_task("episode time limit", episode_s=args.episode_s)
        elif args.realtime is not None and spec.make_with_task is not None:
            spec = spec.with_task("episode time limit", episode_s=REALTIME_EPISODE_S)
        if args.terrain_ft is not None:
            terrain = {"terrain_elevation_ft": args.terrain_ft}
            spec = spec.with_task("terrain elevation", initial=terrain)
        check_name("bridge name", name)
        session = open_bus_session(args)
    except ValueError as exc:
        return error(console, exc)
    try:
        bridge = Bridge(
            session, spec, variant, args.count, name, args.prefix, args.realtime, args.seed
        )
    except ValueError as exc:
        session.close()
        return error(console, exc)
    bridge.start()
    mode = "lockstep" if args.realtime is None else f"real time x{args.realtime:g}"
    console.print(
        f"bridge {name}: {args.count} x {spec.name}:{variant}, {mode}, under {bridge.keys.base}"
    )
    stop = threading.Event()
    restore = stop_on_signals(stop)
    try:
        return serve(bridge, stop, console)
    finally:
        restore()
        bridge.close()
        session.close()


def serve(bridge: Bridge, stop: threading.Event, console: Console) -> int:
    """Until ``stop`` is set (SIGINT, SIGTERM): 0. A bridge that stops serving before that must
    not look alive: its liveliness tokens go at once, and it is 1 with the reason."""
    while not stop.wait(WATCH_S):
        if (problem := bridge.problem()) is not None:
            bridge.close()
            return failed(console, f"bridge {bridge.keys.bridge}: {problem}")
    return 0


def worker_counts(count: int, workers: int) -> list[int]:
    """``count`` instances over ``workers`` processes, as evenly as they go."""
    return [count // workers + (k < count % workers) for k in range(workers)]


@contextlib.contextmanager
def bridge_processes(
    sim: str, counts: Sequence[int], names: Sequence[str], argv: Sequence[str] = ()
) -> Iterator[list[subprocess.Popen]]:
    """``skybridge bridge --sim SIM`` processes, ``counts[k]`` instances as ``names[k]``, each
    with ``argv`` too (the bus options, real-time options); stopped when the block ends
    (SIGTERM, then SIGKILL after 10 s). Their output goes to this process's stderr."""
    processes: list[subprocess.Popen] = []
    try:
        for count, name in zip(counts, names, strict=True):
            command = [sys.executable, "-m", "skybridge", "bridge", "--sim", sim]
            command += ["--count", str(count), "--name", name, *argv]
            processes.append(subprocess.Popen(command, stdout=subprocess.DEVNULL))
        yield processes
    finally:
        for process in processes:
            if process.poll() is None:
                process.terminate()
        for process in processes:
            try:
                process.wait(timeout=10)
            except subprocess.TimeoutExpired:
                process.kill()
                process.wait()


def run_workers(args: argparse.Namespace, name: str, console: Console) -> int:
    """``--workers K``: the K bridge processes, watched until a signal or until one ends."""
    try:
        parse_sim(args.sim)
        check_name("bridge name", name)
    except ValueError as exc:
        return error(console, exc)
    counts = worker_counts(args.count, args.workers)
    names = [f"{name}-{k}" for k in range(args.workers)]
    argv = [*bus_argv(args), f"--prefix={args.prefix}"]
    for option, value in (
        ("--realtime", args.realtime),
        ("--episode-s", args.episode_s),
        ("--terrain-ft", args.terrain_ft),
    ):
        if value is not None:
            argv.append(f"{option}={value}")
    stop = threading.Event()
    restore = stop_on_signals(stop)
    try:
        with contextlib.ExitStack() as stack:
            processes = []
            for k, (count, worker) in enumerate(zip(counts, names, strict=True)):
                seed = [] if args.seed is None else [f"--seed={args.seed + sum(counts[:k])}"]
                processes += stack.enter_context(
                    bridge_processes(args.sim, [count], [worker], [*argv, *seed])
                )
            console.print(
                f"bridge {name}: {args.count} x {args.sim} over {args.workers} processes "
                f"({', '.join(f'{n} ({c})' for n, c in zip(names, counts, strict=True))})"
            )
            while not stop.wait(WATCH_S):
                ended = [(n, p.returncode) for n, p in zip(names, processes, strict=True)
                         if p.poll() is not None]  # fmt: skip
                if ended:
                    worker, code = ended[0]
                    return failed(
                        console, f"bridge {worker} ended (exit {code}); stopping the rest"
                    )
        return 0
    finally:
        restore()
