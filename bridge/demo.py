"""``skybridge demo``: the classical baseline flies one seeded episode through the bus.

A router and a bridge start inside the process (the embedded default); the PID autopilot flies
the bridged C172 through a ``RemoteEnv`` exactly as an agent would, then the flight is reported
as a table and a PNG. An in-process recorder on the bridge's session records the bus into
``flight.mcap`` beside them (``--no-record`` turns it off). ``--local`` flies the same episode
in-process, without the bus (and so without a recording).
"""

from __future__ import annotations

import argparse
import contextlib
import json
import time
from pathlib import Path

from rich.console import Console
from rich.progress import BarColumn, Progress, TextColumn, TimeRemainingColumn
from rich.table import Table

from bridge.client import RemoteEnv
from bridge.embedded import embedded_stack
from bridge.protocol import DEFAULT_ROUTER_ENDPOINT
from sim.baseline import PIDAutopilot
from sim.c172 import C172Env
from sim.flight import fly_episode, summarize
from sim.plot import plot_flight
from sim.tasks import TASKS, make_task

# The demo is the one bridge module above recordings/ (which builds on bridge/): it imports the
# recorder where it records, so the rest of bridge/ never loads it.
RECORDING_NAME = "flight.mcap"


def register(subparsers: argparse._SubParsersAction) -> None:
    parser = subparsers.add_parser(
        "demo",
        help="the PID baseline flies one seeded episode through the bus; summary table and plot",
        description="Start an embedded router and bridge, fly one seeded episode of a C172 "
        "task with the classical PID autopilot through the bus, print a summary table and "
        "write a PNG of altitude and heading against target.",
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
    parser.add_argument(
        "--router",
        default=DEFAULT_ROUTER_ENDPOINT,
        metavar="ENDPOINT",
        help="where the embedded router listens, or the router to join if one is there "
        f"(default {DEFAULT_ROUTER_ENDPOINT})",
    )
    parser.add_argument("--local", action="store_true", help="fly in-process, without the bus")
    parser.add_argument(
        "--no-record",
        action="store_true",
        help=f"do not record the bus into DIR/{RECORDING_NAME}",
    )
    parser.add_argument("--json", action="store_true", help="print the summary as JSON")
    parser.set_defaults(handler=run)


def run(args: argparse.Namespace) -> int:
    console = Console()
    options = {} if args.duration is None else {"episode_s": args.duration}
    try:
        task = make_task(args.task, **options)
    except ValueError as exc:
        console.print(f"[red]error:[/red] {exc}")
        return 2
    out = args.out or Path("runs") / time.strftime("demo-%Y%m%d-%H%M%S")
    recorded: Path | None = None
    with contextlib.ExitStack() as stack:
        if args.local:
            env = C172Env(task)
            route = "in-process"
        else:
            bus = stack.enter_context(embedded_stack(f"c172:{args.task}", router=args.router))
            env = RemoteEnv("c172", bridge=bus.bridge.keys.bridge, connect=[bus.connect])
            router = "embedded router" if bus.embedded_router else "joined router"
            route = f"through the bus ({router} {bus.connect})"
            if not args.no_record:
                from recordings.recorder import recording

                recorded = out / RECORDING_NAME
                stack.enter_context(recording(bus.bridge.session, recorded))
        stack.callback(env.close)
        with Progress(
            TextColumn("flying [bold]{task.description}"),
            BarColumn(),
            TextColumn("{task.completed:.0f}/{task.total:.0f} steps"),
            TimeRemainingColumn(),
            console=console,
            transient=True,
            disable=args.json,
        ) as progress:
            bar = progress.add_task(f"{args.task} seed {args.seed}", total=task.max_steps)
            log = fly_episode(
                env,
                PIDAutopilot(agent_hz=task.agent_hz),
                args.seed,
                agent_hz=task.agent_hz,
                options=None if args.local else options or None,
                on_step=lambda n: progress.update(bar, completed=n),
            )
    summary = summarize(log)
    plot = plot_flight(
        log, out / "flight.png", title=f"PID baseline, {args.task}, seed {args.seed}"
    )
    summary["plot"] = str(plot)
    summary["route"] = route
    summary["recording"] = None if recorded is None else str(recorded)
    (out / "summary.json").write_text(json.dumps(summary, indent=2))
    if args.json:
        print(json.dumps(summary))
        return 0
    table = Table(title=f"C172 '{args.task}' task, seed {args.seed}, PID baseline, {route}")
    table.add_column("figure")
    table.add_column("value", justify="right")
    for key, value in summary.items():
        if key not in ("plot", "route", "recording"):
            table.add_row(key, f"{value:.4g}" if isinstance(value, float) else str(value))
    console.print(table)
    if recorded is not None:
        console.print(
            f"recording: [bold]{recorded}[/bold] (skybridge inspect / plot / replay it, "
            "or open it in Foxglove Studio)"
        )
    console.print(f"plot: [bold]{plot}[/bold]")
    return 0
