"""Helpers for tests that talk over a real Zenoh bus on loopback."""

from __future__ import annotations

import contextlib
import signal
import socket
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Iterator

import zenoh

from bridge.mavlink import MavlinkAdapter
from bridge.protocol import Keys, State, States, decode
from bridge.session import open_session
from bridge.xpc import XpcServer


def free_endpoint() -> str:
    """A TCP loopback endpoint on a port that was free a moment ago."""
    with socket.socket() as probe:
        probe.bind(("127.0.0.1", 0))
        return f"tcp/127.0.0.1:{probe.getsockname()[1]}"


def start_router(endpoint: str):
    return open_session("router", connect=[], listen=[endpoint])


def start_bridge_process(router: str, name: str, count: int, *extra: str) -> subprocess.Popen:
    """``skybridge bridge`` as its own process, connected to ``router``."""
    command = [sys.executable, "-m", "skybridge", "bridge", "--count", str(count), "--name", name]
    return subprocess.Popen(
        [*command, "--connect", router, *extra], stdout=subprocess.DEVNULL, stderr=subprocess.PIPE
    )


def stop(process: subprocess.Popen) -> None:
    if process.poll() is None:
        process.terminate()
        try:
            process.wait(timeout=10)
        except subprocess.TimeoutExpired:
            process.kill()
            process.wait()


def subscribe_states(
    session: zenoh.Session, keys: Keys, instance: int, put: Callable[[State], None]
) -> zenoh.Subscriber:
    """Subscribe to the bridge's ``state`` key; hand each ``State`` of ``instance`` to ``put``."""

    def on_sample(sample: zenoh.Sample) -> None:
        for state in decode(sample.payload.to_bytes(), States).states:
            if state.instance == instance:
                put(state)

    return session.declare_subscriber(keys.verb("state"), on_sample)


def matched_publisher(session, key: str):
    """A publisher on ``key`` once the bridge's subscription has reached it (puts sent before
    that are dropped by Zenoh, as on any pub/sub bus)."""
    publisher = session.declare_publisher(key)
    assert wait_until(lambda: publisher.matching_status.matching)
    return publisher


def wait_until(predicate, timeout: float = 10.0, interval: float = 0.02) -> bool:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if predicate():
            return True
        time.sleep(interval)
    return predicate()


def sigterm_once_written(command: list[str], path, timeout: float = 60.0) -> tuple[int, str]:
    """Start ``command``, send it SIGTERM once ``path`` exists; its exit code and output."""
    process = subprocess.Popen(command, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    try:
        assert wait_until(path.is_file, timeout=timeout)
        process.send_signal(signal.SIGTERM)
        output, _ = process.communicate(timeout=timeout)
    finally:
        stop(process)
    return process.returncode, output


@contextlib.contextmanager
def served(service, run: Callable[[], None]) -> Iterator[threading.Thread]:
    """``run`` (a service's loop) in a thread for the block; then ``service.stop`` is set and
    the service closed."""
    thread = threading.Thread(target=run)
    thread.start()
    try:
        yield thread
    finally:
        service.stop.set()
        thread.join(10.0)
        service.close()


@contextlib.contextmanager
def serving_mavlink(
    session: zenoh.Session, out: str, signing_key: bytes | None = None
) -> Iterator[MavlinkAdapter]:
    """A MAVLink adapter on ``session`` sending to ``out``, serving in a thread for the block."""
    adapter = MavlinkAdapter(session, out, signing_key)
    with served(adapter, adapter.run):
        yield adapter


@contextlib.contextmanager
def serving_xpc(
    session: zenoh.Session, bridge: str, **options
) -> Iterator[tuple[XpcServer, threading.Thread]]:
    """An XPC adapter for ``bridge`` on ``session`` (a free UDP port unless ``options`` say),
    serving in a thread for the block: the server and its thread."""
    server = XpcServer(session, bridge, **{"port": 0, **options})
    with served(server, server.serve) as thread:
        yield server, thread
