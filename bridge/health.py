"""Liveliness health: the token each long-running process holds, and ``skybridge health``.

A bridge holds ``<prefix>/S/B``, an agent ``<prefix>/agent/A`` and a service (the recorder, the
MAVLink and XPC adapters) ``<prefix>/service/K/N`` (:class:`bridge.protocol.ServiceKeys`), each
declared once the process is ready and kept while it runs. ``skybridge health --token KEY``
asks the bus whether a token matching KEY is alive. A container healthcheck runs it with the
service's own Zenoh config (``--zenoh-config``), so the probe passes the router's
authentication as the service does: an alive token proves the process is up *and* reachable
through the router, which a port check cannot.
"""

from __future__ import annotations

import argparse
import time

import zenoh
from rich.console import Console

from bridge.cli import add_bus_arguments, open_bus_session

EXIT_ALIVE, EXIT_NOT_ALIVE, EXIT_BAD_INPUT = 0, 1, 2


def add_service_name_argument(parser: argparse.ArgumentParser, kind: str) -> None:
    """``--name``: the service's name in its liveliness token ``<prefix>/service/KIND/NAME``."""
    parser.add_argument(
        "--name",
        default=kind,
        help=f"service name on the bus, in its liveliness token <prefix>/service/{kind}/NAME "
        f"(default {kind})",
    )


def alive_tokens(session: zenoh.Session, key: str, timeout: float) -> list[str]:
    """The liveliness tokens matching ``key``, asked until one answers or ``timeout`` passes
    (a session that has just opened may not reach its router at once)."""
    deadline = time.monotonic() + timeout
    while True:
        remaining = deadline - time.monotonic()
        replies = session.liveliness().get(key, timeout=max(0.1, min(1.0, remaining)))
        found = sorted({str(reply.ok.key_expr) for reply in replies if reply.ok is not None})
        if found or time.monotonic() >= deadline:
            return found
        time.sleep(min(0.1, max(0.0, deadline - time.monotonic())))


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
        console.print(f"[red]error:[/red] --timeout must be positive, got {args.timeout}")
        return EXIT_BAD_INPUT
    try:
        zenoh.KeyExpr(args.token)
    except zenoh.ZError:
        console.print(
            f"[red]error:[/red] --token {args.token!r} is not a Zenoh key expression "
            "(chunks joined by single '/', no leading or trailing '/', no '#' or '?')"
        )
        return EXIT_BAD_INPUT
    try:
        session = open_bus_session(args)
    except ValueError as exc:
        console.print(f"[red]error:[/red] {exc}")
        return EXIT_BAD_INPUT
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
