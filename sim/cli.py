"""The ``skybridge`` command. Each package adds its subcommands through the entry-point group
``skybridge.commands``: an entry point names a function ``register(subparsers)`` that adds one
subcommand and sets its ``handler(args) -> int``. So ``sim`` never imports the packages above it.

A command line that names a subcommand loads that entry point alone: ``skybridge health`` (a
container healthcheck, run every few seconds) starts in a fraction of a second instead of
importing PyTorch for the agent's commands.
"""

from __future__ import annotations

import argparse
import sys
from importlib.metadata import entry_points


def build_parser(command: str | None = None) -> argparse.ArgumentParser:
    """The ``skybridge`` parser: with every subcommand, or only ``command`` if it is one."""
    parser = argparse.ArgumentParser(
        prog="skybridge",
        description="A JSBSim Cessna 172 on a Zenoh bus, and the agents that learn to fly it.",
    )
    subparsers = parser.add_subparsers(dest="command", metavar="COMMAND", required=True)
    entries = sorted(entry_points(group="skybridge.commands"), key=lambda e: e.name)
    for entry in [e for e in entries if e.name == command] or entries:
        entry.load()(subparsers)
    return parser


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    args = build_parser(argv[0] if argv else None).parse_args(argv)
    return args.handler(args)


if __name__ == "__main__":
    sys.exit(main())
