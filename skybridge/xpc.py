"""``skybridge xpc``: serve the X-Plane Connect UDP protocol over the bus (:mod:`bridge.xpc`)."""

from __future__ import annotations

import argparse
import contextlib

from rich.console import Console

from bridge import xpc
from bridge.options import (
    add_bus_arguments,
    add_listen_arguments,
    add_service_name_argument,
    open_bus_session,
    stop_on_signals,
)
from bridge.protocol import ServiceKeys
from skybridge.console import error, serve_until_stopped


def register(subparsers: argparse._SubParsersAction) -> None:
    parser = subparsers.add_parser(
        "xpc",
        help="serve the X-Plane Connect UDP protocol (port 49009) over the bus",
        description=xpc.__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    add_listen_arguments(parser, xpc.DEFAULT_PORT, f"UDP port (default {xpc.DEFAULT_PORT})")
    parser.add_argument(
        "--bridge", default=None, help="bridge whose instances are aircraft 0.. (default: first)"
    )
    parser.add_argument(
        "--getp-size",
        type=int,
        choices=xpc.GETP_SIZES,
        default=34,
        help="GETP reply: 34 bytes (floats, every client reads it; default) or 46 (doubles, "
        "the plugin since v1.3-rc6)",
    )
    parser.add_argument(
        "--seed",
        type=int,
        default=None,
        help="on a lockstep bridge: seed the first episode of aircraft ac with SEED + ac "
        "(later ones follow from it), so a gym's runs repeat exactly (default: unseeded)",
    )
    parser.add_argument("--sim", default="c172", help="sim of the bridge")
    add_service_name_argument(parser, "xpc")
    add_bus_arguments(parser)
    parser.set_defaults(handler=run)


def run(args: argparse.Namespace) -> int:
    console = Console(stderr=True)
    if not 0 <= args.port <= 65535:
        return error(console, f"--port must be 0..65535, got {args.port}")
    try:
        service = ServiceKeys("xpc", args.name, args.prefix)
        session = open_bus_session(args)
    except ValueError as exc:
        return error(console, exc)
    with contextlib.ExitStack() as stack:
        stack.callback(session.close)
        try:
            server = xpc.XpcServer(
                session,
                args.bridge,
                args.host,
                args.port,
                args.getp_size,
                args.sim,
                args.prefix,
                seed=args.seed,
            )
        except (LookupError, ValueError, RuntimeError) as exc:
            return error(console, exc)
        stack.callback(server.close)
        stack.callback(session.liveliness().declare_token(service.token).undeclare)
        stack.callback(stop_on_signals(server.stop))
        host, port = server.address
        console.print(
            f"xpc: bridge {server.info.bridge} ({server.count} aircraft, {server.info.mode}: "
            f"{'the client loop makes the time' if server.lockstep else 'free-running'}) on "
            f"udp {host}:{port}"
        )
        return serve_until_stopped(console, "xpc", "adapter", server)
