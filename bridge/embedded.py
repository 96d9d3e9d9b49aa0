"""The embedded default: a router and a bridge inside this process, so one command needs no
external service (``skybridge up``). A router already listening on the endpoint (``skybridge
router`` or a ``zenohd``) is joined instead of replaced."""

from __future__ import annotations

import contextlib
from collections.abc import Iterator

import zenoh

from bridge.protocol import DEFAULT_PREFIX, DEFAULT_ROUTER_ENDPOINT
from bridge.server import Bridge
from bridge.session import open_session
from bridge.sims import parse_sim

# The OS's words, in Zenoh's error, for an endpoint taken here or on another machine.
ADDRESS_IN_USE = "Address already in use"
NOT_HERE = "Cannot assign requested address"


@contextlib.contextmanager
def embedded_router(router: str = DEFAULT_ROUTER_ENDPOINT) -> Iterator[zenoh.Session | None]:
    """Run a router listening on ``router`` for as long as the context lasts, or, if the
    endpoint is taken (or is another machine's address), assume a router is there to join.
    Yields the router's session, or ``None`` when it joins one; a malformed endpoint raises
    ``ValueError``."""
    try:
        router_session = open_session("router", connect=[], listen=[router])
    except ValueError as exc:
        if ADDRESS_IN_USE not in str(exc) and NOT_HERE not in str(exc):
            raise
        yield None  # a router is there, or the endpoint is not ours to listen on: join it
        return
    try:
        yield router_session
    finally:
        router_session.close()


@contextlib.contextmanager
def hosted_bridge(
    sim: str = "c172",
    count: int = 1,
    router: str = DEFAULT_ROUTER_ENDPOINT,
    name: str = "embedded",
    prefix: str = DEFAULT_PREFIX,
    speed: float | None = None,
) -> Iterator[Bridge]:
    """Host a bridge of ``count`` x ``sim`` on a session of its own, connected to ``router``;
    closing it closes the bridge, then the session."""
    spec, variant = parse_sim(sim)
    with contextlib.ExitStack() as stack:
        session = open_session(connect=[router])
        stack.callback(session.close)
        bridge = Bridge(session, spec, variant, count, name, prefix, speed)
        bridge.start()
        stack.callback(bridge.close)
        yield bridge
