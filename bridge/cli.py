"""``skybridge router`` and ``skybridge bridge``: the embedded router and the sim server."""

from __future__ import annotations

import argparse
import os
import signal
import socket
import threading
from collections.abc import Callable
from pathlib import Path

import zenoh
from rich.console import Console

from bridge.protocol import DEFAULT_PREFIX, DEFAULT_ROUTER_ENDPOINT, check_name
from bridge.server import Bridge
from bridge.session import LOOPBACK_ANY_PORT, open_session
from bridge.sims import SIMS, parse_sim


def add_zenoh_config_argument(parser: argparse.ArgumentParser, overrides: str) -> None:
    parser.add_argument(
        "--zenoh-config",
        type=Path,
        default=None,
        metavar="PATH",
        help="Zenoh JSON5 config file (mode, endpoints, user / password, access control: "
        f"see docs/security.md); {overrides} (default: no file)",
    )


def add_bus_arguments(parser: argparse.ArgumentParser) -> None:
    """The bus options every bus command shares: endpoints, mode, config file and prefix."""
    parser.add_argument(
        "--connect",
        action="append",
        metavar="ENDPOINT",
        help=f"Zenoh endpoint to connect to, repeatable (default {DEFAULT_ROUTER_ENDPOINT}: "
        "the embedded router; an external zenohd works the same; with --zenoh-config, the "
        "file's)",
    )
    parser.add_argument(
        "--listen",
        action="append",
        metavar="ENDPOINT",
        help=f"Zenoh endpoint to listen on, repeatable (default {LOOPBACK_ANY_PORT}, none for "
        "a client; with --zenoh-config, the file's)",
    )
    parser.add_argument(
        "--mode",
        choices=("peer", "client"),
        default=None,
        help="Zenoh mode (default peer; with --zenoh-config, the file's): a client talks "
        "only through its router",
    )
    add_zenoh_config_argument(
        parser, "--connect, --listen and --mode, when given, override what it says"
    )
    parser.add_argument(
        "--prefix", default=DEFAULT_PREFIX, help=f"key prefix (default {DEFAULT_PREFIX})"
    )


def bus_argv(args: argparse.Namespace) -> list[str]:
    """The options of :func:`add_bus_arguments` that put another command on this one's bus:
    the endpoints it connects to, its mode and its config file (each listens on its own; the
    prefix is left to the caller)."""
    argv = [f"--connect={endpoint}" for endpoint in args.connect or ()]
    if args.mode is not None:
        argv.append(f"--mode={args.mode}")
    if args.zenoh_config is not None:
        argv.append(f"--zenoh-config={args.zenoh_config}")
    return argv


def open_bus_session(args: argparse.Namespace) -> zenoh.Session:
    """A session on the settings of :func:`add_bus_arguments`; ``ValueError`` if bad."""
    return open_session(args.mode, args.connect, args.listen, args.zenoh_config)


def stop_on_signals(stop: threading.Event) -> Callable[[], None]:
    """Set ``stop`` on SIGINT or SIGTERM; returns a function that restores the old handlers."""
    previous = {
        sig: signal.signal(sig, lambda *_: stop.set()) for sig in (signal.SIGINT, signal.SIGTERM)
    }

    def restore() -> None:
        for sig, handler in previous.items():
            signal.signal(sig, handler)

    return restore


def wait_for_signal() -> None:
    """Block until SIGINT or SIGTERM."""
    stop = threading.Event()
    stop_on_signals(stop)
    stop.wait()


def register_router(subparsers: argparse._SubParsersAction) -> None:
    parser = subparsers.add_parser(
        "router",
        help="run the embedded Zenoh router (no zenohd needed)",
        description="Run a Zenoh router in this process, a Python session in router mode. "
        "Every other command connects to it by default.",
    )
    parser.add_argument(
        "--listen",
        action="append",
        metavar="ENDPOINT",
        help=f"endpoint to listen on, repeatable (default {DEFAULT_ROUTER_ENDPOINT}, or the "
        "--zenoh-config file's; tcp/0.0.0.0:7447 to serve other hosts)",
    )
    parser.add_argument(
        "--connect",
        action="append",
        metavar="ENDPOINT",
        help="other routers to join, repeatable (default none, or the --zenoh-config file's)",
    )
    add_zenoh_config_argument(
        parser, "--listen and --connect, when given, override what it says; the mode is router"
    )
    parser.set_defaults(handler=run_router)


def run_router(args: argparse.Namespace) -> int:
    """Without a config file the defaults are the ones above; with one, the file's endpoints
    stand unless given here, and the mode is router whatever the file says."""
    console = Console(stderr=True)
    listen, connect = args.listen, args.connect
    if args.zenoh_config is None:
        listen, connect = listen or [DEFAULT_ROUTER_ENDPOINT], connect or []
    try:
        session = open_session("router", connect, listen, args.zenoh_config)
    except ValueError as exc:
        console.print(f"[red]error:[/red] {exc}")
        return 2
    listening = ", ".join(listen) if listen else f"the endpoints of {args.zenoh_config}"
    console.print(f"router {session.zid()} listening on {listening}; Ctrl-C stops it")
    try:
        wait_for_signal()
    finally:
        session.close()
    return 0


def register_bridge(subparsers: argparse._SubParsersAction) -> None:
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
    add_bus_arguments(parser)
    parser.set_defaults(handler=run_bridge)


def run_bridge(args: argparse.Namespace) -> int:
    console = Console(stderr=True)
    name = args.name or f"{socket.gethostname()}-{os.getpid()}"
    try:
        spec, variant = parse_sim(args.sim)
        check_name("bridge name", name)
        session = open_bus_session(args)
    except ValueError as exc:
        console.print(f"[red]error:[/red] {exc}")
        return 2
    try:
        bridge = Bridge(
            session, spec, variant, args.count, name, args.prefix, args.realtime, args.seed
        )
    except ValueError as exc:
        session.close()
        console.print(f"[red]error:[/red] {exc}")
        return 2
    bridge.start()
    mode = "lockstep" if args.realtime is None else f"real time x{args.realtime:g}"
    console.print(
        f"bridge {name}: {args.count} x {spec.name}:{variant}, {mode}, under {bridge.keys.base}"
    )
    try:
        wait_for_signal()
    finally:
        bridge.close()
        session.close()
    return 0
