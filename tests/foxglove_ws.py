"""Foxglove's own WebSocket client (``@foxglove/ws-protocol`` on the ``ws`` package, run by Node
from ``tests/foxglove_client.js``; ``make test`` installs both into .venv/node), for the tests
of the live server."""

from __future__ import annotations

import json
import os
import subprocess
from pathlib import Path

import pytest

from tests.bus import free_endpoint

ROOT = Path(__file__).resolve().parents[1]
NODE_MODULES = ROOT / ".venv" / "node" / "node_modules"
CLIENT = Path(__file__).with_name("foxglove_client.js")


def free_port() -> int:
    return int(free_endpoint().rsplit(":", 1)[1])


def foxglove_client(url: str, count: int, timeout_s: float, *topics: str) -> subprocess.Popen:
    """Foxglove's client subscribed to ``topics``, printing a JSON line per channel and message."""
    if not (NODE_MODULES / "@foxglove" / "ws-protocol").is_dir():
        pytest.fail(f"Foxglove's client is not installed in {NODE_MODULES}: run make test")
    return subprocess.Popen(
        ["node", str(CLIENT), url, str(count), str(timeout_s), *topics],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        env={**os.environ, "NODE_PATH": str(NODE_MODULES)},
    )


def read_client(client: subprocess.Popen) -> tuple[dict[str, dict], list[dict]]:
    """The channels it saw advertised (by topic) and the messages it received, once it exits."""
    out, err = client.communicate(timeout=60)
    lines = [json.loads(line) for line in out.splitlines()]
    assert client.returncode == 0, (lines[-1:], err)
    channels = {line["channel"]["topic"]: line["channel"] for line in lines if "channel" in line}
    return channels, [line["message"] for line in lines if "message" in line]
