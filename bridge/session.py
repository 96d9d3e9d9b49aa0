"""Opening Zenoh sessions the way every Skybridge process does.

Peers and the embedded router never use multicast scouting (nothing leaves the configured
endpoints), and a peer that cannot reach its router yet keeps retrying in the background, so
processes may start in any order.
"""

from __future__ import annotations

import json
from collections.abc import Sequence

import zenoh

from bridge.protocol import DEFAULT_ROUTER_ENDPOINT

LOOPBACK_ANY_PORT = "tcp/127.0.0.1:0"


def session_config(
    mode: str = "peer",
    connect: Sequence[str] = (DEFAULT_ROUTER_ENDPOINT,),
    listen: Sequence[str] = (LOOPBACK_ANY_PORT,),
) -> zenoh.Config:
    """A Zenoh config: ``mode`` is ``"peer"``, ``"client"`` or ``"router"``."""
    if mode not in ("peer", "client", "router"):
        raise ValueError(f"mode must be peer, client or router, got {mode!r}")
    config = zenoh.Config()
    config.insert_json5("mode", json.dumps(mode))
    config.insert_json5("connect/endpoints", json.dumps(list(connect)))
    config.insert_json5("listen/endpoints", json.dumps(list(listen)))
    config.insert_json5("scouting/multicast/enabled", "false")
    return config


def open_session(
    mode: str = "peer",
    connect: Sequence[str] = (DEFAULT_ROUTER_ENDPOINT,),
    listen: Sequence[str] = (LOOPBACK_ANY_PORT,),
) -> zenoh.Session:
    """Open a session; a bad endpoint string raises ``ValueError`` with Zenoh's reason."""
    try:
        return zenoh.open(session_config(mode, connect, listen))
    except zenoh.ZError as exc:
        where = f"connect={list(connect)}, listen={list(listen)}"
        raise ValueError(f"cannot open a Zenoh {mode} session ({where}): {exc}") from exc
