"""The bus options every bus command shares, as zenoh-python's ``examples/common/common.py``
shares its own: endpoints, mode, config file and prefix, the session they open, and stopping on
a signal. It imports only the protocol and the session, so a command that only talks to the bus
(the healthcheck, the adapters) loads neither JSBSim nor PyTorch."""

from __future__ import annotations

import argparse
import signal
import threading
from collections.abc import Callable
from pathlib import Path

import zenoh

from bridge.protocol import DEFAULT_PREFIX, DEFAULT_ROUTER_ENDPOINT
from bridge.session import LOOPBACK_ANY_PORT, open_session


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


def add_listen_arguments(parser: argparse.ArgumentParser, port: int, port_help: str) -> None:
    """``--port`` and ``--host``: where a service that clients reach (XPC, Foxglove) listens."""
    parser.add_argument("--port", type=int, default=port, help=port_help)
    parser.add_argument(
        "--host",
        default="127.0.0.1",
        help="address to listen on (default 127.0.0.1; 0.0.0.0 serves other hosts)",
    )


def add_service_name_argument(parser: argparse.ArgumentParser, kind: str) -> None:
    """``--name``: the service's name in its liveliness token ``<prefix>/service/KIND/NAME``."""
    parser.add_argument(
        "--name",
        default=kind,
        help=f"service name on the bus, in its liveliness token <prefix>/service/{kind}/NAME "
        f"(default {kind})",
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
