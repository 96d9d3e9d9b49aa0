"""``skybridge agent eval``: a C172 policy beside the PID baseline on the seeded scenario
suite, or a drone policy's landing success over seeded episodes (``--sim drone``)."""

from __future__ import annotations

import argparse
import contextlib
import json
from pathlib import Path

from rich.console import Console

from agent.evaluation import (
    PID_BASELINE,
    SCENARIOS,
    SUITES,
    PolicySpec,
    acceptance,
    evaluate_suite,
    render_tables,
)
from agent.landing import episode_frames, evaluate_landing
from agent.policy import SHIPPED_DRONE_POLICY, BernoulliPolicy, load_policy
from bridge.embedded import embedded_router
from bridge.protocol import DEFAULT_PREFIX, DEFAULT_ROUTER_ENDPOINT
from bridge.session import open_session
from recordings.process import RecordingFailed, recording_process, reports_recording_failure
from sim.animation import save_gif
from skybridge.console import error, progress_bar


def register(subparsers: argparse._SubParsersAction) -> None:
    parser = subparsers.add_parser(
        "eval",
        help="evaluate a C172 policy beside the PID baseline on the seeded scenarios S1-S3 "
        "or the robustness suite, or a drone policy's landing success (--sim drone)",
        description="C172 (default): fly a policy and the classical PID baseline over the same "
        "seeded episodes of each scenario (S1: the seed task; S2: 8 target steps in 10 minutes; "
        "S3: S2 in moderate turbulence and 15 kt wind; --suite robust: S1 in severe and extreme "
        "turbulence, a microburst, reduced elevator or aileron, heavy, at the CG limits, 70 % "
        "power, faulty sensors, and larger target steps) and print one table of their figures "
        "and the acceptance checks (definitions: agent/evaluation.py). Drone (--sim drone): fly "
        "the policy deterministically over seeded episodes with a random platform and spawn "
        "(episode k: seed FIRST_SEED + k), print how they ended, and with --gif draw the first "
        "one.",
    )
    parser.add_argument("--sim", choices=("c172", "drone"), default="c172", help="default c172")
    parser.add_argument(
        "--policy",
        type=Path,
        nargs="+",
        default=None,
        metavar="FILE",
        help="policy files (policy.pt): for the c172 one or more, required, flown side by side "
        "with the PID on the same episodes; for the drone one, default "
        "agent/policies/drone-ppo.pt",
    )
    parser.add_argument(
        "--episodes", type=int, default=None, help="per scenario (default 100; drone 1000)"
    )
    parser.add_argument(
        "--gif",
        type=Path,
        default=None,
        metavar="PATH",
        help="drone: an animated GIF of the first episode (seed FIRST_SEED)",
    )
    which = parser.add_mutually_exclusive_group()
    which.add_argument(
        "--suite",
        choices=sorted(SUITES),
        default="nominal",
        help="the scenarios of a suite: nominal (S1-S3, the default) or robust",
    )
    which.add_argument(
        "--scenarios",
        nargs="+",
        choices=list(SCENARIOS),
        metavar="NAME",
        help=f"named scenarios instead: {', '.join(SCENARIOS)}",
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


@reports_recording_failure
def run(args: argparse.Namespace) -> int:
    console, errors = Console(stderr=args.json), Console(stderr=True)
    if args.sim == "drone":
        return run_drone(args, console, errors)
    if args.policy is None or args.gif is not None:
        return error(errors, "the c172 needs --policy and draws no --gif")
    args.episodes = 100 if args.episodes is None else args.episodes
    if args.episodes < 1 or args.workers < 1:
        return error(errors, "--episodes and --workers must be >= 1")
    try:
        specs = policy_specs(args.policy)  # fail fast, before any worker starts
    except ValueError as exc:
        return error(errors, exc)
    with contextlib.ExitStack() as stack:
        router = None
        if args.record is not None:
            try:
                stack.enter_context(embedded_router(args.router))
                session = open_session(connect=[args.router])
                stack.callback(session.close)
                bus = [f"--connect={args.router}"]
                stack.enter_context(recording_process(args.record, session, bus, DEFAULT_PREFIX))
            except (ValueError, RecordingFailed) as exc:
                return error(errors, exc)
            router = args.router
        suite = evaluate_suite(
            {**specs, "pid": PID_BASELINE},
            scenarios=[SCENARIOS[name] for name in args.scenarios or SUITES[args.suite]],
            episodes=args.episodes,
            first_seed=args.first_seed,
            workers=args.workers,
            loader=load_policy,
            progress=not args.json,
            router=router,
        )
    report = suite.to_json()
    report["acceptance"] = {name: acceptance(suite, name) for name in specs}
    if emit_json(args, report):
        return 0
    console.print(*render_tables(suite, scenarios_per_table=max(1, 6 // (len(specs) + 1))))
    if args.record is not None:
        console.print(f"recording: [bold]{args.record}[/bold] (skybridge inspect / plot it)")
    for name, checks in report["acceptance"].items():
        failed = [check for check, ok in checks.items() if not ok]
        verdict = "all met" if not failed else f"not met: {', '.join(failed)}"
        console.print(f"acceptance ({name}): {verdict}")
    return 0


def policy_specs(paths: list[Path]) -> dict[str, PolicySpec]:
    """Each policy file by its name (its file's stem where two share one); ``ValueError`` for
    a file that does not load as a C172 policy."""
    specs: dict[str, PolicySpec] = {}
    for path in paths:
        if str(path) in (spec.path for spec in specs.values()):
            raise ValueError(f"--policy {path} is given twice")
        name = load_policy(path).name
        if name in specs or name == "pid":
            name = path.stem if path.stem not in specs and path.stem != "pid" else str(path)
        specs[name] = PolicySpec("file", str(path))
    return specs


def emit_json(args: argparse.Namespace, report: dict) -> bool:
    """Write ``report`` to ``--out`` if given; print it with ``--json`` (then True)."""
    if args.out is not None:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(json.dumps(report, indent=1))
    if args.json:
        print(json.dumps(report))
    return args.json


def run_drone(args: argparse.Namespace, console: Console, errors: Console) -> int:
    episodes = 1000 if args.episodes is None else args.episodes
    if episodes < 1:
        return error(errors, "--episodes must be >= 1")
    if args.policy is not None and len(args.policy) > 1:
        return error(errors, "the drone evaluates one --policy at a time")
    path = args.policy[0] if args.policy else SHIPPED_DRONE_POLICY
    try:
        policy = load_policy(path)
    except ValueError as exc:
        return error(errors, exc)
    if not isinstance(policy, BernoulliPolicy) or policy.normalizer.mean.shape != (15,):
        return error(errors, f"{path}: not a drone policy (thruster bits from 15 inputs)")
    with contextlib.ExitStack() as stack:
        on_progress = None
        if not args.json:
            on_progress = stack.enter_context(progress_bar(errors, "flying episodes"))
        report = evaluate_landing(policy, episodes, args.first_seed, on_progress=on_progress)
    result = {"policy": policy.name, **report.to_json()}
    if args.gif is not None:
        frames, ending = episode_frames(policy, args.first_seed)
        result["gif"] = {"path": str(save_gif(frames, args.gif, fps=30)), "ending": ending}
    if emit_json(args, result):
        return 0
    console.print(
        f"{policy.name}: landed {report.landed_pct:.1f}% of {episodes} episodes "
        f"(seeds {args.first_seed}..{args.first_seed + episodes - 1}); crashed "
        f"{report.crashed_pct:.1f}%, out of fuel {report.out_of_fuel_pct:.1f}%, out of bounds "
        f"{report.out_of_bounds_pct:.1f}%, time limit {report.time_limit_pct:.1f}%"
    )
    if "gif" in result:
        console.print(f"episode {args.first_seed}: {result['gif']['ending']}, {args.gif}")
    return 0
