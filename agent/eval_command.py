"""``skybridge agent eval``: a policy beside the PID baseline on the seeded scenario suite."""

from __future__ import annotations

import argparse
import contextlib
import json
from pathlib import Path

from rich.console import Console

from agent.evaluation import (
    PID_BASELINE,
    SCENARIOS,
    PolicySpec,
    acceptance,
    evaluate_suite,
    render_table,
)
from agent.policy import load_policy
from bridge.embedded import embedded_router
from bridge.protocol import DEFAULT_ROUTER_ENDPOINT
from bridge.session import open_session
from recordings.recorder import recording


def register(subparsers: argparse._SubParsersAction) -> None:
    parser = subparsers.add_parser(
        "eval",
        help="evaluate a policy beside the PID baseline on the seeded scenarios S1-S3",
        description="Fly a policy and the classical PID baseline over the same seeded episodes "
        "of each scenario (S1: the seed task; S2: 8 target steps in 10 minutes; S3: S2 in "
        "moderate turbulence and 15 kt wind) and print one table of their figures "
        "(definitions: agent/evaluation.py).",
    )
    parser.add_argument("--policy", type=Path, required=True, help="a policy file (policy.pt)")
    parser.add_argument("--episodes", type=int, default=100, help="per scenario (default 100)")
    parser.add_argument(
        "--scenarios",
        nargs="+",
        choices=sorted(SCENARIOS),
        default=sorted(SCENARIOS),
        help="which scenarios (default all)",
    )
    parser.add_argument("--first-seed", type=int, default=0, help="seed of the first episode")
    parser.add_argument("--workers", type=int, default=2, help="processes (default 2)")
    parser.add_argument("--json", action="store_true", help="print every figure as JSON")
    parser.add_argument("--out", type=Path, default=None, help="also write the JSON here")
    parser.add_argument(
        "--record",
        type=Path,
        default=None,
        metavar="PATH",
        help="record every evaluation flight into this MCAP file: the episodes are then flown "
        "through the bus (bridges hosted by the workers, an embedded router on --router)",
    )
    parser.add_argument(
        "--router",
        default=DEFAULT_ROUTER_ENDPOINT,
        metavar="ENDPOINT",
        help="with --record: where the embedded router listens, or the router to join if one "
        f"is there (default {DEFAULT_ROUTER_ENDPOINT})",
    )
    parser.set_defaults(handler=run)


def run(args: argparse.Namespace) -> int:
    console, errors = Console(stderr=args.json), Console(stderr=True)
    if args.episodes < 1 or args.workers < 1:
        errors.print("[red]error:[/red] --episodes and --workers must be >= 1")
        return 2
    try:
        policy = load_policy(args.policy)  # fail fast, before any worker starts
    except ValueError as exc:
        errors.print(f"[red]error:[/red] {exc}")
        return 2
    with contextlib.ExitStack() as stack:
        router = None
        if args.record is not None:
            stack.enter_context(embedded_router(args.router))
            session = open_session(connect=[args.router])
            stack.callback(session.close)
            stack.enter_context(recording(session, args.record))
            router = args.router
        suite = evaluate_suite(
            {policy.name: PolicySpec("file", str(args.policy)), "pid": PID_BASELINE},
            scenarios=[SCENARIOS[name] for name in args.scenarios],
            episodes=args.episodes,
            first_seed=args.first_seed,
            workers=args.workers,
            loader=load_policy,
            progress=not args.json,
            router=router,
        )
    report = suite.to_json()
    report["acceptance"] = acceptance(suite, policy.name)
    if args.out is not None:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(json.dumps(report, indent=1))
    if args.json:
        print(json.dumps(report))
        return 0
    console.print(render_table(suite))
    if args.record is not None:
        console.print(f"recording: [bold]{args.record}[/bold] (skybridge inspect / plot it)")
    failed = [name for name, ok in report["acceptance"].items() if not ok]
    console.print(
        "acceptance: all met" if not failed else f"acceptance: not met: {', '.join(failed)}"
    )
    return 0
