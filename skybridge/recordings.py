"""``skybridge record``, ``replay``, ``inspect`` and ``plot``: MCAP recordings of the bus.

A bad file (missing, empty, not MCAP, unfinished, corrupt) is one line on stderr and exit
status 2, never a traceback; ``inspect --recover`` salvages an unfinished one.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import threading
import time
from pathlib import Path

from rich.console import Console
from rich.live import Live
from rich.table import Table

from bridge.options import (
    add_bus_arguments,
    add_service_name_argument,
    open_bus_session,
    stop_on_signals,
)
from bridge.protocol import ServiceKeys
from recordings.inspect import Inspection, RecoverReport, inspect_recording, recover
from recordings.plot import plot_recording
from recordings.reader import RecordingError
from recordings.recorder import Recorder, RecorderConfig, RecorderStats, stop_line
from recordings.replay import ReplayConfig, replay
from skybridge.console import error, failed, progress_bar


def _signalled() -> threading.Event:
    """An event set by SIGINT or SIGTERM (so the command can finish its file and exit)."""
    stop = threading.Event()
    stop_on_signals(stop)
    return stop


def _file_command(
    subparsers: argparse._SubParsersAction, name: str, help: str, description: str
) -> argparse.ArgumentParser:
    """A subcommand that reads one recording, its first argument."""
    parser = subparsers.add_parser(name, help=help, description=description)
    parser.add_argument("file", type=Path, metavar="FILE", help="the MCAP recording")
    return parser


def _add_keys(parser: argparse.ArgumentParser, what: str) -> None:
    parser.add_argument(
        "--keys",
        nargs="+",
        action="extend",
        default=[],
        metavar="EXPR",
        help=f"Zenoh key expressions to {what} (default: everything under the prefix; "
        "'**' never matches a chunk that starts with '@', name such keys explicitly)",
    )


# -- record -------------------------------------------------------------------------------------


def register_record(subparsers: argparse._SubParsersAction) -> None:
    parser = subparsers.add_parser(
        "record",
        help="record every bus message into an MCAP file (Foxglove-ready)",
        description="Subscribe to the bus and write every message into MCAP: one channel per "
        "key with the protocol's JSON Schema, zstd chunks flushed at least every second, plus "
        "Foxglove well-known channels (map, 3D, log). SIGTERM or Ctrl-C finishes the file.",
    )
    parser.add_argument(
        "-o",
        "--output",
        default=None,
        metavar="PATH",
        help="the MCAP file, or a folder (one that exists, or PATH ending in /) for "
        "record-<time>.mcap in it (default runs/); with rotation, NAME-000.mcap, ...",
    )
    _add_keys(parser, "record")
    parser.add_argument(
        "--rotate-mb", type=float, default=None, metavar="MB", help="new file past this size"
    )
    parser.add_argument(
        "--rotate-s", type=float, default=None, metavar="S", help="new file every S seconds"
    )
    parser.add_argument(
        "--duration", type=float, default=None, metavar="S", help="stop after S seconds"
    )
    parser.add_argument(
        "--no-foxglove", action="store_true", help="raw bus channels only, no derived ones"
    )
    parser.add_argument("--fsync", action="store_true", help="fsync at every flush")
    parser.add_argument(
        "--stop-with-parent",
        action="store_true",
        help="also stop (finishing the file) when the process that started this one exits, "
        "as the recorder of an agent command's --record does",
    )
    add_service_name_argument(parser, "recorder")
    add_bus_arguments(parser)
    parser.set_defaults(handler=run_record)


def recording_path(output: str | None) -> Path:
    """``-o``: the file itself, or a folder (existing, or written with a trailing ``/``) that
    gets a new ``record-<time>.mcap``, so a restarted recorder never overwrites a recording."""
    name = time.strftime("record-%Y%m%d-%H%M%S.mcap")
    if output is None:
        return Path("runs") / name
    if output.endswith("/") or Path(output).is_dir():
        return Path(output) / name
    return Path(output)


def _status(stats: RecorderStats, path: Path, elapsed: float) -> str:
    return (
        f"recording [bold]{path}[/bold]: {stats.written} messages on {stats.channels} channels "
        f"({stats.derived} Foxglove), {stats.dropped} dropped, {elapsed:.0f} s"
    )


def _yield_on_wakeup() -> None:
    """Run this process (and the threads it starts) under ``SCHED_BATCH``: the same share of
    the CPU, but a recorder that wakes for a sample does not preempt a process that is running,
    such as the lockstep loop of a training it records. Where the OS has no such policy the
    recorder runs as it is."""
    with contextlib.suppress(AttributeError, OSError):
        os.sched_setscheduler(0, os.SCHED_BATCH, os.sched_param(0))


def run_record(args: argparse.Namespace) -> int:
    console = Console(stderr=True)
    _yield_on_wakeup()  # before the session and the writer start their threads
    parent = os.getppid()
    path = recording_path(args.output)
    try:
        service = ServiceKeys("recorder", args.name, args.prefix)
        config = RecorderConfig(
            keys=tuple(args.keys),
            prefix=args.prefix,
            rotate_bytes=None if args.rotate_mb is None else int(args.rotate_mb * 1e6),
            rotate_s=args.rotate_s,
            foxglove=not args.no_foxglove,
            fsync=args.fsync,
        )
        if args.duration is not None and args.duration <= 0:
            raise ValueError(f"--duration must be positive, got {args.duration}")
        session = open_bus_session(args)
    except ValueError as exc:
        return error(console, exc)
    stop = _signalled()
    recorder = Recorder(session, path, config)
    try:
        recorder.start()
    except OSError as exc:
        session.close()
        return error(console, f"{path}: {exc.strerror or exc}")
    token = session.liveliness().declare_token(service.token)
    started = time.monotonic()
    problem = None
    try:
        console.print(f"recording {', '.join(config.expressions)} into {path}; Ctrl-C stops")
        with Live(console=console, transient=True, auto_refresh=False) as live:
            while not stop.wait(1.0 if args.duration is None else min(1.0, args.duration)):
                elapsed = time.monotonic() - started
                live.update(_status(recorder.stats(), path, elapsed), refresh=True)
                if args.duration is not None and elapsed >= args.duration:
                    break
                if args.stop_with_parent and os.getppid() != parent:
                    break
                # A recorder that no longer records must not look healthy: its token goes.
                if (problem := recorder.problem()) is not None:
                    break
    finally:
        token.undeclare()
        # A stalled writer may never come back to finish the file: what it flushed is on
        # disk, and ``inspect --recover`` salvages it.
        stalled = problem is not None and not recorder.error
        stats = None if stalled else recorder.close()
        session.close()
    if stats is None:
        return failed(console, f"{problem}; {path} is unfinished (--recover)")
    print(stop_line(stats, recorder.paths))
    if stats.error:
        return failed(console, f"the recorder failed: {stats.error}")
    return 0


# -- replay -------------------------------------------------------------------------------------


def register_replay(subparsers: argparse._SubParsersAction) -> None:
    parser = _file_command(
        subparsers,
        "replay",
        help="republish a recording onto the bus with its recorded timing",
        description="Publish a recording's bus channels again, payloads unchanged, with the "
        "recorded timing (or faster): live tools and recorders see the same stream.",
    )
    pace = parser.add_mutually_exclusive_group()
    pace.add_argument(
        "--speed", type=float, default=1.0, metavar="X", help="x recorded timing (default 1)"
    )
    pace.add_argument(
        "--as-fast-as-possible", action="store_true", help="no pauses between messages"
    )
    _add_keys(parser, "replay")
    parser.add_argument("--loop", action="store_true", help="start again at the end")
    parser.add_argument(
        "--wait",
        type=float,
        default=2.0,
        metavar="S",
        help="wait up to S seconds for a subscriber before the first message (default 2)",
    )
    add_bus_arguments(parser)
    parser.set_defaults(handler=run_replay)


def run_replay(args: argparse.Namespace) -> int:
    console = Console(stderr=True)
    try:
        config = ReplayConfig(
            speed=None if args.as_fast_as_possible else args.speed,
            keys=tuple(args.keys),
            loop=args.loop,
            wait_s=args.wait,
        )
        inspect_recording(args.file)  # a bad file fails here, before the bus is touched
        session = open_bus_session(args)
    except (RecordingError, ValueError) as exc:
        return error(console, exc)
    stop = _signalled()
    try:
        with console.status("replaying") as status:
            stats = replay(
                session,
                args.file,
                config,
                stop,
                on_message=lambda n: n % 1000 or status.update(f"replaying: {n} messages"),
            )
    except RecordingError as exc:
        return error(console, exc)
    finally:
        session.close()
    print(
        f"replayed {stats.published} messages on {stats.topics} keys in {stats.wall_s:.2f} s "
        f"({stats.passes} full passes, at most {stats.max_late_s * 1e3:.1f} ms behind schedule)"
    )
    return 0


# -- inspect ------------------------------------------------------------------------------------


def register_inspect(subparsers: argparse._SubParsersAction) -> None:
    parser = _file_command(
        subparsers,
        "inspect",
        help="topics, counts, rates, duration and episodes of a recording; --recover salvages",
        description="Summarise a recording: topics, message counts and rates, duration, and "
        "the episodes with their outcomes. --recover salvages an unfinished file (its writer "
        "was killed) into a valid one and reports what was lost.",
    )
    parser.add_argument("--json", action="store_true", help="print JSON")
    parser.add_argument(
        "--recover", action="store_true", help="salvage an unfinished file into a valid one"
    )
    parser.add_argument(
        "-o",
        "--output",
        type=Path,
        default=None,
        metavar="PATH",
        help="with --recover: where the valid file goes (default FILE-recovered.mcap)",
    )
    parser.set_defaults(handler=run_inspect)


def run_inspect(args: argparse.Namespace) -> int:
    console = Console(stderr=True)
    report: RecoverReport | None = None
    try:
        path = args.file
        if args.recover:
            out = args.output or path.with_name(f"{path.stem}-recovered{path.suffix or '.mcap'}")
            with progress_bar(console, f"recovering {path}") as on_progress:
                report = recover(path, out, on_progress)
            path = out
        found = inspect_recording(path)
    except (RecordingError, OSError) as exc:
        return error(console, exc)
    if args.json:
        data = found.to_dict()
        if report is not None:
            data["recovered"] = report.to_dict()
        print(json.dumps(data))
        return 0
    out_console = Console()
    if report is not None:
        out_console.print(_describe_recovery(report), highlight=False)
    _print_inspection(out_console, found)
    return 0


def _describe_recovery(report: RecoverReport) -> str:
    if report.finished:
        return f"{report.source} was finished; copied all {report.messages} messages"
    losses = []
    if report.damaged_chunks:
        spans = sum(end - start for start, end in report.damaged_chunks) / 1e9
        losses.append(
            f"skipped {len(report.damaged_chunks)} damaged chunks (CRC or compression) of "
            f"messages logged over {spans:.3f} s"
        )
    if report.reason:
        cut = f"lost the end of the file ({report.reason})"
        if report.lost_span_ns is not None:
            start, end = report.lost_span_ns
            cut += f": a cut chunk of messages logged over {(end - start) / 1e9:.3f} s"
        losses.append(cut)
    lost = "; ".join(losses) or "it had no footer"
    return (
        f"recovered {report.messages} messages into {report.output}; {lost} "
        f"({report.bytes_lost} of {report.bytes_total} bytes)"
    )


def _print_inspection(console: Console, found: Inspection) -> None:
    console.print(
        f"[bold]{found.path}[/bold]: {found.messages} messages in {found.chunks} chunks over "
        f"{found.duration_s:.2f} s, written by {found.library}",
        highlight=False,
    )
    topics = Table(title="topics")
    for column in ("topic", "schema", "source"):
        topics.add_column(column, overflow="fold")
    topics.add_column("messages", justify="right")
    topics.add_column("rate [Hz]", justify="right")
    for t in found.topics:
        topics.add_row(t.topic, t.schema or "(none)", t.source, str(t.messages), f"{t.rate_hz:.4g}")
    console.print(topics)
    if found.unknown_keys:
        console.print(f"recorded without a schema (keys outside the layout): {found.unknown_keys}")
    episodes = Table(title="episodes")
    for column in ("aircraft", "episode", "seed", "start [s]", "end [s]", "steps", "outcome"):
        episodes.add_column(column)
    for e in found.episodes:
        episodes.add_row(
            e.aircraft,
            str(e.episode),
            e.seed or "-",
            "before" if e.start_s is None else f"{e.start_s:.2f}",
            "-" if e.end_s is None else f"{e.end_s:.2f}",
            "-" if e.steps is None else str(e.steps),
            e.outcome,
        )
    console.print(episodes)


# -- plot ---------------------------------------------------------------------------------------


def register_plot(subparsers: argparse._SubParsersAction) -> None:
    parser = _file_command(
        subparsers,
        "plot",
        help="PNG of altitude / heading / airspeed against target and the four controls",
        description="Plot one aircraft of a recording: altitude and heading against target, "
        "airspeed, and the four controls over time, with the episode boundaries marked.",
    )
    parser.add_argument(
        "-o", "--output", type=Path, default=None, metavar="PNG", help="default FILE.png"
    )
    parser.add_argument(
        "--aircraft",
        default=None,
        metavar="SIM/BRIDGE/I",
        help="which aircraft (default the first, e.g. c172/embedded/0)",
    )
    parser.set_defaults(handler=run_plot)


def run_plot(args: argparse.Namespace) -> int:
    console = Console(stderr=True)
    out = args.output or args.file.with_suffix(".png")
    try:
        with progress_bar(console, f"reading {args.file}") as on_progress:
            written = plot_recording(args.file, out, args.aircraft, on_progress=on_progress)
    except (RecordingError, OSError) as exc:
        return error(console, exc)
    print(f"plot: {written}")
    return 0
