"""``skybridge agent train | fly | eval | service``: the agent service."""

from __future__ import annotations

import argparse

from skybridge import evaluate, fly, service, train


def register(subparsers: argparse._SubParsersAction) -> None:
    parser = subparsers.add_parser(
        "agent",
        help="train a policy, fly a bridged aircraft with one, or evaluate one",
        description="The agent service: train A2C / PPO (locally or over the bus), fly a "
        "bridged aircraft as an autopilot, or evaluate a policy beside the PID baseline; "
        "service runs fly or train as an environment variable says.",
    )
    commands = parser.add_subparsers(dest="agent_command", metavar="COMMAND", required=True)
    train.register(commands)
    fly.register(commands)
    evaluate.register(commands)
    service.register(commands)
