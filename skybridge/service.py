"""``skybridge agent service``: ``agent fly`` or ``agent train``, as an environment variable says.

A deployed stack (docker/compose.yaml) runs one agent service and chooses at start-up whether it
flies or trains, without another command line: ``--fly`` and ``--train`` each hold the complete
arguments of ``skybridge agent fly`` / ``skybridge agent train`` as one string, and ``--mode``
(default: the ``SKYBRIDGE_AGENT_MODE`` environment variable) picks which runs. Both strings are
parsed by their own command's parser before anything starts, so a mistake in the one not
chosen fails now, not the day the mode changes::

    SKYBRIDGE_AGENT_MODE=train skybridge agent service \\
        --fly="--policy agent/policies/c172.pt" --train="--remote --num-envs 4"
"""

from __future__ import annotations

import argparse
import functools
import os
import shlex

from rich.console import Console

from skybridge.console import error

MODE_VARIABLE = "SKYBRIDGE_AGENT_MODE"
MODES = ("fly", "train")


def parse_mode_arguments(parser: argparse.ArgumentParser, text: str) -> argparse.Namespace:
    """``text`` split as a shell would, parsed by the mode's own parser (which exits with its
    usage on an error, as on its own command line)."""
    return parser.parse_args(shlex.split(text))


def register(commands: argparse._SubParsersAction) -> None:
    """Add ``service`` beside ``fly`` and ``train``, which must be registered already."""
    parser = commands.add_parser(
        "service",
        help=f"run agent fly or agent train, as ${MODE_VARIABLE} says (the compose stack's agent)",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    for mode in MODES:
        parser.add_argument(
            f"--{mode}",
            type=functools.partial(parse_mode_arguments, commands.choices[mode]),
            default=None,
            metavar="ARGS",
            help=f"the arguments of skybridge agent {mode}, as one string",
        )
    parser.add_argument(
        "--mode", choices=MODES, default=None, help=f"which to run (default ${MODE_VARIABLE})"
    )
    parser.set_defaults(handler=run)


def run(args: argparse.Namespace) -> int:
    console = Console(stderr=True)
    mode = args.mode or os.environ.get(MODE_VARIABLE)
    if mode not in MODES:
        console.print(
            f"[red]error:[/red] give --mode or set {MODE_VARIABLE} to one of {', '.join(MODES)} "
            f"(got {mode!r})"
        )
        return 2
    chosen = getattr(args, mode)
    if chosen is None:
        return error(console, f"mode {mode}: no --{mode} arguments given")
    console.print(f"agent service: {mode} ({MODE_VARIABLE}={os.environ.get(MODE_VARIABLE)})")
    return chosen.handler(chosen)
