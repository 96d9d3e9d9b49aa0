"""Republish a recording onto the bus with its recorded timing.

Only the raw channels go out (their topic is the bus key they came from), payloads byte for
byte, in the order the recorder received them, spaced as they were received (divided by
``speed``) or back to back.
Derived Foxglove channels stay in the file: a recorder on the replayed bus derives them again.
Publishers block rather than drop when the link is busy, so a subscriber that keeps up sees
every message. Before the first message the replay waits (up to ``wait_s``) for a subscriber:
puts sent before a subscription reaches the publisher are lost, as on any pub/sub bus.
"""

from __future__ import annotations

import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import zenoh

from recordings.reader import RecordingError, is_bus, iter_messages, open_recording, summary


@dataclass(frozen=True)
class ReplayConfig:
    speed: float | None = 1.0  # x recorded timing; None: as fast as possible
    keys: tuple[str, ...] = ()  # replay only the keys these expressions intersect; () = all
    loop: bool = False  # start again at the end, until stopped
    wait_s: float = 2.0  # how long to wait for a subscriber before the first message

    def __post_init__(self) -> None:
        if self.speed is not None and not 0.001 <= self.speed <= 10_000:
            raise ValueError(f"speed must be 0.001..10000, got {self.speed}")
        if self.wait_s < 0:
            raise ValueError(f"wait_s must be >= 0, got {self.wait_s}")
        for key in self.keys:
            try:
                zenoh.KeyExpr(key)
            except zenoh.ZError as exc:
                raise ValueError(f"bad key expression {key!r}: {exc}") from None


@dataclass(frozen=True)
class ReplayStats:
    published: int
    passes: int  # complete passes through the file
    topics: int
    wall_s: float
    max_late_s: float  # the worst delay behind the recorded schedule


def replay(
    session: zenoh.Session,
    path: str | Path,
    config: ReplayConfig | None = None,
    stop: threading.Event | None = None,
    on_message: Callable[[int], Any] | None = None,
) -> ReplayStats:
    """Publish ``path``'s bus channels on ``session`` until the end (or ``stop`` is set)."""
    config = config or ReplayConfig()
    stop = stop or threading.Event()
    wanted = [zenoh.KeyExpr(key) for key in config.keys]
    with open_recording(path) as reader:
        topics = sorted(
            {
                channel.topic
                for channel in summary(reader).channels.values()
                if is_bus(channel) and _selected(channel.topic, wanted)
            }
        )
        if not topics:
            raise RecordingError(f"{path}: no bus channel to replay (with keys {config.keys})")
        publishers = {topic: _publisher(session, topic) for topic in topics}
        try:
            _wait_for_subscriber(publishers.values(), config.wait_s, stop)
            started = time.monotonic()
            published, passes, late = 0, 0, 0.0
            while not stop.is_set():
                first: int | None = None
                begun = time.monotonic()
                for _, channel, message in iter_messages(reader, topics, file_order=True):
                    if first is None:
                        first = message.log_time
                    if config.speed is not None:
                        due = begun + (message.log_time - first) / 1e9 / config.speed
                        delay = due - time.monotonic()
                        if delay > 0 and stop.wait(delay):
                            break
                        late = max(late, -delay)
                    if stop.is_set():
                        break
                    publishers[channel.topic].put(message.data)
                    published += 1
                    if on_message is not None:
                        on_message(published)
                else:
                    passes += 1
                if not config.loop:
                    break
        finally:
            for publisher in publishers.values():
                publisher.undeclare()
    return ReplayStats(published, passes, len(topics), time.monotonic() - started, late)


def _selected(topic: str, wanted: list[zenoh.KeyExpr]) -> bool:
    try:
        key = zenoh.KeyExpr(topic)
    except zenoh.ZError:
        return False  # not a key: nothing to publish it on
    return not wanted or any(expr.intersects(key) for expr in wanted)


def _publisher(session: zenoh.Session, topic: str) -> zenoh.Publisher:
    return session.declare_publisher(
        topic,
        encoding=zenoh.Encoding.APPLICATION_JSON,
        congestion_control=zenoh.CongestionControl.BLOCK,
    )


def _wait_for_subscriber(publishers: Any, wait_s: float, stop: threading.Event) -> bool:
    deadline = time.monotonic() + wait_s
    publishers = list(publishers)
    while not any(p.matching_status.matching for p in publishers):
        if time.monotonic() >= deadline or stop.wait(0.01):
            return False
    # Matching is routed for all publishers at once; give the last ones a moment.
    stop.wait(0.05)
    return True
