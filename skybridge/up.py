"""``skybridge up``: the embedded default, the whole stack in one command.

In this process, in start order: a Zenoh router on ``--router`` (if the endpoint is taken,
the router there is joined instead), a lockstep C172 bridge, the MCAP recorder (every bus
message into ``DIR/flight.mcap``), with ``--foxglove`` the live Foxglove server (the bus on
``ws://127.0.0.1:8765``, as ``skybridge foxglove`` serves it), the MAVLink adapter (every
aircraft as a MAVLink 2 vehicle on ``--mavlink-out``, where QGroundControl listens), the X-Plane
Connect adapter (UDP ``--xpc-port``), and the autopilot: the shipped policy flying the
scripted mission (``skybridge/mission.py``: a 90 deg turn at 30 s, a 300 ft climb at 80 s, back
to the start's heading and altitude at 160 s), each target put on its bus key as a ground
station would. A live table shows every service and what it has done.

Pace: ``--speed`` is the multiple of real time the autopilot steps at; the default, 1, is
real time, what a ground station watching expects; 0 steps as fast as the bridge answers.
``--duration S`` flies S simulated seconds as one episode, then stops (at speed X that takes
S / X seconds of wall clock, if the bridge keeps up); without it the mission repeats in
episodes of 240 s until Ctrl-C.

Ctrl-C or SIGTERM (or the end of ``--duration``) stops everything in order: the autopilot,
then the adapters, then the recorder (which finishes the MCAP), the bridge and the router.
Then it prints the last episode's figures and writes ``DIR/flight.png`` (altitude and heading
against target, the controls) and ``DIR/summary.json``; ``skybridge plot DIR/flight.mcap``
plots the recording.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import math
import threading
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any, TypeVar

from rich.console import Console
from rich.live import Live
from rich.table import Table

from agent.policy import SHIPPED_C172_POLICY, load_policy
from bridge.embedded import embedded_router, hosted_bridge
from bridge.mavlink import DEFAULT_OUT, MavlinkAdapter
from bridge.options import stop_on_signals
from bridge.protocol import DEFAULT_ROUTER_ENDPOINT
from bridge.xpc import DEFAULT_PORT, XpcServer
from recordings.live import DEFAULT_PORT as LIVE_PORT
from recordings.live import LiveConfig, LiveServer
from recordings.recorder import recording
from skybridge.console import error
from skybridge.fly import Autopilot
from skybridge.mission import MissionFlight

SERVICES = ("router", "bridge", "autopilot", "recorder", "mavlink", "xpc")  # the table's rows
SIM = "c172:hold"
AGENT_NAME = "mission"
RECORDING_NAME = "flight.mcap"
T = TypeVar("T")
STATE_STYLES = {"running": "green", "stopping": "yellow", "stopped": "dim", "failed": "red"}


class StartFailed(RuntimeError):
    """A service could not start (a port taken, a bad endpoint): said in one line."""


@dataclass
class ServiceRow:
    """One service in the status table: its state and a live figure of what it has done."""

    name: str
    state: str = "not started"
    figure: Callable[[], str] = str
    shown: str = ""
    error: str = ""


class StatusBoard:
    """The live status table, one row per service of ``services`` (:data:`SERVICES`, and the
    live Foxglove server's with ``--foxglove``).

    ``service(name)`` is entered before the service starts and left after it has stopped, so
    an :class:`contextlib.ExitStack` that enters them in start order stops them in reverse
    and the board prints each stop as it happens.
    """

    def __init__(self, title: str, console: Console, services: tuple[str, ...]) -> None:
        self.title, self.console = title, console
        self.rows = {name: ServiceRow(name) for name in services}
        self.done = threading.Event()  # a service thread ended: the mission, or a failure
        self._lock = threading.Lock()  # no figure is read while a service starts stopping

    def table(self) -> Table:
        table = Table(title=self.title, title_justify="left")
        table.add_column("service")
        table.add_column("state")
        table.add_column("figure", overflow="fold")
        with self._lock:
            for row in self.rows.values():
                if row.state == "running":
                    row.shown = row.figure()
                style = STATE_STYLES.get(row.state, "")
                state = f"[{style}]{row.state}[/{style}]" if style else row.state
                table.add_row(row.name, state, row.error or row.shown)
        return table

    @contextlib.contextmanager
    def service(self, name: str) -> Iterator[ServiceRow]:
        row = self.rows[name]
        try:
            yield row
        finally:
            if row.state in ("running", "stopping"):
                row.shown = row.figure()
                row.state = "stopped"
                self.console.print(f"stopped {name}: {row.shown}")

    def started(self, stack: contextlib.ExitStack, row: ServiceRow, figure: Callable[[], str]):
        """Mark ``row`` running; the first thing ``stack`` does on its way out is mark it
        stopping (so register this after what closes the service)."""
        row.figure, row.state = figure, "running"
        stack.callback(self._stopping, row)
        self.console.print(f"started {row.name}: {figure()}")

    def started_thread(
        self,
        stack: contextlib.ExitStack,
        row: ServiceRow,
        figure: Callable[[], str],
        target: Callable[[], Any],
        stop: threading.Event,
    ) -> None:
        """Run ``target`` in a thread until ``stop`` is set (which ``stack`` does, then joins
        it, on its way out); when ``target`` returns or fails, :attr:`done` is set."""

        def serve() -> None:
            try:
                target()
            except Exception as exc:  # reported in the table and the exit status
                row.error = f"{type(exc).__name__}: {exc}"
                row.state = "failed"
            finally:
                self.done.set()

        thread = threading.Thread(target=serve, name=row.name, daemon=True)

        def stop_and_join() -> None:
            self._stopping(row)
            stop.set()
            thread.join()

        self.started(stack, row, figure)
        thread.start()
        stack.callback(stop_and_join)

    def _stopping(self, row: ServiceRow) -> None:
        with self._lock:
            if row.state == "running":
                row.state = "stopping"

    @property
    def failures(self) -> list[str]:
        return [f"{row.name}: {row.error}" for row in self.rows.values() if row.error]


def register(subparsers: argparse._SubParsersAction) -> None:
    parser = subparsers.add_parser(
        "up",
        help="the whole stack in one command: router, bridge, the shipped policy flying a "
        "scripted mission, recorder, MAVLink and XPC adapters, with a live status table",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    parser.add_argument(
        "--duration",
        type=float,
        default=None,
        metavar="S",
        help="fly S simulated seconds, then stop everything (default: until Ctrl-C)",
    )
    parser.add_argument(
        "--speed",
        type=float,
        default=1.0,
        metavar="X",
        help="step at X times real time; 0 = lockstep as fast as the bridge answers "
        "(default 1, real time)",
    )
    parser.add_argument(
        "--policy",
        type=Path,
        default=SHIPPED_C172_POLICY,
        help="policy file (default: the shipped agent/policies/c172.pt)",
    )
    parser.add_argument("--seed", type=int, default=0, help="seed of the flight (default 0)")
    parser.add_argument(
        "--out",
        type=Path,
        default=None,
        metavar="DIR",
        help="output folder: flight.mcap, flight.png, summary.json (default runs/up-<time>)",
    )
    parser.add_argument(
        "--router",
        default=DEFAULT_ROUTER_ENDPOINT,
        metavar="ENDPOINT",
        help="where the embedded router listens, or the router to join if one is there "
        f"(default {DEFAULT_ROUTER_ENDPOINT})",
    )
    parser.add_argument(
        "--mavlink-out",
        default=DEFAULT_OUT,
        metavar="CONNECTION",
        help=f"MAVLink connection, as pymavlink writes it (default {DEFAULT_OUT}: "
        "QGroundControl's port; udpin:0.0.0.0:14550 waits for a GCS instead)",
    )
    parser.add_argument(
        "--xpc-port",
        type=int,
        default=DEFAULT_PORT,
        metavar="PORT",
        help=f"UDP port of the X-Plane Connect adapter (default {DEFAULT_PORT})",
    )
    parser.add_argument(
        "--xpc-host",
        default="127.0.0.1",
        help="address the XPC adapter listens on (default 127.0.0.1; 0.0.0.0 serves other hosts)",
    )
    parser.add_argument(
        "--foxglove",
        action="store_true",
        help="add the live Foxglove server (skybridge foxglove) to the stack",
    )
    parser.add_argument(
        "--foxglove-port",
        type=int,
        default=LIVE_PORT,
        metavar="PORT",
        help=f"WebSocket port of the live Foxglove server (default {LIVE_PORT})",
    )
    parser.add_argument(
        "--foxglove-host",
        default="127.0.0.1",
        help="address the live Foxglove server listens on (default 127.0.0.1)",
    )
    parser.set_defaults(handler=run)


def check_arguments(args: argparse.Namespace) -> str | None:
    """The reason the arguments are refused, or ``None``."""
    if args.duration is not None and not (math.isfinite(args.duration) and args.duration > 0):
        return f"--duration must be > 0 simulated seconds, got {args.duration}"
    if not (math.isfinite(args.speed) and args.speed >= 0):
        return f"--speed must be >= 0 (0: as fast as possible), got {args.speed}"
    for option, port in (("--xpc-port", args.xpc_port), ("--foxglove-port", args.foxglove_port)):
        if not 0 <= port <= 65535:
            return f"{option} must be 0..65535, got {port}"
    return None


def run(args: argparse.Namespace) -> int:
    console, errors = Console(), Console(stderr=True)
    problem = check_arguments(args)
    if problem is not None:
        return error(errors, problem)
    try:
        policy = load_policy(args.policy)
    except ValueError as exc:
        return error(errors, exc)
    out = args.out or Path("runs") / time.strftime("up-%Y%m%d-%H%M%S")
    pace = "as fast as possible" if args.speed == 0 else f"{args.speed:g}x real time"
    title = f"skybridge up: {policy.name} flies the mission, {pace}"
    board = StatusBoard(title, console, SERVICES + (("foxglove",) if args.foxglove else ()))
    signalled = threading.Event()
    restore_signals = stop_on_signals(signalled)  # from here on Ctrl-C stops in order
    started = time.monotonic()
    try:
        with contextlib.ExitStack() as stack:
            stack.enter_context(Live(get_renderable=board.table, console=console))
            mission = start_services(stack, board, args, policy, out)
            while not (board.done.is_set() or signalled.wait(0.2)):
                pass
            stopped_by = "signal" if signalled.is_set() else "end of flight"
            console.print(f"stopping everything in order ({stopped_by})")
    except StartFailed as exc:
        return error(errors, exc)
    finally:
        restore_signals()
    wall_s = time.monotonic() - started
    return report(console, errors, board, mission, policy.name, args, out, stopped_by, wall_s)


def start_services(
    stack: contextlib.ExitStack,
    board: StatusBoard,
    args: argparse.Namespace,
    policy: Any,
    out: Path,
) -> MissionFlight:
    """Start every service in order on ``stack`` (which stops them in reverse)."""
    row, router = start(stack, board, "router", lambda: embedded_router(args.router))
    if router is None:
        board.started(stack, row, lambda: f"joined the router on {args.router}")
    else:
        peers = router.info.peers_zid
        board.started(
            stack, row, lambda: f"listening on {args.router}, {len(list(peers()))} peers connected"
        )

    row, bridge = start(stack, board, "bridge", lambda: hosted_bridge(SIM, router=args.router))
    served = bridge.diagnostics
    board.started(
        stack,
        row,
        lambda: (
            f"lockstep, 1 x {SIM} as {bridge.keys.bridge}, {served().served_queries} queries served"
        ),
    )
    session = bridge.session  # the other services share the bridge's session

    row, recorder = start(
        stack, board, "recorder", lambda: recording(session, out / RECORDING_NAME), OSError
    )

    def recorded() -> str:
        size = sum(path.stat().st_size for path in recorder.paths if path.exists())
        return f"{recorder.stats().written} messages, {size / 1e6:.2f} MB in {recorder.path}"

    board.started(stack, row, recorded)

    if args.foxglove:
        config = LiveConfig(host=args.foxglove_host, port=args.foxglove_port)
        row, foxglove = start(
            stack,
            board,
            "foxglove",
            lambda: contextlib.closing(LiveServer(session, config)),
            OSError,
        )
        board.started_thread(
            stack,
            row,
            lambda: (
                f"{foxglove.counts['messages']} messages, {foxglove.counts['derived']} derived, "
                f"to {foxglove.clients} clients on {foxglove.url}"
            ),
            foxglove.serve,
            foxglove.stop,
        )

    row, mavlink = start(
        stack,
        board,
        "mavlink",
        lambda: contextlib.closing(MavlinkAdapter(session, args.mavlink_out)),
    )
    stations = mavlink.ground_stations
    board.started_thread(
        stack,
        row,
        lambda: (
            f"{mavlink.sent} messages sent to {args.mavlink_out}, "
            f"ground stations seen: {len(stations)}"
        ),
        mavlink.run,
        mavlink.stop,
    )

    row, xpc = start(
        stack,
        board,
        "xpc",
        lambda: contextlib.closing(
            XpcServer(session, bridge.keys.bridge, args.xpc_host, args.xpc_port)
        ),
        (LookupError, ValueError),
    )
    host, port = xpc.address
    counts = xpc.counts
    board.started_thread(
        stack,
        row,
        lambda: (
            f"{counts['handled']} datagrams handled, {counts['replies']} replies, "
            f"on udp {host}:{port}"
        ),
        xpc.serve,
        xpc.stop,
    )

    row, autopilot = start(
        stack,
        board,
        "autopilot",
        lambda: contextlib.closing(Autopilot(session, policy, bridge.keys.bridge, name=AGENT_NAME)),
        (ValueError, RuntimeError),
    )
    publisher = session.declare_publisher(autopilot.keys.target)
    stack.callback(publisher.undeclare)
    mission = MissionFlight(autopilot, publisher, args.seed, args.duration, args.speed)
    board.started_thread(stack, row, lambda: describe(mission), mission.fly, autopilot.stop)
    return mission


def start(
    stack: contextlib.ExitStack,
    board: StatusBoard,
    name: str,
    open_service: Callable[[], contextlib.AbstractContextManager[T]],
    failures: type[Exception] | tuple[type[Exception], ...] = ValueError,
) -> tuple[ServiceRow, T]:
    """Open service ``name`` on ``stack`` under its row of ``board``; what it raises of
    ``failures`` (a port taken, a bad endpoint) becomes one :class:`StartFailed` line."""
    row = stack.enter_context(board.service(name))
    try:
        return row, stack.enter_context(open_service())
    except failures as exc:
        raise StartFailed(f"{name}: {exc}") from None


def describe(mission: MissionFlight) -> str:
    """The autopilot's live figure: where it is in the flight, and what it flies to."""
    autopilot = mission.autopilot
    text = (
        f"{mission.steps} steps flown; episode {autopilot.episode}, "
        f"t {autopilot.step / mission.hz:.1f} s"
    )
    target = mission.target
    if target is not None:
        text += f", target {target[0]:.0f} deg / {target[1]:.0f} ft"
    waypoint = mission.next_waypoint()
    if waypoint is not None:
        text += f", next at {waypoint.time_s:.0f} s"
    return text


def report(
    console: Console,
    errors: Console,
    board: StatusBoard,
    mission: MissionFlight,
    policy_name: str,
    args: argparse.Namespace,
    out: Path,
    stopped_by: str,
    wall_s: float,
) -> int:
    """Write the plot and summary of the flight, print its figures and where everything is;
    the exit status (1 if a service failed)."""
    summary = mission.summary()
    plot = mission.plot(out / "flight.png", f"{policy_name}: scripted mission, seed {args.seed}")
    summary.update(
        policy=policy_name,
        seed=args.seed,
        speed=args.speed,
        stopped_by=stopped_by,
        wall_s=wall_s,
        services={row.name: row.error or row.shown for row in board.rows.values()},
        recording=str(out / RECORDING_NAME),
        plot=None if plot is None else str(plot),
    )
    (out / "summary.json").write_text(json.dumps(summary, indent=1))
    console.line()
    table = Table(title=f"{policy_name}: the last episode's figures", title_justify="left")
    table.add_column("figure")
    table.add_column("value", justify="right")
    for key, value in summary.items():
        if key not in ("services", "recording", "plot"):
            table.add_row(key, f"{value:.4g}" if isinstance(value, float) else str(value))
    console.print(table)
    console.print(
        f"recording: [bold]{out / RECORDING_NAME}[/bold] (skybridge inspect / plot / replay "
        "it, or open it in Foxglove Studio)"
    )
    if plot is not None:
        console.print(f"plot: [bold]{plot}[/bold]")
    console.print(f"summary: [bold]{out / 'summary.json'}[/bold]")
    for failure in board.failures:
        errors.print(f"[red]error:[/red] {failure}")
    return 1 if board.failures else 0
