"""The ``skybridge`` command. Each package adds its subcommands through the entry-point group
``skybridge.commands``: an entry point names a function ``register(subparsers)`` that adds one
subcommand and sets its ``handler(args) -> int``. So ``sim`` never imports the packages above it.
"""

from __future__ import annotations

import argparse
import sys
from importlib.metadata import entry_points


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="skybridge",
        description="A JSBSim Cessna 172 on a Zenoh bus, and the agents that learn to fly it.",
    )
    subparsers = parser.add_subparsers(dest="command", metavar="COMMAND", required=True)
    for entry in sorted(entry_points(group="skybridge.commands"), key=lambda e: e.name):
        entry.load()(subparsers)
    return parser


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    return args.handler(args)


if __name__ == "__main__":
    sys.exit(main())
