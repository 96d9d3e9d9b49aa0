"""``skybridge mavlink``: every aircraft on the bus as a MAVLink 2 vehicle
(:mod:`bridge.mavlink`)."""

from __future__ import annotations

import argparse
import contextlib
from pathlib import Path

from rich.console import Console

from bridge import mavlink
from bridge.options import (
    add_bus_arguments,
    add_service_name_argument,
    open_bus_session,
    stop_on_signals,
)
from bridge.protocol import Keys, ServiceKeys
from skybridge.console import EXIT_FAILED, error


def register(subparsers: argparse._SubParsersAction) -> None:
    parser = subparsers.add_parser(
        "mavlink",
        help="present every aircraft on the bus as a MAVLink 2 vehicle (QGroundControl, MAVProxy)",
        description=mavlink.__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    parser.add_argument(
        "--out",
        default=mavlink.DEFAULT_OUT,
        help=f"MAVLink connection, as pymavlink writes it (default {mavlink.DEFAULT_OUT}: "
        "QGroundControl's port; udpin:0.0.0.0:14550 waits for a GCS instead, and streams to "
        "each that sent a valid message, signed with --signing-key, in the last 10 s)",
    )
    parser.add_argument(
        "--signing-key",
        type=Path,
        default=None,
        metavar="FILE",
        help="sign every message and refuse unsigned commands (32 bytes or 64 hex digits)",
    )
    parser.add_argument("--sim", default="c172", help="sim whose aircraft to present")
    add_service_name_argument(parser, "mavlink")
    add_bus_arguments(parser)
    parser.set_defaults(handler=run)


def run(args: argparse.Namespace) -> int:
    console = Console(stderr=True)
    try:
        key = None if args.signing_key is None else mavlink.read_signing_key(args.signing_key)
        Keys(args.sim, "*", args.prefix)
        service = ServiceKeys("mavlink", args.name, args.prefix)
        session = open_bus_session(args)
    except (OSError, ValueError) as exc:
        return error(console, exc)
    with contextlib.ExitStack() as stack:
        stack.callback(session.close)
        try:
            adapter = mavlink.MavlinkAdapter(session, args.out, key, args.sim, args.prefix)
        except ValueError as exc:
            return error(console, exc)
        stack.callback(adapter.close)
        stack.callback(session.liveliness().declare_token(service.token).undeclare)
        stack.callback(stop_on_signals(adapter.stop))
        signed = ", signed" if key else ""
        console.print(f"mavlink: {args.sim} aircraft as MAVLink 2 vehicles on {args.out}{signed}")
        try:
            adapter.run()
        except Exception as exc:  # a crashed adapter must not look healthy: its token goes
            error(console, f"the adapter stopped: {type(exc).__name__}: {exc}")
            return EXIT_FAILED
        console.print(
            f"mavlink: {adapter.counts['commands']} commands ({adapter.counts['accepted']} "
            f"accepted, {adapter.counts['denied']} denied), "
            f"{adapter.rejected_signatures} refused for their signature"
        )
    return 0
