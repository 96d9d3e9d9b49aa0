"""``skybridge health``: exit 0 if a liveliness token is alive on the bus (the containers'
healthcheck; :mod:`bridge.health` says which process holds which token)."""

from __future__ import annotations

import argparse

import zenoh
from rich.console import Console

from bridge.health import alive_tokens
from bridge.options import add_bus_arguments, open_bus_session
from skybridge.console import error

EXIT_ALIVE, EXIT_NOT_ALIVE = 0, 1  # and skybridge.console.EXIT_BAD_INPUT


def register(subparsers: argparse._SubParsersAction) -> None:
    parser = subparsers.add_parser(
        "health",
        help="exit 0 if a liveliness token is alive on the bus (container healthchecks)",
        description="Ask the bus for the liveliness tokens matching KEY: exit status 0 and "
        "their keys on stdout if one answers within --timeout, 1 if none does, 2 for bad "
        "input. Bridges hold <prefix>/SIM/BRIDGE, agents <prefix>/agent/NAME, the recorder "
        "and the adapters <prefix>/service/KIND/NAME.",
    )
    parser.add_argument(
        "--token",
        required=True,
        metavar="KEY",
        help="key expression of the token, e.g. skybridge/service/recorder/recorder "
        "(wildcards: alive if any matching token is)",
    )
    parser.add_argument(
        "--timeout",
        type=float,
        default=5.0,
        metavar="S",
        help="seconds to wait for an answer (default 5)",
    )
    add_bus_arguments(parser)
    parser.set_defaults(handler=run)


def run(args: argparse.Namespace) -> int:
    console = Console(stderr=True)
    if not args.timeout > 0:
        return error(console, f"--timeout must be positive, got {args.timeout}")
    try:
        zenoh.KeyExpr(args.token)
    except zenoh.ZError:
        return error(
            console,
            f"--token {args.token!r} is not a Zenoh key expression "
            "(chunks joined by single '/', no leading or trailing '/', no '#' or '?')",
        )
    try:
        session = open_bus_session(args)
    except ValueError as exc:
        return error(console, exc)
    try:
        alive = alive_tokens(session, args.token, args.timeout)
    finally:
        session.close()
    if not alive:
        console.print(
            f"not alive: no liveliness token matches {args.token} within {args.timeout:g} s"
        )
        return EXIT_NOT_ALIVE
    print("\n".join(alive))
    return EXIT_ALIVE
