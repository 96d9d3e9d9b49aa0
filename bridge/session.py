"""Opening Zenoh sessions the way every Skybridge process does.

Peers and the embedded router never use multicast scouting (nothing leaves the configured
endpoints), and a peer that cannot reach its router yet keeps retrying in the background, so
processes may start in any order.

A Zenoh JSON5 config file (``--zenoh-config``) may describe the session instead: its mode,
endpoints, user / password and access control. The mode and endpoints given alongside it
override the file's; multicast scouting stays off whatever the file says, so a secured process
still talks only to the endpoints it names. A relative ``dictionary_file`` (the router's
user / password list) is taken relative to the config file, so a config directory works from
any working directory. See docs/security.md for the shipped configs.
"""

from __future__ import annotations

import json
import re
from collections.abc import Sequence
from pathlib import Path

import zenoh

from bridge.protocol import DEFAULT_ROUTER_ENDPOINT

LOOPBACK_ANY_PORT = "tcp/127.0.0.1:0"
MODES = ("peer", "client", "router")
DICTIONARY_FILE = "transport/auth/usrpwd/dictionary_file"
# Zenoh's errors name the Rust source line that raised them, and a config value's error comes
# wrapped in the JSON5 parser's debug output: noise for a user.
_RUST_LOCATION = re.compile(r"\s+at \S+\.rs:\d+\.?")
_JSON5_ERROR = re.compile(r'^Json5Err\(Message \{ msg: "(.*)", location: .*\}\)$', re.DOTALL)


def zenoh_reason(exc: Exception) -> str:
    """Zenoh's error message without the Rust source location and the parser's wrapping."""
    reason = _RUST_LOCATION.sub("", str(exc).strip())
    return _JSON5_ERROR.sub(r"\1", reason)


def load_config_file(path: str | Path) -> zenoh.Config:
    """A Zenoh JSON5 config file; ``ValueError`` naming the file if it is missing or invalid."""
    path = Path(path)
    if not path.is_file():
        raise ValueError(f"zenoh config {path}: no such file")
    try:
        config = zenoh.Config.from_file(str(path))
    except zenoh.ZError as exc:
        raise ValueError(f"zenoh config {path}: {zenoh_reason(exc)}") from exc
    dictionary = json.loads(config.get_json(DICTIONARY_FILE))
    if dictionary is not None:
        dictionary = path.parent / dictionary  # an absolute dictionary path stays as it is
        if not dictionary.is_file():
            raise ValueError(f"zenoh config {path}: dictionary_file {dictionary}: no such file")
        config.insert_json5(DICTIONARY_FILE, json.dumps(str(dictionary)))
    return config


def session_config(
    mode: str | None = None,
    connect: Sequence[str] | None = None,
    listen: Sequence[str] | None = None,
    config_file: str | Path | None = None,
) -> zenoh.Config:
    """A Zenoh config: ``mode`` is ``"peer"``, ``"client"`` or ``"router"``.

    Without ``config_file``, ``None`` means a peer connecting to the default router and
    listening on a free loopback port (a client listens on none). With it, ``None`` keeps what
    the file says.
    """
    if mode is not None and mode not in MODES:
        raise ValueError(f"mode must be peer, client or router, got {mode!r}")
    if config_file is None:
        config = zenoh.Config()
        mode = mode or "peer"
        connect = (DEFAULT_ROUTER_ENDPOINT,) if connect is None else connect
        if listen is None:
            listen = () if mode == "client" else (LOOPBACK_ANY_PORT,)
    else:
        config = load_config_file(config_file)
    if mode is not None:
        config.insert_json5("mode", json.dumps(mode))
    if connect is not None:
        config.insert_json5("connect/endpoints", json.dumps(list(connect)))
    if listen is not None:
        config.insert_json5("listen/endpoints", json.dumps(list(listen)))
    config.insert_json5("scouting/multicast/enabled", "false")
    return config


def open_session(
    mode: str | None = None,
    connect: Sequence[str] | None = None,
    listen: Sequence[str] | None = None,
    config_file: str | Path | None = None,
) -> zenoh.Session:
    """Open a session (arguments as :func:`session_config`); ``ValueError`` with Zenoh's reason
    for a bad endpoint, a bad config file or, for a client, a router that refused it."""
    try:
        config = session_config(mode, connect, listen, config_file)
        return zenoh.open(config)
    except zenoh.ZError as exc:
        reason = zenoh_reason(exc)
        where = [f"connect={list(connect)}"] if connect is not None else []
        where += [f"listen={list(listen)}"] if listen is not None else []
        where += [f"config {config_file}"] if config_file is not None else []
        if "Unable to connect" in reason:
            reason += " (is the router up and, if it asks for one, is the user / password right?)"
        kind = f"Zenoh {mode} session" if mode else "Zenoh session"
        raise ValueError(f"cannot open a {kind} ({', '.join(where)}): {reason}") from exc
