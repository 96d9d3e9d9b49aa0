"""``skybridge router``: the embedded Zenoh router (a Python session in router mode)."""

from __future__ import annotations

import argparse

from rich.console import Console

from bridge.options import add_zenoh_config_argument, wait_for_signal
from bridge.protocol import DEFAULT_ROUTER_ENDPOINT
from bridge.session import open_session
from skybridge.console import error


def register(subparsers: argparse._SubParsersAction) -> None:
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
        return error(console, exc)
    listening = ", ".join(listen) if listen else f"the endpoints of {args.zenoh_config}"
    console.print(f"router {session.zid()} listening on {listening}; Ctrl-C stops it")
    try:
        wait_for_signal()
    finally:
        session.close()
    return 0
