"""``skybridge demo``: fly one seeded episode with the classical baseline, then report it."""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

from rich.console import Console
from rich.progress import BarColumn, Progress, TextColumn, TimeRemainingColumn
from rich.table import Table

from sim.baseline import PIDAutopilot
from sim.c172 import C172Env
from sim.flight import fly_episode, summarize
from sim.plot import plot_flight
from sim.tasks import TASKS


def register(subparsers: argparse._SubParsersAction) -> None:
    parser = subparsers.add_parser(
        "demo",
        help="fly one seeded episode with the PID baseline; print a summary, write a plot",
        description="Fly one seeded episode of a C172 task with the classical PID autopilot, "
        "print a summary table and write a PNG of altitude and heading against target.",
    )
    parser.add_argument("--task", choices=sorted(TASKS), default="hold", help="task preset")
    parser.add_argument("--seed", type=int, default=0, help="episode seed (default 0)")
    parser.add_argument(
        "--duration",
        type=float,
        default=None,
        metavar="S",
        help="episode length in simulated seconds (default: the task's)",
    )
    parser.add_argument(
        "--out",
        type=Path,
        default=None,
        metavar="DIR",
        help="output folder (default runs/demo-<time>)",
    )
    parser.add_argument("--json", action="store_true", help="print the summary as JSON")
    parser.set_defaults(handler=run)


def run(args: argparse.Namespace) -> int:
    console = Console()
    overrides = {} if args.duration is None else {"episode_s": args.duration}
    try:
        env = C172Env(args.task, **overrides)
    except ValueError as exc:
        console.print(f"[red]error:[/red] {exc}")
        return 2
    out = args.out or Path("runs") / time.strftime("demo-%Y%m%d-%H%M%S")
    policy = PIDAutopilot(agent_hz=env.task.agent_hz)
    try:
        with Progress(
            TextColumn("flying [bold]{task.description}"),
            BarColumn(),
            TextColumn("{task.completed:.0f}/{task.total:.0f} steps"),
            TimeRemainingColumn(),
            console=console,
            transient=True,
            disable=args.json,
        ) as progress:
            bar = progress.add_task(f"{args.task} seed {args.seed}", total=env.task.max_steps)
            log = fly_episode(
                env, policy, args.seed, on_step=lambda n: progress.update(bar, completed=n)
            )
    finally:
        env.close()
    summary = summarize(log)
    plot = plot_flight(
        log, out / "flight.png", title=f"PID baseline, {args.task}, seed {args.seed}"
    )
    summary["plot"] = str(plot)
    (out / "summary.json").write_text(json.dumps(summary, indent=2))
    if args.json:
        print(json.dumps(summary))
        return 0
    table = Table(title=f"C172 '{args.task}' task, seed {args.seed}, PID baseline")
    table.add_column("figure")
    table.add_column("value", justify="right")
    for key, value in summary.items():
        table.add_row(key, f"{value:.4g}" if isinstance(value, float) else str(value))
    console.print(table)
    console.print(f"plot: [bold]{plot}[/bold]")
    return 0
