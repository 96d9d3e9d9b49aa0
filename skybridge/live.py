"""``skybridge foxglove``: the bus live in Foxglove (:mod:`recordings.live`)."""

from __future__ import annotations

import argparse
import contextlib
from pathlib import Path

from rich.console import Console

from bridge.options import (
    add_bus_arguments,
    add_listen_arguments,
    add_service_name_argument,
    open_bus_session,
    stop_on_signals,
)
from bridge.protocol import ServiceKeys
from recordings import live
from recordings.layout import FlightView, flight_layout, layout_json
from skybridge.console import error, serve_until_stopped


def register(subparsers: argparse._SubParsersAction) -> None:
    parser = subparsers.add_parser(
        "foxglove",
        help="serve the bus live to Foxglove (ws://127.0.0.1:8765)",
        description=live.__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    port_help = f"WebSocket port (default {live.DEFAULT_PORT}, Foxglove's; 0 picks a free one)"
    add_listen_arguments(parser, live.DEFAULT_PORT, port_help)
    parser.add_argument(
        "--layout",
        type=Path,
        default=None,
        metavar="PATH",
        help="write a Foxglove layout for the flight (Map, 3D, altitude / heading against "
        "target, controls, log, training metrics) into PATH and exit, serving nothing",
    )
    parser.add_argument(
        "--layout-bridge", default="embedded", help="--layout: the bridge (default embedded)"
    )
    parser.add_argument(
        "--layout-instance", type=int, default=0, help="--layout: the aircraft (default 0)"
    )
    parser.add_argument(
        "--layout-trainer",
        default="trainer",
        help="--layout: the training agent whose metrics it plots (default trainer)",
    )
    parser.add_argument(
        "--states-hz",
        type=float,
        default=live.LiveConfig.states_hz,
        metavar="HZ",
        help="a bridge's States messages sent live, at most, a second (default "
        f"{live.LiveConfig.states_hz:g}: what a panel can show; a lockstep bus steps far "
        "faster, and a recording keeps every message)",
    )
    add_service_name_argument(parser, "foxglove")
    add_bus_arguments(parser)
    parser.set_defaults(handler=run)


def run(args: argparse.Namespace) -> int:
    console = Console(stderr=True)
    if args.layout is not None:
        return write_layout(args, console)
    try:
        config = live.LiveConfig(
            host=args.host, port=args.port, prefix=args.prefix, states_hz=args.states_hz
        )
        service = ServiceKeys("foxglove", args.name, args.prefix)
        session = open_bus_session(args)
    except ValueError as exc:
        return error(console, exc)
    with contextlib.ExitStack() as stack:
        stack.callback(session.close)
        try:
            server = stack.enter_context(contextlib.closing(live.LiveServer(session, config)))
        except OSError as exc:
            return error(console, exc)
        stack.callback(session.liveliness().declare_token(service.token).undeclare)
        stack.callback(stop_on_signals(server.stop))
        console.print(
            f"foxglove: serving {args.prefix}/** on {server.url} (Foxglove: Open connection, "
            "Foxglove WebSocket); Ctrl-C stops"
        )
        return serve_until_stopped(console, "foxglove", "server", server)


def write_layout(args: argparse.Namespace, console: Console) -> int:
    try:
        view = FlightView(
            bridge=args.layout_bridge,
            instance=args.layout_instance,
            trainer=args.layout_trainer,
            prefix=args.prefix,
        )
        text = layout_json(flight_layout(view))
    except ValueError as exc:
        return error(console, exc)
    try:
        args.layout.write_text(text)
    except OSError as exc:
        return error(console, f"{args.layout}: {exc.strerror or exc}")
    console.print(f"foxglove: layout for {view.frame} written to {args.layout}")
    return 0
