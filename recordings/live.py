"""The bus live in Foxglove: :class:`LiveServer` serves every bus message to Foxglove clients
(``ws://HOST:8765``) through the Foxglove SDK's WebSocket server, with the channels a recording
has (:mod:`recordings.channels`): a raw channel per bus key with its protocol JSON Schema, the
training metrics (``<prefix>/agent/<name>/metrics``) among them, plottable as they come, and the
well-known ``LocationFix`` / ``FrameTransform`` / ``SceneUpdate`` / ``Log`` channels derived by
the recorder's own :class:`recordings.foxglove.Deriver`. A recording and a live connection show
the same panels.

The subscriber only queues a sample; one thread decodes, derives and hands the bytes to the SDK,
which sends them to the clients subscribed to the channel (nothing to a channel nobody
watches). While no client subscribes to any channel, the thread only announces the channels of
keys it has not seen, so a server beside a training run that nobody watches costs little; and
it derives only the aircraft messages someone watches (each once, to announce its channel).
A bridge's ``States`` go out at most ``states_hz`` times a second per key (30: what a panel
can show; the others are counted in ``thinned``), so a lockstep bus stepping thousands of
times a second costs a live view what a real-time one does; a recording keeps every message.
What the queue cannot hold (``max_queue``: a bus far faster than the thread) is dropped and
counted, never blocked on: a live view must not slow the bus. A payload that fails its key's
schema still goes out on its raw channel, as it came, and is counted in ``invalid``.
"""

from __future__ import annotations

import math
import queue
import threading
import time
from dataclasses import dataclass

import foxglove as fg
import zenoh

from bridge.protocol import DEFAULT_PREFIX, ProtocolError, States, check_prefix, decode
from recordings.channels import SCHEMA_ENCODING, ChannelInfo, bus_channel, derived_channel
from recordings.foxglove import Deriver

DEFAULT_PORT = 8765
SERVER_NAME = "skybridge"


@dataclass(frozen=True)
class LiveConfig:
    """Where a :class:`LiveServer` listens and what it serves."""

    host: str = "127.0.0.1"
    port: int = DEFAULT_PORT  # 0 picks a free one (see LiveServer.port)
    prefix: str = DEFAULT_PREFIX
    foxglove_hz: float = 10.0  # location and transform per aircraft and simulated second
    foxglove_budget_hz: float = 500.0  # ... and per wall-clock second over all aircraft
    max_queue: int = 100_000  # samples waiting for the thread; beyond, they are dropped
    states_hz: float = 30.0  # States messages a key sends live, at most, a second

    def __post_init__(self) -> None:
        check_prefix(self.prefix)
        if not 0 <= self.port <= 65535:
            raise ValueError(f"port must be 0..65535, got {self.port}")
        if self.foxglove_hz <= 0 or self.foxglove_budget_hz <= 0:
            raise ValueError("foxglove_hz and foxglove_budget_hz must be positive")
        if not (math.isfinite(self.states_hz) and self.states_hz > 0):
            raise ValueError(f"states_hz must be a finite number > 0, got {self.states_hz!r}")
        if self.max_queue < 1:
            raise ValueError(f"max_queue must be >= 1, got {self.max_queue}")


class LiveServer:
    """Serves ``session``'s bus (every key under the prefix) on a Foxglove WebSocket server.

    ``serve()`` forwards until ``stop`` is set (call it in a thread of its own); ``close()``
    stops the subscriber and the server. ``counts`` says what went out.
    """

    def __init__(self, session: zenoh.Session, config: LiveConfig | None = None) -> None:
        self.config = config or LiveConfig()
        self.stop = threading.Event()
        self.counts = {"messages": 0, "derived": 0, "invalid": 0, "dropped": 0, "thinned": 0}
        self._count_lock = threading.Lock()  # subscriber callbacks may run on several threads
        self._subscriptions: dict[tuple[int, int], str] = {}  # (client, channel id) -> topic
        self._watched: frozenset[str] = frozenset()  # the topics of the subscriptions
        self._context = fg.Context()
        self._channels: dict[str, tuple[ChannelInfo, fg.Channel]] = {}
        self._states_keys: set[str] = set()  # the keys whose channel carries States
        self._states_sent_ns: dict[str, int] = {}  # key -> arrival of the last one sent
        self._deriver = Deriver(
            hz=self.config.foxglove_hz, budget_hz=self.config.foxglove_budget_hz
        )
        self._queue: queue.SimpleQueue[tuple[str, bytes, int]] = queue.SimpleQueue()
        try:
            self._server = fg.start_server(
                name=SERVER_NAME, host=self.config.host, port=self.config.port,
                context=self._context, server_listener=self,
            )  # fmt: skip
        except RuntimeError as exc:  # the SDK's error for an address it cannot bind
            raise OSError(
                f"foxglove server on {self.config.host}:{self.config.port}: {exc}"
            ) from None
        self._subscriber = session.declare_subscriber(f"{self.config.prefix}/**", self._on_sample)

    @property
    def port(self) -> int:
        return self._server.port

    @property
    def url(self) -> str:
        return f"ws://{self.config.host}:{self.port}"

    @property
    def clients(self) -> int:
        """Clients subscribed to at least one channel."""
        return len({client for client, _ in list(self._subscriptions)})

    # The SDK's ServerListener callbacks (the server calls them on its own thread).
    def on_subscribe(self, client: fg.websocket.Client, channel: fg.websocket.ChannelView) -> None:
        self._subscriptions[client.id, channel.id] = channel.topic
        self._watched = frozenset(self._subscriptions.values())

    def on_unsubscribe(
        self, client: fg.websocket.Client, channel: fg.websocket.ChannelView
    ) -> None:
        self._subscriptions.pop((client.id, channel.id), None)
        self._watched = frozenset(self._subscriptions.values())

    def _on_sample(self, sample: zenoh.Sample) -> None:
        key, log_time = str(sample.key_expr), time.time_ns()
        # A States message that is not due is let go here, before its bytes are copied out.
        if key in self._states_keys and not self._states_due(key, log_time):
            self._count("thinned")
        elif self._queue.qsize() >= self.config.max_queue:
            self._count("dropped")
        else:
            self._queue.put((key, sample.payload.to_bytes(), log_time))

    def _count(self, name: str) -> None:
        with self._count_lock:
            self.counts[name] += 1

    def serve(self) -> None:
        """Forward what the bus publishes until :attr:`stop` is set."""
        while not self.stop.is_set():
            try:
                key, payload, log_time = self._queue.get(timeout=0.1)
            except queue.Empty:
                continue
            self.forward(key, payload, log_time)

    def forward(self, key: str, payload: bytes, log_time: int) -> None:
        """Send one bus message out on its raw channel, and what it derives on theirs. While
        no client subscribes to anything, a key seen before costs nothing more: its channels
        are announced, and there is no one to send to."""
        self.counts["messages"] += 1
        known = self._channels.get(key)
        if known is not None and not self._subscriptions:
            return
        info, channel = known or self._open(bus_channel(key, payload))
        if info.type is States:
            self._states_keys.add(key)
        channel.log(payload, log_time=log_time)
        if info.type is None:
            return
        try:
            message = decode(payload, info.type)
        except ProtocolError:
            self.counts["invalid"] += 1
            return
        for item in self._deriver.derive(key, message, self._wanted):
            _, derived = self._channels.get(item.topic) or self._open(derived_channel(item))
            derived.log(item.data, log_time=log_time)
            self.counts["derived"] += 1

    def _wanted(self, topic: str) -> bool:
        """A derived topic is made while a client watches it, or until it has been announced."""
        return topic in self._watched or topic not in self._channels

    def _states_due(self, key: str, log_time: int) -> bool:
        """Whether a ``States`` message on ``key`` goes out (and is derived from): at most
        ``states_hz`` a second of arrival per key."""
        last = self._states_sent_ns.get(key)
        if last is not None and log_time - last < 1e9 / self.config.states_hz:
            return False
        self._states_sent_ns[key] = log_time
        return True

    def _open(self, info: ChannelInfo) -> tuple[ChannelInfo, fg.Channel]:
        # A schemaless channel (a key outside the layout) has an empty schema, as in MCAP.
        encoding = SCHEMA_ENCODING if info.schema_name else ""
        schema = fg.Schema(name=info.schema_name, encoding=encoding, data=info.schema)
        channel = fg.Channel(
            info.topic,
            schema=schema,
            message_encoding=info.message_encoding,
            context=self._context,
            metadata=info.metadata,
        )
        self._channels[info.topic] = (info, channel)
        return info, channel

    def close(self) -> None:
        self.stop.set()
        self._subscriber.undeclare()
        self._server.stop()
