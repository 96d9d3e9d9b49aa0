"""The bus as the clients see it: :class:`Bus`, one session's view of the bridges of one sim
(found by their liveliness tokens) and its queries to them, and the errors a query raises.

It imports neither Gymnasium nor PettingZoo, so an adapter that only talks to the bus (MAVLink,
XPC) loads no sim library; :mod:`bridge.client` builds the Gymnasium and PettingZoo envs on it.
"""

from __future__ import annotations

import threading
from collections.abc import Sequence
from typing import Any

import zenoh

from bridge.protocol import (
    DEFAULT_PREFIX,
    DEFAULT_ROUTER_ENDPOINT,
    PROTOCOL_VERSION,
    BridgeInfo,
    ErrorReply,
    Keys,
    Message,
    ProtocolError,
    decode,
    encode,
)
from bridge.session import open_session

# Error codes that mean "your input was wrong": raised as ValueError, like the local env does.
_INPUT_ERRORS = frozenset(
    {
        "too_large",
        "malformed",
        "invalid",
        "bad_shape",
        "invalid_value",
        "unknown_field",
        "unknown_key",
    }
)
LOST_GRACE_S = 1.0


class BridgeLost(RuntimeError):
    """A bridge this client uses has left the bus (its process ended or its link broke)."""

    def __init__(self, bridge: str) -> None:
        super().__init__(f"bridge {bridge!r} left the bus")
        self.bridge = bridge


class BridgeError(RuntimeError):
    """A bridge refused a request for a reason of state (paused, needs a reset, ...)."""

    def __init__(self, bridge: str, code: str, message: str) -> None:
        super().__init__(f"bridge {bridge!r}: {code}: {message}")
        self.bridge, self.code, self.message = bridge, code, message


class BridgeRejected(ValueError):
    """A bridge rejected a request's content (bad shape, non-finite value, unknown option...)."""

    def __init__(self, bridge: str, code: str, message: str) -> None:
        super().__init__(f"bridge {bridge!r}: {code}: {message}")
        self.bridge, self.code, self.message = bridge, code, message


class Bus:
    """One client's view of a sim's bridges: discovery, liveliness and queries.

    Opens a peer session to ``connect`` unless given ``session`` (which it then leaves open).
    """

    def __init__(
        self,
        sim: str,
        connect: Sequence[str] = (DEFAULT_ROUTER_ENDPOINT,),
        prefix: str = DEFAULT_PREFIX,
        timeout: float = 10.0,
        session: zenoh.Session | None = None,
    ) -> None:
        self.sim, self.prefix, self.timeout = sim, prefix, timeout
        self._owns_session = session is None
        self.session = session if session is not None else open_session(connect=connect)
        self._alive: set[str] = set()
        self._arrivals: dict[str, int] = {}  # how often each name's token has appeared
        self._queriers: dict[str, zenoh.Querier] = {}  # declared once per key: cheaper gets
        self._keys: dict[str, Keys] = {}
        self._changed = threading.Condition()
        self._tokens = self.session.liveliness().declare_subscriber(
            Keys(sim, "*", prefix).base, self._on_token, history=True
        )

    def _on_token(self, sample: zenoh.Sample) -> None:
        name = str(sample.key_expr).rsplit("/", 1)[-1]
        with self._changed:
            if sample.kind == zenoh.SampleKind.PUT:
                if name not in self._alive:
                    self._arrivals[name] = self._arrivals.get(name, 0) + 1
                self._alive.add(name)
            else:
                self._alive.discard(name)
            self._changed.notify_all()

    def keys(self, bridge: str) -> Keys:
        keys = self._keys.get(bridge)  # built once: a step asks for them every time
        if keys is None:
            keys = self._keys[bridge] = Keys(self.sim, bridge, self.prefix)
        return keys

    def alive(self) -> set[str]:
        with self._changed:
            return set(self._alive)

    def arrivals(self, bridge: str) -> int:
        """How many times ``bridge`` has appeared: a change means it restarted in between."""
        with self._changed:
            return self._arrivals.get(bridge, 0)

    def wait_for(self, predicate: Any, timeout: float | None) -> bool:
        """Wait until ``predicate(alive_names)`` holds; False on timeout."""
        with self._changed:
            return self._changed.wait_for(lambda: predicate(self._alive), timeout)

    def discover(self, bridges: Sequence[str] | None, timeout: float) -> list[BridgeInfo]:
        """The named bridges (or every bridge seen within ``timeout``), checked and sorted."""
        if bridges:
            wanted = set(bridges)
            if not self.wait_for(lambda alive: wanted <= alive, timeout):
                raise LookupError(
                    f"bridges {sorted(wanted - self.alive())} for sim {self.sim!r} not found "
                    f"on the bus within {timeout} s"
                )
            names = sorted(wanted)
        else:
            if not self.wait_for(bool, timeout):
                raise LookupError(f"no bridge for sim {self.sim!r} on the bus within {timeout} s")
            names = sorted(self.alive())
        infos = [self.info(name) for name in names]
        for info in infos:
            if info.version != PROTOCOL_VERSION:
                raise RuntimeError(
                    f"bridge {info.bridge} speaks protocol v{info.version}, not v{PROTOCOL_VERSION}"
                )
        return infos

    def info(self, bridge: str) -> BridgeInfo:
        return self.query_all([(bridge, self.keys(bridge).verb("info"), None)], BridgeInfo)[0]

    def query_all(
        self,
        calls: Sequence[tuple[str, str, Message | None]],
        reply_type: type[Message] | Sequence[type[Message]],
        return_exceptions: bool = False,
    ) -> list[Any]:
        """Send every ``(bridge, key, request)`` at once, then collect the replies in order,
        each decoded as ``reply_type`` (or as its own entry of a sequence of them). A bridge
        serves its queries in the order they come, so calls to one bridge run in order.

        Every reply is collected before anything is raised, so a failure on one bridge never
        hides what the others did. With ``return_exceptions`` a failed call's entry is its
        exception instead.
        """
        reply_types = [reply_type] * len(calls) if isinstance(reply_type, type) else reply_type
        if len(reply_types) != len(calls):
            raise ValueError(f"{len(reply_types)} reply types for {len(calls)} calls")
        alive = self.alive()
        pending = [
            (
                bridge,
                None
                if bridge not in alive
                else self._querier(key).get(payload=None if request is None else encode(request)),
            )
            for bridge, key, request in calls
        ]
        results: list[Any] = []
        for (bridge, handler), expected in zip(pending, reply_types, strict=True):
            try:
                if handler is None:
                    raise BridgeLost(bridge)
                results.append(self._collect(bridge, handler, expected))
            except (BridgeLost, BridgeError, BridgeRejected, TimeoutError) as exc:
                results.append(exc)
        if not return_exceptions:
            for result in results:
                if isinstance(result, Exception):
                    raise result
        return results

    def _querier(self, key: str) -> zenoh.Querier:
        querier = self._queriers.get(key)
        if querier is None:
            querier = self._queriers[key] = self.session.declare_querier(key, timeout=self.timeout)
        return querier

    def _collect(self, bridge: str, handler: Any, reply_type: type[Message]) -> Any:
        replies = list(handler)  # one reply, then the query finishes
        reply = replies[-1] if replies else None
        if reply is None:  # nobody answered: the bridge is gone, or far too slow
            if self.wait_for(lambda alive: bridge not in alive, LOST_GRACE_S):
                raise BridgeLost(bridge)
            raise TimeoutError(f"bridge {bridge!r} gave no reply within {self.timeout} s")
        if reply.ok is None:
            error = _error_of(reply.err.payload.to_bytes())
            kind = BridgeRejected if error.code in _INPUT_ERRORS else BridgeError
            raise kind(bridge, error.code, error.message)
        try:
            return decode(reply.ok.payload.to_bytes(), reply_type)
        except ProtocolError as exc:  # a bridge that answers what no bridge would send
            raise BridgeError(bridge, exc.code, f"its reply does not decode: {exc}") from None

    def close(self) -> None:
        self._tokens.undeclare()
        for querier in self._queriers.values():
            querier.undeclare()
        self._queriers.clear()
        if self._owns_session:
            self.session.close()


def _error_of(payload: bytes) -> ErrorReply:
    try:
        return decode(payload, ErrorReply)
    except ProtocolError:
        return ErrorReply(code="internal", message=payload[:200].decode(errors="replace"))
