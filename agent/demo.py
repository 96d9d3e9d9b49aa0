"""``skybridge demo``: the shipped policy flies a scripted mission through the bus.

One command, no external service: a router and a C172 bridge start inside the process (the
embedded default), the autopilot service (:class:`agent.fly.Autopilot`) flies the bridged
aircraft with the shipped policy, and a mission puts new targets on the agent's ``target`` key
at set times, as a ground station would. The bus is recorded to ``flight.mcap``; the flight is
plotted to ``flight.png`` and summarised in ``summary.json``. Then the policy and the PID
baseline fly the seeded scenario suite (S1-S3) and the table is printed.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from rich.console import Console
from rich.progress import BarColumn, Progress, TextColumn
from rich.table import Table

from agent.evaluation import PID_BASELINE, SCENARIOS, PolicySpec, evaluate_suite, render_table
from agent.fly import Autopilot
from agent.policy import load_policy
from bridge.embedded import embedded_stack
from bridge.protocol import DEFAULT_ROUTER_ENDPOINT, AgentTarget, encode
from recordings.recorder import recording
from sim.flight import FlightLog, summarize
from sim.plot import plot_flight

SHIPPED_POLICY = Path(__file__).parent / "policies" / "c172.pt"
RECORDING_NAME = "flight.mcap"


@dataclass(frozen=True)
class Waypoint:
    """At ``time_s`` of simulated time, command ``target``."""

    time_s: float
    target: AgentTarget


# From the seed task's random start (+-300 ft, +-45 deg around 164 deg / 6000 ft): a 90 deg
# turn, a 300 ft climb, then back to the start's target. The policy's governor releases each
# change at 3 deg/s, 300 ft/min up and 500 ft/min down (docs/agent.md).
MISSION = (
    Waypoint(30.0, AgentTarget(heading_deg=254.0)),
    Waypoint(80.0, AgentTarget(altitude_ft=6300.0)),
    Waypoint(160.0, AgentTarget(heading_deg=164.0, altitude_ft=6000.0)),
)


def register(subparsers: argparse._SubParsersAction) -> None:
    parser = subparsers.add_parser(
        "demo",
        help="the shipped policy flies a scripted mission through the bus; then the eval table",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    parser.add_argument("--policy", type=Path, default=SHIPPED_POLICY, help="policy file")
    parser.add_argument("--seed", type=int, default=0, help="seed of the flight (default 0)")
    parser.add_argument(
        "--duration", type=float, default=240.0, metavar="S", help="simulated seconds (240)"
    )
    parser.add_argument(
        "--episodes",
        type=int,
        default=5,
        help="evaluation episodes per scenario and policy (default 5; 0 skips the evaluation)",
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
    parser.add_argument(
        "--no-record", action="store_true", help=f"do not record the bus into DIR/{RECORDING_NAME}"
    )
    parser.add_argument("--json", action="store_true", help="print the summary as JSON")
    parser.set_defaults(handler=run)


def fly_mission(
    autopilot: Autopilot, publisher: Any, seed: int, steps: int, progress: Any
) -> FlightLog:
    """Fly ``steps`` steps of one episode, putting the mission's targets on the bus."""
    hz = autopilot.env.bridge_info.agent_hz
    log = FlightLog(agent_hz=hz)
    due = {round(w.time_s * hz): w.target for w in MISSION if w.time_s * hz < steps}

    def on_step(
        obs: np.ndarray,
        action: np.ndarray,
        reward: float,
        terminated: bool,
        truncated: bool,
        info: dict[str, Any],
    ) -> None:
        log.record(obs, action, reward, terminated, truncated, info)
        progress(len(log.rewards))
        target = due.get(len(log.rewards))
        if target is not None:
            publisher.put(encode(target))
            # Lockstep waits for the put, so the target takes effect on the next step.
            deadline = time.monotonic() + 2.0
            while autopilot.targets.empty() and time.monotonic() < deadline:
                time.sleep(0.001)

    autopilot.fly_lockstep(
        steps, seed, pace=0.0, on_step=on_step, options={"episode_s": steps / hz}
    )
    return log


def run(args: argparse.Namespace) -> int:
    console, errors = Console(), Console(stderr=True)
    if args.duration <= 0 or args.episodes < 0:
        errors.print("[red]error:[/red] --duration must be > 0 and --episodes >= 0")
        return 2
    try:
        policy = load_policy(args.policy)
    except ValueError as exc:
        errors.print(f"[red]error:[/red] {exc}")
        return 2
    out = args.out or Path("runs") / time.strftime("demo-%Y%m%d-%H%M%S")
    recorded = None if args.no_record else out / RECORDING_NAME
    with contextlib.ExitStack() as stack:
        bus = stack.enter_context(embedded_stack("c172:hold", router=args.router))
        session = bus.bridge.session
        stack.enter_context(recording(session, recorded))
        autopilot = Autopilot(session, policy, bus.bridge.keys.bridge, name="demo")
        stack.callback(autopilot.close)
        publisher = session.declare_publisher(autopilot.keys.target)
        stack.callback(publisher.undeclare)
        steps = round(args.duration * autopilot.env.bridge_info.agent_hz)
        with Progress(
            TextColumn("flying the mission"),
            BarColumn(),
            TextColumn("{task.completed:.0f}/{task.total:.0f} steps"),
            console=console,
            transient=True,
            disable=args.json,
        ) as progress:
            bar = progress.add_task("mission", total=steps)
            log = fly_mission(
                autopilot, publisher, args.seed, steps, lambda n: progress.update(bar, completed=n)
            )
        router = "embedded router" if bus.embedded_router else "joined router"
        route = f"through the bus ({router} {bus.connect})"
    summary: dict[str, Any] = summarize(log)
    summary["policy"] = policy.name
    summary["targets_commanded"] = len(MISSION)
    summary["route"] = route
    summary["plot"] = str(
        plot_flight(
            log, out / "flight.png", title=f"{policy.name}: scripted mission, seed {args.seed}"
        )
    )
    summary["recording"] = None if recorded is None else str(recorded)
    if args.episodes:
        suite = evaluate_suite(
            {policy.name: PolicySpec("file", str(args.policy)), "pid": PID_BASELINE},
            scenarios=SCENARIOS.values(),
            episodes=args.episodes,
            loader=load_policy,
            progress=not args.json,
        )
        summary["evaluation"] = suite.to_json()
    (out / "summary.json").write_text(json.dumps(summary, indent=1))
    if args.json:
        print(json.dumps(summary))
        return 0
    table = Table(title=f"{policy.name} flies a scripted mission {route}, seed {args.seed}")
    table.add_column("figure")
    table.add_column("value", justify="right")
    for key, value in summary.items():
        if key not in ("plot", "route", "recording", "evaluation"):
            table.add_row(key, f"{value:.4g}" if isinstance(value, float) else str(value))
    console.print(table)
    if args.episodes:
        console.print(render_table(suite))
    if recorded is not None:
        console.print(
            f"recording: [bold]{recorded}[/bold] (skybridge inspect / plot / replay "
            "it, or open it in Foxglove Studio)"
        )
    console.print(f"plot: [bold]{summary['plot']}[/bold]")
    return 0
