"""Opening recordings: a bad file (missing, empty, not MCAP, unfinished, corrupt) raises
:class:`RecordingError` with one clear line, which the commands print instead of a traceback."""

from __future__ import annotations

import contextlib
import struct
from collections.abc import Callable, Iterable, Iterator
from pathlib import Path
from typing import Any

import zstandard
from mcap.exceptions import McapError
from mcap.reader import SeekingReader
from mcap.records import Channel, Message, Schema
from mcap.stream_reader import CRCValidationError

from recordings.channels import BUS, SOURCE

MAGIC = b"\x89MCAP0\r\n"


# How far a long read is: ``(done, total)`` in the unit the reader says (messages or bytes).
OnProgress = Callable[[int, int], None]


class RecordingError(ValueError):
    """A file that cannot be read as a finished recording; the message says why and what to do."""


def check_file(path: str | Path, finished: bool = True) -> Path:
    """``path`` if it looks like an MCAP file (and, with ``finished``, one with its footer)."""
    path = Path(path)
    if not path.is_file():
        raise RecordingError(f"{path}: no such file")
    size = path.stat().st_size
    if size == 0:
        raise RecordingError(f"{path}: empty file (0 bytes), not an MCAP recording")
    with path.open("rb") as f:
        head = f.read(len(MAGIC))
        if head != MAGIC:
            raise RecordingError(f"{path}: not an MCAP file (it does not start with MCAP's magic)")
        f.seek(max(0, size - len(MAGIC)))
        tail = f.read(len(MAGIC))
    if finished and (size < 2 * len(MAGIC) or tail != MAGIC):
        raise RecordingError(
            f"{path}: unfinished MCAP file, it ends without a footer (its writer was killed or "
            f"the file was cut); salvage it with: skybridge inspect --recover {path}"
        )
    return path


# What a damaged file raises while it is read: MCAP's own errors, a record cut short, a chunk
# that does not decompress or whose CRC does not hold (a flipped byte).
READ_ERRORS = (
    McapError,
    CRCValidationError,
    struct.error,
    EOFError,
    zstandard.ZstdError,
    UnicodeDecodeError,
)


@contextlib.contextmanager
def open_recording(path: str | Path) -> Iterator[SeekingReader]:
    """A seeking reader over a finished recording; read errors become :class:`RecordingError`."""
    path = check_file(path)
    with path.open("rb") as f:
        try:
            yield SeekingReader(f, validate_crcs=True)
        except READ_ERRORS as exc:
            raise RecordingError(
                f"{path}: corrupt MCAP file ({type(exc).__name__}: {exc}); salvage the intact "
                f"chunks with: skybridge inspect --recover {path}"
            ) from None


def is_bus(channel: Channel) -> bool:
    """A raw channel, whose topic is a bus key (derived Foxglove channels are not)."""
    return channel.metadata.get(SOURCE, BUS) == BUS


def iter_messages(
    reader: SeekingReader, topics: Iterable[str] | None = None, file_order: bool = False
) -> Iterator[tuple[Schema | None, Channel, Message]]:
    """Messages in log-time order (ties in file order), or in file order: the order in which
    the recorder received them. Optionally on ``topics`` only."""
    wanted = None if topics is None else list(topics)
    if wanted is not None and not wanted:
        return
    yield from reader.iter_messages(topics=wanted, log_time_order=not file_order)


def summary(reader: SeekingReader) -> Any:
    found = reader.get_summary()
    if found is None:
        raise RecordingError("the recording has no summary section")
    return found
