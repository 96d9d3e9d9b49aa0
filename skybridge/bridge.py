"""``skybridge bridge``: host N instances of a sim on the bus (:class:`bridge.server.Bridge`)."""

from __future__ import annotations

import argparse
import os
import socket
import threading

from rich.console import Console

from bridge.options import add_bus_arguments, open_bus_session, stop_on_signals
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
