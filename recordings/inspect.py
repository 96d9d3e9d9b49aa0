"""What a recording holds (:func:`inspect_recording`), and salvaging an unfinished one
(:func:`recover`).

A recording whose writer was killed has its header and the chunks it flushed, but no summary,
index or footer. :func:`recover` reads it sequentially up to the first record that is cut or
damaged and writes every complete record before it (schemas, channels, messages, metadata,
attachments) into a new, finished file, and reports what was lost: the bytes after the last
complete record and, when the cut chunk's header survived, the log-time span of its messages.
Messages still queued in the killed recorder never reached the file and cannot be counted.
"""

from __future__ import annotations

import dataclasses
import struct
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from mcap.records import Attachment, Channel, Chunk, Footer, Header, Message, Metadata, Schema
from mcap.stream_reader import StreamReader, breakup_chunk
from mcap.writer import CompressionType, Writer

from bridge.protocol import Event, ProtocolError, decode
from recordings.channels import SOURCE
from recordings.foxglove import aircraft_of
from recordings.reader import (
    READ_ERRORS,
    OnProgress,
    RecordingError,
    check_file,
    is_bus,
    iter_messages,
    open_recording,
    summary,
)

_CHUNK_OPCODE = 0x06
_NS = 1e9


@dataclass(frozen=True)
class Topic:
    topic: str
    schema: str  # the schema name, "" for schemaless
    source: str  # "bus" (a key) or "derived" (Foxglove)
    messages: int
    rate_hz: float  # messages over the recording's duration


@dataclass
class Episode:
    aircraft: str  # sim/bridge/instance
    episode: int
    seed: str = ""  # as the bridge reported it, "" for unseeded
    start_s: float | None = None  # from the recording's start; None: began before it
    end_s: float | None = None
    steps: int | None = None
    outcome: str = "unfinished"  # the end reason; "unfinished" if the recording stopped first
    targets: int = 0  # target changes during the episode


@dataclass
class Inspection:
    path: str
    library: str
    start_ns: int
    end_ns: int
    duration_s: float
    messages: int
    chunks: int
    topics: list[Topic]
    episodes: list[Episode]
    unknown_keys: list[str] = field(default_factory=list)  # recorded schemaless

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)


def inspect_recording(path: str | Path) -> Inspection:
    """Topics, counts, rates, duration and episodes of a finished recording."""
    with open_recording(path) as reader:
        found = summary(reader)
        stats = found.statistics
        if stats is None:
            raise RecordingError(f"{path}: the recording has no statistics")
        header = reader.get_header()
        start, end = stats.message_start_time, stats.message_end_time
        duration = max(0.0, (end - start) / _NS)
        topics, unknown, event_topics = [], [], []
        for channel_id, channel in sorted(found.channels.items()):
            schema = found.schemas.get(channel.schema_id)
            count = stats.channel_message_counts.get(channel_id, 0)
            topics.append(
                Topic(
                    topic=channel.topic,
                    schema=schema.name if schema else "",
                    source=channel.metadata.get(SOURCE, "bus"),
                    messages=count,
                    rate_hz=count / duration if duration > 0 else 0.0,
                )
            )
            if channel.metadata.get("schema") == "unknown":
                unknown.append(channel.topic)
            if is_bus(channel) and channel.metadata.get("schema") == "Event":
                event_topics.append(channel.topic)
        episodes = _episodes(iter_messages(reader, event_topics), start)
    return Inspection(
        path=str(path),
        library=header.library,
        start_ns=start,
        end_ns=end,
        duration_s=duration,
        messages=stats.message_count,
        chunks=stats.chunk_count,
        topics=topics,
        episodes=episodes,
        unknown_keys=unknown,
    )


def _episodes(messages: Any, start_ns: int) -> list[Episode]:
    open_: dict[tuple[str, int], Episode] = {}
    done: list[Episode] = []
    for _, channel, message in messages:
        try:
            event = decode(message.data, Event)
        except ProtocolError:
            continue
        aircraft = aircraft_of(channel.topic)
        at = (message.log_time - start_ns) / _NS
        slot = (aircraft, event.episode)
        episode = open_.get(slot)
        if event.kind == "episode_start":
            episode = open_[slot] = Episode(aircraft, event.episode, start_s=at)
            episode.seed = event.detail.removeprefix("seed=")
            continue
        if episode is None:  # the episode began before the recording did
            episode = open_[slot] = Episode(aircraft, event.episode)
        if event.kind == "target_change":
            episode.targets += 1
        elif event.kind == "episode_end":
            episode.end_s, episode.steps = at, event.step
            episode.outcome = event.detail or "unknown"
            done.append(open_.pop(slot))
    done.extend(open_.values())
    done.sort(key=lambda e: (e.aircraft, e.episode))
    return done


@dataclass(frozen=True)
class RecoverReport:
    source: str
    output: str
    finished: bool  # the source had its footer and every chunk's CRC held: nothing was lost
    messages: int  # messages written to the output
    channels: int
    bytes_total: int
    bytes_lost: int  # the damaged chunks' bytes, and what follows the last complete record
    lost_span_ns: tuple[int, int] | None  # log-time span of the cut chunk, when readable
    reason: str  # why reading stopped, "" at a clean end
    last_log_time_ns: int | None  # the newest message recovered
    damaged_chunks: list[tuple[int, int]] = field(default_factory=list)  # their log-time spans

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)


def recover(
    source: str | Path, output: str | Path, on_progress: OnProgress | None = None
) -> RecoverReport:
    """Write every complete record of ``source`` (finished or not) into a finished ``output``.

    Each chunk is checked against its own CRC and decompressed on its own: a damaged chunk (a
    flipped byte, a bad block on disk) is skipped and reported, and the chunks after it are
    kept. Reading stops where the file stops making sense (a cut record, a broken length).
    The schemas and channels come from a first pass over everything readable (a finished
    file's summary repeats them), so the messages of a good chunk whose channel was defined in
    a damaged one are kept too. ``on_progress(done, total)`` hears the bytes read of the two
    passes (``total`` is twice the file's size), after each top-level record.
    """
    source, output = check_file(source, finished=False), Path(output)
    if output.resolve() == source.resolve():
        raise RecordingError(f"{output}: the recovered file must not overwrite its source")
    total = source.stat().st_size

    def passes(first: int) -> Callable[[int], None] | None:
        if on_progress is None:
            return None
        return lambda offset: on_progress(first + offset, 2 * total)

    found = _Salvage(source, passes(0))
    definitions = [r for r in found.records() if isinstance(r, (Header, Schema, Channel))]
    header = next((r for r in definitions if isinstance(r, Header)), None)
    if header is None:
        raise RecordingError(f"{source}: nothing to recover (no complete MCAP header)")
    known_schemas = {r.id: r for r in reversed(definitions) if isinstance(r, Schema)}
    known_channels = {r.id: r for r in reversed(definitions) if isinstance(r, Channel)}
    output.parent.mkdir(parents=True, exist_ok=True)
    messages, last_time = 0, None
    channels: dict[int, int] = {}
    salvage = _Salvage(source, passes(total))
    with output.open("wb") as out:
        writer = Writer(out, compression=CompressionType.ZSTD)
        writer.start(header.profile, f"{header.library} (recovered by skybridge)")
        schemas = {
            old: writer.register_schema(r.name, r.encoding, r.data)
            for old, r in sorted(known_schemas.items())
        }
        for old, channel in sorted(known_channels.items()):
            channels[old] = _register_channel(writer, channel, schemas)
        for record in salvage.records():
            if isinstance(record, Message) and record.channel_id in channels:
                writer.add_message(
                    channels[record.channel_id],
                    record.log_time,
                    record.data,
                    record.publish_time,
                    record.sequence,
                )
                messages += 1
                last_time = max(last_time or 0, record.log_time)
            elif isinstance(record, Metadata):
                writer.add_metadata(record.name, record.metadata)
            elif isinstance(record, Attachment):
                writer.add_attachment(
                    record.create_time, record.log_time, record.name, record.media_type, record.data
                )
        writer.finish()
    if on_progress is not None:  # read to the end (the magic after the footer is no record)
        on_progress(2 * total, 2 * total)
    cut = 0 if salvage.reason == "" else total - salvage.kept
    return RecoverReport(
        source=str(source),
        output=str(output),
        finished=salvage.reason == "" and not salvage.damaged and salvage.footer,
        messages=messages,
        channels=len(channels),
        bytes_total=total,
        bytes_lost=cut + sum(size for size, _ in salvage.damaged),
        lost_span_ns=None if salvage.reason == "" else _cut_chunk_span(source, salvage.kept),
        reason=salvage.reason,
        last_log_time_ns=last_time,
        damaged_chunks=[span for _, span in salvage.damaged],
    )


class _Salvage:
    """One pass over a possibly damaged file's records, chunks opened one by one."""

    def __init__(self, path: Path, on_offset: Callable[[int], None] | None = None) -> None:
        self.path = path
        self.on_offset = on_offset  # hears the offset after each top-level record
        self.kept = 0  # the offset after the last complete top-level record
        self.reason = ""  # why reading stopped before the end, "" if it did not
        self.footer = False
        self.damaged: list[tuple[int, tuple[int, int]]] = []  # (bytes, log-time span)

    def records(self) -> Iterator[Any]:
        with self.path.open("rb") as f:
            try:
                for record in StreamReader(f, emit_chunks=True).records:
                    if isinstance(record, Chunk):
                        start = self.kept
                        try:
                            inner = breakup_chunk(record, validate_crc=True)
                        except READ_ERRORS:
                            span = (record.message_start_time, record.message_end_time)
                            self.damaged.append((f.tell() - start, span))
                            inner = []
                        yield from inner
                    else:
                        self.footer = self.footer or isinstance(record, Footer)
                        yield record
                    self.kept = f.tell()
                    if self.on_offset is not None:
                        self.on_offset(self.kept)
            except READ_ERRORS as exc:
                self.reason = f"{type(exc).__name__}: {exc}".rstrip(": ")


def _register_channel(writer: Writer, channel: Channel, schemas: dict[int, int]) -> int:
    schema_id = schemas.get(channel.schema_id, 0)
    return writer.register_channel(
        channel.topic, channel.message_encoding, schema_id, dict(channel.metadata)
    )


def _cut_chunk_span(path: Path, offset: int) -> tuple[int, int] | None:
    """The message start and end times in the header of the chunk cut at ``offset``, if any."""
    with path.open("rb") as f:
        f.seek(offset)
        head = f.read(1 + 8 + 16)
    if len(head) < 25 or head[0] != _CHUNK_OPCODE:
        return None
    start, end = struct.unpack_from("<QQ", head, 9)
    return (start, end) if start <= end else None
