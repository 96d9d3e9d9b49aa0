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
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from mcap.records import Attachment, Channel, Header, Message, Metadata, Schema
from mcap.stream_reader import StreamReader
from mcap.writer import CompressionType, Writer

from bridge.protocol import Event, ProtocolError, decode
from recordings.channels import SOURCE
from recordings.foxglove import aircraft_of
from recordings.reader import (
    READ_ERRORS,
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
    finished: bool  # the source already had its footer: nothing was lost
    messages: int  # messages written to the output
    channels: int
    bytes_total: int
    bytes_lost: int  # after the last complete record
    lost_span_ns: tuple[int, int] | None  # log-time span of the cut chunk, when readable
    reason: str  # why reading stopped, "" at a clean end
    last_log_time_ns: int | None  # the newest message recovered

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)


def recover(source: str | Path, output: str | Path) -> RecoverReport:
    """Write every complete record of ``source`` (finished or not) into a finished ``output``."""
    source, output = check_file(source, finished=False), Path(output)
    if output.resolve() == source.resolve():
        raise RecordingError(f"{output}: the recovered file must not overwrite its source")
    total = source.stat().st_size
    schemas: dict[int, int] = {}
    channels: dict[int, int] = {}
    messages, last_time, kept, reason, finished = 0, None, 0, "", False
    output.parent.mkdir(parents=True, exist_ok=True)
    with source.open("rb") as f, output.open("wb") as out:
        writer: Writer | None = None
        records = StreamReader(f, validate_crcs=True).records
        try:
            for record in records:
                if isinstance(record, Header):
                    writer = Writer(out, compression=CompressionType.ZSTD)
                    writer.start(record.profile, f"{record.library} (recovered by skybridge)")
                elif writer is None:
                    raise RecordingError(f"{source}: the file has no MCAP header")
                elif isinstance(record, Schema) and record.id not in schemas:
                    schemas[record.id] = writer.register_schema(
                        record.name, record.encoding, record.data
                    )
                elif isinstance(record, Channel) and record.id not in channels:
                    channels[record.id] = _register_channel(writer, record, schemas)
                elif isinstance(record, Message) and record.channel_id in channels:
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
                        record.create_time,
                        record.log_time,
                        record.name,
                        record.media_type,
                        record.data,
                    )
                kept = f.tell()
            finished = True
        except READ_ERRORS as exc:
            reason = f"{type(exc).__name__}: {exc}".rstrip(": ")
        if writer is None:
            raise RecordingError(f"{source}: nothing to recover (no complete MCAP header)")
        writer.finish()
    lost = 0 if finished else total - kept
    return RecoverReport(
        source=str(source),
        output=str(output),
        finished=finished,
        messages=messages,
        channels=len(channels),
        bytes_total=total,
        bytes_lost=lost,
        lost_span_ns=None if finished else _cut_chunk_span(source, kept),
        reason=reason,
        last_log_time_ns=last_time,
    )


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
