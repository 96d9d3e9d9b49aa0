"""Record every bus message into MCAP: :class:`Recorder`, in-process on any Zenoh session.

One channel per key, topic = the Zenoh key, ``json`` messages with the ``jsonschema`` of the
key's protocol message (:func:`bridge.protocol.json_schema`, chosen by the key's last chunk; see
:mod:`recordings.channels`). A key outside the layout is still recorded, schemaless (schema id
0: ``json`` if its first payload parses as JSON, else Zenoh's encoding name) and flagged
``"schema": "unknown"`` in its channel metadata. A payload that fails its schema is recorded
as it came (counted in ``invalid``): a recording keeps what was on the bus.

Log time is the receive time, publish time the message's own ``stamp_ns`` where it has one
(else the receive time), both in ns since the epoch. Chunks are zstd-compressed and closed at
least every ``flush_s`` seconds (0.5 by default), then the stream is flushed to the OS: a
``kill -9`` loses at most the last second, and ``skybridge inspect --recover`` turns the
unfinished file into a valid one. :meth:`Recorder.close` (the CLI calls it on SIGTERM and
Ctrl-C) finishes the file with its summary and index. Files rotate by size or by duration
(``NAME-000.mcap``, ``NAME-001.mcap``, ... when either limit is set).

Beside the raw channels go Foxglove well-known messages derived from ``States`` and ``Event``
(:mod:`recordings.foxglove`), so Foxglove Studio shows the flight with no setup.

The subscriber callback only stamps the sample and queues it; a writer thread does the rest.
What the queue cannot hold (``max_queue`` samples) is dropped and counted, never blocked on.
While samples keep coming the writer drains the queue every 20 ms instead of waking for each
one (see :meth:`Recorder._run`): on a training bus that publishes a ``States`` per bridge and
step, per-sample wake-ups cost more CPU than the writing does.

Zenoh's ``*`` and ``**`` never match a chunk that starts with ``@``: to record such keys, name
them in ``keys`` explicitly. Lockstep ``step`` / ``reset`` queries are request and reply, not
publications, so a recorder never sees them; the ``States`` published after every step carries
the flight, and ``Event`` its episodes.

``recording(session, path)`` records ``session``'s bus for the duration of a block, in this
process (``skybridge up`` does). The agent's ``--record`` runs the ``skybridge record`` command
in a child process instead (:mod:`recordings.process`), off the training loop's GIL.
"""

from __future__ import annotations

import contextlib
import dataclasses
import json
import logging
import os
import queue
import re
import threading
import time
from collections.abc import Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import mcap
import zenoh
from mcap.writer import CompressionType, Writer

from bridge.protocol import (
    DEFAULT_PREFIX,
    PROTOCOL_VERSION,
    ProtocolError,
    check_prefix,
    decode,
)
from recordings import foxglove
from recordings.channels import SCHEMA_ENCODING, ChannelInfo, bus_channel, derived_channel

log = logging.getLogger(__name__)
LIBRARY = f"skybridge-recorder/{PROTOCOL_VERSION} mcap-python/{mcap.__version__}"
METADATA_NAME = "skybridge.recording"
_STOP = object()
_QUIET_S = 0.05
# On close, what was published just before (a lockstep bridge puts a step's states after its
# reply) is still on its way: wait until the stream pauses this long, at most _LINGER_MAX_S.
_LINGER_QUIET_S = 0.1
_LINGER_MAX_S = 1.0
# How long the writer lets a burst of samples gather (see Recorder._run): 20 ms took 13 % less
# CPU a message than 5 ms at 2,500 States a second, and is far inside the flush interval.
_POLL_S = 0.02
# A writer that has written nothing for this long while samples wait has stalled: the record
# command then withdraws its liveliness token and exits (a slow disk flushes far faster).
STALL_S = 10.0
_SEQUENCE_MASK = 0xFFFFFFFF


@dataclass(frozen=True)
class RecorderConfig:
    """How a :class:`Recorder` records. ``keys`` empty means everything under ``prefix``."""

    keys: tuple[str, ...] = ()
    prefix: str = DEFAULT_PREFIX
    rotate_bytes: int | None = None  # start a new file past this size
    rotate_s: float | None = None  # ... or after this many seconds
    flush_s: float = 0.5  # a received message reaches the OS within this time
    chunk_bytes: int = 256 * 1024  # uncompressed chunk size before a chunk is closed early
    foxglove: bool = True  # derive Foxglove well-known channels
    foxglove_hz: float = 10.0  # location and transform per aircraft and simulated second
    foxglove_budget_hz: float = 500.0  # ... and per wall-clock second over all aircraft
    max_queue: int = 1_000_000  # samples waiting for the writer; beyond, they are dropped
    fsync: bool = False  # also fsync at every flush (power loss, not just a killed process)

    def __post_init__(self) -> None:
        check_prefix(self.prefix)
        if self.rotate_bytes is not None and self.rotate_bytes < 4096:
            raise ValueError(f"rotate_bytes must be at least 4096, got {self.rotate_bytes}")
        if self.rotate_s is not None and self.rotate_s <= 0:
            raise ValueError(f"rotate_s must be positive, got {self.rotate_s}")
        if not 0 < self.flush_s <= 1.0:
            raise ValueError(f"flush_s must be in (0, 1] seconds, got {self.flush_s}")
        if self.foxglove_hz <= 0 or self.foxglove_budget_hz <= 0:
            raise ValueError("foxglove_hz and foxglove_budget_hz must be positive")
        for key in self.keys:
            try:
                zenoh.KeyExpr(key)
            except zenoh.ZError as exc:
                raise ValueError(f"bad key expression {key!r}: {exc}") from None

    @property
    def expressions(self) -> tuple[str, ...]:
        """The key expressions to subscribe to, without ones another already includes."""
        wanted = self.keys or (f"{self.prefix}/**",)
        kept: list[zenoh.KeyExpr] = []
        for expr in (zenoh.KeyExpr(k) for k in wanted):
            if not any(k.includes(expr) for k in kept):
                kept = [k for k in kept if not expr.includes(k)] + [expr]
        return tuple(str(e) for e in kept)

    @property
    def rotates(self) -> bool:
        return self.rotate_bytes is not None or self.rotate_s is not None


@dataclass(frozen=True)
class RecorderStats:
    received: int  # samples the subscriber saw
    written: int  # bus messages written (derived Foxglove messages not counted)
    dropped: int  # samples lost: queue full, or the writer failed
    invalid: int  # written, but their payload failed the key's schema
    derived: int  # Foxglove messages written
    channels: int
    files: int
    error: str  # the writer's failure, or ""


_STOP_LINE = re.compile(
    r"recorded (\d+) messages on (\d+) channels \((\d+) Foxglove messages\), (\d+) dropped, into "
)


def stop_line(stats: RecorderStats, paths: Sequence[Path]) -> str:
    """The line ``skybridge record`` prints when it stops; :func:`parse_stop_line` reads it."""
    files = ", ".join(str(path) for path in paths)
    return (
        f"recorded {stats.written} messages on {stats.channels} channels "
        f"({stats.derived} Foxglove messages), {stats.dropped} dropped, into {files}"
    )


def parse_stop_line(text: str) -> tuple[int, int, int, int] | None:
    """``(written, channels, derived, dropped)`` from a :func:`stop_line` in ``text``."""
    found = _STOP_LINE.search(text)
    if found is None:
        return None
    written, channels, derived, dropped = (int(group) for group in found.groups())
    return written, channels, derived, dropped


@dataclass
class _Channel:
    info: ChannelInfo
    sequence: int = 0


@dataclass
class _File:
    path: Path
    stream: Any
    writer: Writer
    opened: float
    schemas: dict[str, int] = field(default_factory=dict)
    channels: dict[str, int] = field(default_factory=dict)


class Recorder:
    """Records the bus seen by ``session`` into ``path`` (see the module docstring).

    ``config`` (a :class:`RecorderConfig`) and keyword overrides of its fields, for example
    ``Recorder(session, "runs/a.mcap", keys=("skybridge/c172/**",), rotate_s=600)``. Call
    :meth:`start`, then :meth:`close` (or use it as a context manager). ``paths`` lists the
    files written so far.
    """

    def __init__(
        self,
        session: zenoh.Session,
        path: str | Path,
        config: RecorderConfig | None = None,
        **overrides: Any,
    ) -> None:
        if "keys" in overrides:
            overrides["keys"] = tuple(overrides["keys"] or ())
        self.config = dataclasses.replace(config or RecorderConfig(), **overrides)
        self.session = session
        self.path = Path(path)
        self.paths: list[Path] = []
        self._queue: queue.SimpleQueue[Any] = queue.SimpleQueue()
        self._subscribers: list[Any] = []
        self._thread: threading.Thread | None = None
        self._channels: dict[str, _Channel] = {}
        self._deriver = foxglove.Deriver(
            hz=self.config.foxglove_hz, budget_hz=self.config.foxglove_budget_hz
        )
        self._file: _File | None = None
        self._dequeued = self._written = self._invalid = self._derived = 0
        self._dropped = 0
        self._drop_lock = threading.Lock()
        self._failed = False
        self._last_sample = time.monotonic()
        # What problem() last saw written, and when: the writer's progress, watched from outside.
        self._watched = (0, time.monotonic())
        self._refused_keys: set[str] = set()
        self._closed = False  # the writer has finished: later samples count as dropped
        self.error = ""

    # -- lifecycle ------------------------------------------------------------------------------

    def start(self) -> Recorder:
        """Open the first file and subscribe; samples arriving from now on are recorded."""
        if self._thread is not None:
            raise RuntimeError("the recorder is already started")
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._open_file()
        self._thread = threading.Thread(target=self._run, name="recorder-writer", daemon=True)
        self._thread.start()
        self._subscribers = [
            self.session.declare_subscriber(expr, self._on_sample)
            for expr in self.config.expressions
        ]
        return self

    def close(self) -> RecorderStats:
        """Let the messages on their way arrive (until none has come for a moment, at most a
        second), unsubscribe, write what is queued, and finish the file (summary, index,
        footer)."""
        give_up = time.monotonic() + _LINGER_MAX_S
        while self._subscribers and time.monotonic() < give_up:
            if time.monotonic() - self._last_sample >= _LINGER_QUIET_S:
                break
            time.sleep(0.01)
        for subscriber in self._subscribers:
            subscriber.undeclare()
        self._subscribers.clear()
        if self._thread is not None:
            self._queue.put(_STOP)
            self._thread.join()
            self._thread = None
        return self.stats()

    def __enter__(self) -> Recorder:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.close()

    def stats(self) -> RecorderStats:
        waiting = self._queue.qsize()
        return RecorderStats(
            received=self._dequeued + waiting + self._dropped,
            written=self._written,
            dropped=self._dropped,
            invalid=self._invalid,
            derived=self._derived,
            channels=len(self._channels),
            files=len(self.paths),
            error=self.error,
        )

    # -- the subscriber: cheap, never blocks ----------------------------------------------------

    def _on_sample(self, sample: zenoh.Sample) -> None:
        self._last_sample = time.monotonic()
        if self._closed or self._failed or self._queue.qsize() >= self.config.max_queue:
            with self._drop_lock:
                self._dropped += 1
            return
        self._queue.put((str(sample.key_expr), sample.payload.to_bytes(), time.time_ns()))

    # -- the writer thread ----------------------------------------------------------------------

    def _run(self) -> None:
        flush_s = self.config.flush_s
        deadline: float | None = None  # when the oldest unflushed message must be flushed
        stopping = False
        since_check = 0
        busy = False  # samples have been arriving: poll, do not block per sample
        while True:
            try:
                item = self._queue.get_nowait()
                busy = True
            except queue.Empty:
                item = None
            if item is None and busy:
                # Let the next samples gather: a blocking get() per sample would wake this
                # thread (and hand the GIL over) once per message, which costs far more
                # than writing it; a training loop's lockstep bridges publish in bursts.
                busy = False
                time.sleep(_POLL_S)
            elif item is None:
                timeout = None if deadline is None else max(0.0, deadline - time.monotonic())
                try:
                    item = self._queue.get(timeout=timeout)
                    busy = True
                except queue.Empty:
                    item = None
            if item is _STOP:
                if stopping:
                    break
                # Deliveries under way when the subscribers were undeclared still arrive:
                # give them a moment, then write what came before stopping.
                stopping = True
                time.sleep(_QUIET_S)
                self._queue.put(_STOP)
                continue
            if self._failed:
                if item is not None:
                    self._dequeued += 1
                    with self._drop_lock:
                        self._dropped += 1
                continue
            try:
                if item is not None:
                    self._dequeued += 1
                    self._write(*item)
                    if deadline is None:
                        deadline = time.monotonic() + flush_s
                    since_check += 1
                if deadline is not None and time.monotonic() >= deadline:
                    self._flush()
                    deadline = None
                    self._maybe_rotate()
                elif since_check >= 4096:
                    since_check = 0
                    self._maybe_rotate()
            except Exception as exc:  # disk full, file removed...: stop writing, keep counting
                self._fail(exc)
        self._closed = True
        while True:  # anything a callback queued while the writer was stopping
            try:
                item = self._queue.get_nowait()
            except queue.Empty:
                break
            if item is not _STOP and not self._failed:
                self._dequeued += 1
                try:
                    self._write(*item)
                except Exception as exc:
                    self._fail(exc)
        self._finish_file()

    def _fail(self, exc: Exception) -> None:
        self.error = f"{type(exc).__name__}: {exc}"
        self._failed = True

    def _write(self, key: str, payload: bytes, log_time: int) -> None:
        """Record one sample as it came. What is wrong with the message (it fails its schema,
        or cannot be derived from) is counted in ``invalid`` and logged once per key; only a
        failure to write the file stops the recorder."""
        channel = self._channels.get(key)
        if channel is None:
            channel = self._channels[key] = _Channel(bus_channel(key, payload))
        message = None
        if channel.info.type is not None:
            try:
                message = decode(payload, channel.info.type)
            except ProtocolError as exc:
                self._refuse(key, exc)
        publish_time = getattr(message, "stamp_ns", log_time)
        self._add(channel, log_time, payload, publish_time)
        self._written += 1
        if message is not None and self.config.foxglove:
            try:
                derived = self._deriver.derive(key, message)
            except Exception as exc:  # a valid message the deriver cannot place: keep going
                self._refuse(key, exc)
                return
            for item in derived:
                self._add(self._derived_channel(item), log_time, item.data, item.publish_time)
                self._derived += 1

    def _refuse(self, key: str, exc: Exception) -> None:
        self._invalid += 1
        if key not in self._refused_keys:
            self._refused_keys.add(key)
            log.warning("recording %s as it came, without its schema: %s", key, exc)

    def problem(self) -> str | None:
        """Why this recorder no longer records, or ``None`` while it does: the writer failed
        (the file cannot be written), or it has written nothing for :data:`STALL_S` while
        samples wait. Call it now and then (the record command does every second): it times
        the writer's progress between calls, which costs the writer nothing."""
        if self._failed:
            return f"the writer failed: {self.error}"
        now = time.monotonic()
        if self._written != self._watched[0]:
            self._watched = (self._written, now)
        waiting = self._queue.qsize()
        stalled_s = now - self._watched[1]
        if waiting and stalled_s >= STALL_S:
            return (
                f"the writer is stalled: {waiting} samples waiting, none written for "
                f"{stalled_s:.0f} s"
            )
        return None

    def _add(self, channel: _Channel, log_time: int, data: bytes, publish_time: int) -> None:
        file = self._file
        if file is None:  # rotated: the next file starts with its first message
            file = self._open_file()
        channel_id = file.channels.get(channel.info.topic)
        if channel_id is None:
            channel_id = self._register(file, channel)
        file.writer.add_message(channel_id, log_time, data, publish_time, channel.sequence)
        channel.sequence = (channel.sequence + 1) & _SEQUENCE_MASK

    def _register(self, file: _File, channel: _Channel) -> int:
        info, schema_id = channel.info, 0
        if info.schema_name:
            schema_id = file.schemas.get(info.schema_name, 0)
            if not schema_id:
                schema_id = file.writer.register_schema(
                    info.schema_name, SCHEMA_ENCODING, info.schema
                )
                file.schemas[info.schema_name] = schema_id
        channel_id = file.writer.register_channel(
            info.topic, info.message_encoding, schema_id, info.metadata
        )
        file.channels[info.topic] = channel_id
        return channel_id

    def _derived_channel(self, item: foxglove.Derived) -> _Channel:
        channel = self._channels.get(item.topic)
        if channel is None:
            channel = self._channels[item.topic] = _Channel(derived_channel(item))
        return channel

    # -- files ----------------------------------------------------------------------------------

    def _next_path(self) -> Path:
        if not self.config.rotates:
            return self.path
        suffix = self.path.suffix or ".mcap"
        return self.path.with_name(f"{self.path.stem}-{len(self.paths):03d}{suffix}")

    def _open_file(self) -> _File:
        path = self._next_path()
        stream = open(path, "wb")  # noqa: SIM115 - closed in _finish_file
        writer = Writer(
            stream,
            chunk_size=self.config.chunk_bytes,
            compression=CompressionType.ZSTD,
        )
        writer.start(profile="", library=LIBRARY)
        writer.add_metadata(
            METADATA_NAME,
            {
                "protocol_version": str(PROTOCOL_VERSION),
                "keys": json.dumps(list(self.config.expressions)),
                "part": str(len(self.paths)),
                "started_ns": str(time.time_ns()),
            },
        )
        writer.flush()  # the header is on disk at once
        self._file = _File(path, stream, writer, time.monotonic())
        self.paths.append(path)
        return self._file

    def _flush(self) -> None:
        file = self._file
        if file is None:
            return
        file.writer.flush()
        if self.config.fsync:
            os.fsync(file.stream.fileno())

    def _maybe_rotate(self) -> None:
        file, config = self._file, self.config
        if file is None or not config.rotates:
            return
        too_big = config.rotate_bytes is not None and file.stream.tell() >= config.rotate_bytes
        too_old = config.rotate_s is not None and time.monotonic() - file.opened >= config.rotate_s
        if too_big or too_old:
            self._finish_file()

    def _finish_file(self) -> None:
        file, self._file = self._file, None
        if file is None:
            return
        try:
            file.writer.finish()
        except Exception as exc:
            self._fail(exc)
        finally:
            file.stream.close()


@contextlib.contextmanager
def recording(
    session: zenoh.Session, path: str | Path | None, **config: Any
) -> Iterator[Recorder | None]:
    """Record ``session``'s bus into ``path`` for the duration of the block; ``path=None``
    records nothing (yields ``None``). ``config`` holds :class:`RecorderConfig` fields."""
    if path is None:
        yield None
        return
    recorder = Recorder(session, path, **config).start()
    try:
        yield recorder
    finally:
        recorder.close()
