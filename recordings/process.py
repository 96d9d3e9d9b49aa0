"""``--record PATH`` of the agent's commands: ``skybridge record`` in a child process.

A training loop is one Python thread that acts, steps and learns. A recorder inside it would
take the GIL for every sample (a ``State`` per aircraft and step) and for every message it
writes, and the loop would wait for it. So ``skybridge agent train``, ``fly`` and ``eval`` run
the recorder command itself, the same :class:`~recordings.recorder.Recorder`, in a process of
its own on the same bus: it joins the endpoints the command joins, under the same Zenoh config
and prefix, and records everything under the prefix. The block starts once the recorder's
subscription has reached the command's session, so nothing the command does inside it is
missed; leaving it stops the recorder with SIGTERM, which finishes the file. The recorder has
its own session (a Ctrl-C on the terminal reaches the command alone, which then stops it in
order) and stops by itself if the command dies (``--stop-with-parent``), so a killed command
leaves a finished file, not a recorder running on.

    from bridge.options import bus_argv
    from recordings.process import add_record_argument, recording_process

    add_record_argument(parser)  # adds --record PATH
    ...
    with recording_process(args.record, session, bus_argv(args), args.prefix):
        train(...)  # a no-op block when args.record is None
"""

from __future__ import annotations

import argparse
import contextlib
import functools
import subprocess
import sys
import tempfile
import threading
import time
import uuid
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import IO

import zenoh
from rich.console import Console

from bridge.protocol import ServiceKeys
from recordings.recorder import parse_stop_line

READY_S = 30.0  # for the recorder to start and its subscription to reach the command
STOP_S = 60.0  # for it to write what it holds and finish the file after SIGTERM


class RecordingFailed(RuntimeError):
    """The recorder could not start, could not reach the bus, or did not finish its file."""


@dataclass(frozen=True)
class RecordingSummary:
    """What the recorder wrote, from the line it prints when it stops."""

    path: Path
    written: int
    channels: int
    derived: int
    dropped: int


class RecorderProcess:
    """``skybridge record -o PATH`` in a child process on ``session``'s bus (see the module
    docstring). ``bus`` holds the command-line options that put a command on that bus, as
    :func:`bridge.options.bus_argv` gives them; ``prefix`` is the key prefix recorded."""

    def __init__(
        self,
        path: str | Path,
        session: zenoh.Session,
        bus: Sequence[str],
        prefix: str,
        ready_s: float = READY_S,
    ) -> None:
        self.path = Path(path)
        self.name = f"record-{uuid.uuid4().hex[:8]}"
        self._outcome: RecordingSummary | RecordingFailed | None = None
        command = [sys.executable, "-m", "skybridge", "record", "-o", str(self.path)]
        command += ["--name", self.name, "--prefix", prefix, "--stop-with-parent", *bus]
        # Its output goes to files, not pipes: a recorder whose command died must still be able
        # to write its last lines, and finish its file.
        self._files = contextlib.ExitStack()
        self._out = self._files.enter_context(tempfile.TemporaryFile("w+"))  # noqa: SIM115
        self._err = self._files.enter_context(tempfile.TemporaryFile("w+"))  # noqa: SIM115
        self.process = subprocess.Popen(
            command, stdout=self._out, stderr=self._err, text=True, start_new_session=True
        )
        try:
            self._wait_ready(session, ServiceKeys("recorder", self.name, prefix).token, ready_s)
        except BaseException:
            self.process.kill()
            self.process.wait()
            self._files.close()
            raise

    @staticmethod
    def _read(file: IO[str]) -> str:
        file.seek(0)
        return file.read()

    def _said(self) -> str:
        """What the recorder wrote on stderr, on one line."""
        return " ".join(self._read(self._err).split()) or "no output"

    def _wait_ready(self, session: zenoh.Session, key: str, ready_s: float) -> None:
        """Until the recorder's liveliness token (declared once it has subscribed) reaches
        ``session``, and a publisher of ours on a key it records sees the subscription."""
        up = threading.Event()
        token = session.liveliness().declare_subscriber(key, lambda _: up.set(), history=True)
        probe = session.declare_publisher(key)  # never put: only its matching status is read
        try:
            deadline = time.monotonic() + ready_s
            while not (up.is_set() and probe.matching_status.matching):
                if self.process.poll() is not None:
                    raise RecordingFailed(f"the recorder exited: {self._said()}")
                if time.monotonic() > deadline:
                    raise RecordingFailed(
                        f"the recorder did not reach this command's bus within {ready_s:g} s "
                        "(is a router running where the command connects?)"
                    )
                time.sleep(0.02)
        finally:
            probe.undeclare()
            token.undeclare()

    def close(self, timeout_s: float = STOP_S) -> RecordingSummary:
        """SIGTERM, then wait for the finished file; ``RecordingFailed`` if it went wrong.
        Closing again gives the same summary, or the same error."""
        if self._outcome is None:
            try:
                self._outcome = self._stop(timeout_s)
            except RecordingFailed as failure:
                self._outcome = failure
            finally:
                self._files.close()
        if isinstance(self._outcome, RecordingFailed):
            raise self._outcome
        return self._outcome

    def _stop(self, timeout_s: float) -> RecordingSummary:
        if self.process.poll() is None:
            self.process.terminate()
        try:
            self.process.wait(timeout=timeout_s)
        except subprocess.TimeoutExpired:
            self.process.kill()
            self.process.wait()
            raise RecordingFailed(
                f"the recorder did not finish {self.path} within {timeout_s:g} s; killed "
                f"(salvage it with: skybridge inspect --recover {self.path})"
            ) from None
        counts = parse_stop_line(self._read(self._out))
        if self.process.returncode != 0 or counts is None:
            raise RecordingFailed(
                f"the recorder failed (exit status {self.process.returncode}): {self._said()}"
            )
        return RecordingSummary(self.path, *counts)


@contextlib.contextmanager
def recording_process(
    path: str | Path | None, session: zenoh.Session, bus: Sequence[str], prefix: str
) -> Iterator[RecorderProcess | None]:
    """Record ``session``'s bus into ``path`` in a child process for the duration of the block
    (see the module docstring); ``path=None`` records nothing (yields ``None``)."""
    if path is None:
        yield None
        return
    recorder = RecorderProcess(path, session, bus, prefix)
    try:
        yield recorder
    finally:
        recorder.close()


def reports_recording_failure(
    run: Callable[[argparse.Namespace], int],
) -> Callable[[argparse.Namespace], int]:
    """Wrap a command's ``run(args)``: a recorder that failed on the way (it died, or did not
    finish its file) is an ``error:`` line and exit status 1 when the command ends, not a
    traceback; what the command itself wrote (checkpoints, policies) is kept."""

    @functools.wraps(run)
    def wrapped(args: argparse.Namespace) -> int:
        try:
            return run(args)
        except RecordingFailed as exc:
            Console(stderr=True).print(f"[red]error:[/red] --record: {exc}", highlight=False)
            return 1

    return wrapped


def add_record_argument(parser: argparse.ArgumentParser) -> None:
    """``--record PATH``: record the bus into an MCAP file while the command runs."""
    parser.add_argument(
        "--record",
        type=Path,
        default=None,
        metavar="PATH",
        help="record every bus message into this MCAP file while the command runs, with "
        "skybridge record in a process of its own on the same bus (open it with skybridge "
        "inspect / plot / replay, or in Foxglove Studio)",
    )
