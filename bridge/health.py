"""Liveliness health: the token each long-running process holds, and how to ask for it.

A bridge holds ``<prefix>/S/B``, an agent ``<prefix>/agent/A`` and a service (the recorder, the
MAVLink and XPC adapters) ``<prefix>/service/K/N`` (:class:`bridge.protocol.ServiceKeys`), each
declared once the process is ready and kept while it runs. ``skybridge health --token KEY``
asks the bus whether a token matching KEY is alive. A container healthcheck runs it with the
service's own Zenoh config (``--zenoh-config``), so the probe passes the router's
authentication as the service does: an alive token proves the process is up *and* reachable
through the router, which a port check cannot.
"""

from __future__ import annotations

import time

import zenoh


def alive_tokens(session: zenoh.Session, key: str, timeout: float) -> list[str]:
    """The liveliness tokens matching ``key``, asked until one answers or ``timeout`` passes
    (a session that has just opened may not reach its router at once)."""
    deadline = time.monotonic() + timeout
    while True:
        remaining = deadline - time.monotonic()
        replies = session.liveliness().get(key, timeout=max(0.1, min(1.0, remaining)))
        found = sorted({str(reply.ok.key_expr) for reply in replies if reply.ok is not None})
        if found or time.monotonic() >= deadline:
            return found
        time.sleep(min(0.1, max(0.0, deadline - time.monotonic())))
