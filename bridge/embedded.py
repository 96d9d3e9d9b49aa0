"""The embedded default: a router and a bridge inside this process, so one command needs no
external service. A router already listening on the endpoint (``skybridge router`` or a
``zenohd``) is joined instead of replaced."""

from __future__ import annotations

import contextlib
from collections.abc import Iterator
from dataclasses import dataclass

from bridge.protocol import DEFAULT_PREFIX, DEFAULT_ROUTER_ENDPOINT
from bridge.server import Bridge
from bridge.session import open_session
from bridge.sims import parse_sim


@dataclass(frozen=True)
class Stack:
    """What an embedded stack offers its user: where to connect, and which bridge to use."""

    connect: str
    bridge: Bridge
    embedded_router: bool


@contextlib.contextmanager
def embedded_router(router: str = DEFAULT_ROUTER_ENDPOINT) -> Iterator[bool]:
    """Run a router listening on ``router`` for as long as the context lasts, or, if the
    endpoint is taken, assume a router is there to join. Yields whether it runs one."""
    try:
        router_session = open_session("router", connect=[], listen=[router])
    except ValueError:  # the endpoint is taken: assume a router is there and join it
        yield False
        return
    try:
        yield True
    finally:
        router_session.close()


@contextlib.contextmanager
def embedded_stack(
    sim: str = "c172",
    count: int = 1,
    router: str = DEFAULT_ROUTER_ENDPOINT,
    name: str = "embedded",
    prefix: str = DEFAULT_PREFIX,
    speed: float | None = None,
) -> Iterator[Stack]:
    """Run a router on ``router`` (or join the one there) and a bridge of ``count`` x ``sim``."""
    spec, variant = parse_sim(sim)
    with contextlib.ExitStack() as stack:
        embedded = stack.enter_context(embedded_router(router))
        session = open_session(connect=[router])
        stack.callback(session.close)
        bridge = Bridge(session, spec, variant, count, name, prefix, speed)
        bridge.start()
        stack.callback(bridge.close)
        yield Stack(connect=router, bridge=bridge, embedded_router=embedded)
