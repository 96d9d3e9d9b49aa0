"""The ``skybridge`` command: an explicit table of subcommands, each registered by a function
``register(subparsers)`` of its module that adds it and sets its ``handler(args) -> int``.

A command line that names a subcommand imports that module alone: ``skybridge health`` (a
container healthcheck, run every few seconds) starts without JSBSim or PyTorch, which only the
commands that fly or train load.
"""

from __future__ import annotations

import argparse
import importlib
import sys

# Subcommand -> (module, the function in it that registers the subcommand).
COMMANDS: dict[str, tuple[str, str]] = {
    "agent": ("skybridge.agent", "register"),
    "bridge": ("skybridge.bridge", "register"),
    "foxglove": ("skybridge.live", "register"),
    "health": ("skybridge.health", "register"),
    "inspect": ("skybridge.recordings", "register_inspect"),
    "mavlink": ("skybridge.mavlink", "register"),
    "monitor": ("skybridge.monitor", "register"),
    "plot": ("skybridge.recordings", "register_plot"),
    "record": ("skybridge.recordings", "register_record"),
    "replay": ("skybridge.recordings", "register_replay"),
    "router": ("skybridge.router", "register"),
    "up": ("skybridge.up", "register"),
    "xpc": ("skybridge.xpc", "register"),
}


def build_parser(command: str | None = None) -> argparse.ArgumentParser:
    """The ``skybridge`` parser: with every subcommand, or only ``command`` if it is one."""
    parser = argparse.ArgumentParser(
        prog="skybridge",
        description="A JSBSim Cessna 172 on a Zenoh bus, and the agents that learn to fly it.",
    )
    subparsers = parser.add_subparsers(dest="command", metavar="COMMAND", required=True)
    for name in [command] if command in COMMANDS else sorted(COMMANDS):
        module, register = COMMANDS[name]
        getattr(importlib.import_module(module), register)(subparsers)
    return parser


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    args = build_parser(argv[0] if argv else None).parse_args(argv)
    return args.handler(args)
