"""Fuzzing the consumers of the bus (issue 22): the recorder, the MAVLink adapter, the autopilot
service and the XPC adapter, each fed :data:`PER_CONSUMER` seeded malformed messages on every
key it subscribes to, then valid traffic.

The inputs (:func:`fuzzed`) start from a valid message of the key's type and break it: random
bytes, truncation, a flipped byte, a field set to a non-finite or huge number (``1e308``,
``1e999``, a 400-digit integer), to nesting thousands deep, to a 65,535-entry array or to the
wrong type, an unknown field, or the whole message nested or of the wrong type. Each consumer
must stay alive, count what it dropped (at least every input that fails the key's schema) and
still do its job on valid traffic afterwards. The counts, the seeds and each consumer's memory
before and after are printed (``pytest -s``); docs/security.md quotes them.
"""

from __future__ import annotations

import json
import socket
import threading
import time
import zlib
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest

from agent.policy import SHIPPED_C172_POLICY, load_policy
from bridge.client import RemoteEnv
from bridge.protocol import (
    AgentNavigate,
    AgentStatus,
    AgentTarget,
    Diagnostics,
    Event,
    Keys,
    Message,
    MissionItem,
    ProtocolError,
    State,
    States,
    TrainingMetrics,
    decode,
    encode,
)
from bridge.session import open_session
from recordings.recorder import Recorder
from sim.c172 import C172Env
from skybridge.fly import Autopilot
from tests.bus import serving_mavlink, serving_xpc, wait_until
from tests.test_mavlink import free_udp_port, ground_station, receive
from tests.test_recordings import payloads

SEED = 20261221
PER_CONSUMER = 10_000
BRIDGE = "fuzzed"
KEYS = Keys("c172", BRIDGE)
NASTY = [
    b"1e308", b"-1e308", b"1e999", b'"NaN"', b"1" + b"0" * 400, b"null", b'"x"', b"[]", b"{}",
    b"true", b"-1", b"[" * 3000 + b"]" * 3000, b'{"a":' * 3000 + b"1" + b"}" * 3000,
]  # fmt: skip
HUGE_ARRAY = b"[" + b"1.0," * 65_534 + b"1.0]"


def telemetry() -> dict:
    env = C172Env("hold")
    env.reset(seed=0)
    record = env.telemetry()
    env.close()
    return record


def valid_messages() -> dict[type[Message], Message]:
    """A valid message of each type the consumers read."""
    state = State(
        bridge=BRIDGE, instance=0, episode=1, step=1, paused=False, stamp_ns=1,
        telemetry=telemetry(),
    )  # fmt: skip
    return {
        States: States(bridge=BRIDGE, stamp_ns=1, states=[state]),
        Event: Event(bridge=BRIDGE, instance=0, episode=1, step=1, stamp_ns=1, kind="pause"),
        Diagnostics: Diagnostics(
            bridge=BRIDGE,
            served_queries=1,
            rejected_queries=0,
            accepted_ctrl=0,
            dropped_ctrl=0,
            busy_s=0.1,
            last_error="",
        ),
        AgentStatus: AgentStatus(
            agent="pilot",
            policy="p",
            mode="autopilot",
            sim="c172",
            bridge=BRIDGE,
            instance=0,
            episode=1,
            step=1,
            stamp_ns=1,
            target_heading_deg=164.0,
            target_altitude_ft=6000.0,
            altitude_error_ft=0.0,
            heading_error_deg=0.0,
            in_band=True,
        ),
        AgentNavigate: AgentNavigate(
            mode="auto",
            mission=[
                MissionItem(
                    command="waypoint", latitude_deg=47.4, longitude_deg=-122.3, altitude_ft=6000.0
                )
            ],
        ),
        TrainingMetrics: TrainingMetrics(
            agent="trainer",
            algo="ppo",
            update=1,
            global_step=1,
            stamp_ns=1,
            steps_per_s=1.0,
            episodes=0,
            mean_return=None,
            mean_length=None,
            in_band_pct=None,
            losses={},
        ),
        AgentTarget: AgentTarget(heading_deg=90.0, altitude_ft=5000.0),
    }


def leaves(value: object, path: tuple = ()) -> Iterator[tuple]:
    """The path of every scalar in a JSON value."""
    if isinstance(value, dict):
        for key, item in value.items():
            yield from leaves(item, (*path, key))
    elif isinstance(value, list):
        for index, item in enumerate(value):
            yield from leaves(item, (*path, index))
    else:
        yield path


def replaced(value: object, path: tuple, raw: bytes) -> bytes:
    """``value`` as JSON with the scalar at ``path`` written as ``raw``."""
    copy = json.loads(json.dumps(value))
    target = copy
    for step in path[:-1]:
        target = target[step]
    target[path[-1]] = "@@"
    return json.dumps(copy).encode().replace(b'"@@"', raw, 1)


def fuzzed(message: Message, seed: int, count: int) -> Iterator[bytes]:
    """``count`` malformed variants of ``message`` (see the module docstring), seeded."""
    rng = np.random.default_rng(seed)
    valid = encode(message)
    value = json.loads(valid)
    paths = list(leaves(value))
    for _ in range(count):
        kind = int(rng.integers(0, 8))
        if kind == 0:
            yield rng.bytes(int(rng.integers(0, 300)))
        elif kind == 1:
            yield valid[: int(rng.integers(0, len(valid)))]
        elif kind == 2:
            flipped = bytearray(valid)
            flipped[int(rng.integers(0, len(valid)))] ^= 1 << int(rng.integers(0, 8))
            yield bytes(flipped)
        elif kind in (3, 4):
            path = paths[int(rng.integers(0, len(paths)))]
            nasty = HUGE_ARRAY if rng.random() < 0.002 else NASTY[int(rng.integers(0, len(NASTY)))]
            yield replaced(value, path, nasty)
        elif kind == 5:
            yield valid[:-1] + b', "unknown_field": 1}'
        elif kind == 6:
            yield b'{"wrapped": ' * 2000 + valid + b"}" * 2000
        else:
            yield [b"[]", b'"States"', b"42", b"null", b"[" + valid + b"]"][int(rng.integers(0, 5))]


def schema_invalid(payload: bytes, message_type: type[Message]) -> bool:
    try:
        decode(payload, message_type)
    except ProtocolError:
        return True
    return False


def rss_mib() -> float:
    for line in Path("/proc/self/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1]) / 1024
    raise RuntimeError("no VmRSS")


def feed(session, plan: list[tuple[str, type[Message]]], label: str) -> tuple[int, int]:
    """Publish :data:`PER_CONSUMER` inputs spread over ``plan``'s keys; returns the number sent
    and how many of them fail their key's schema (``feed.sent`` keeps them, by key)."""
    messages = valid_messages()
    sent = invalid = 0
    feed.sent = {key: [] for key, _ in plan}
    for key, message_type in plan:
        seed = SEED + zlib.crc32(f"{label} {key}".encode())
        publisher = session.declare_publisher(key)
        assert wait_until(lambda p=publisher: p.matching_status.matching), key
        for payload in fuzzed(messages[message_type], seed, PER_CONSUMER // len(plan)):
            publisher.put(payload)
            feed.sent[key].append(payload)
            sent += 1
            invalid += schema_invalid(payload, message_type)
        publisher.undeclare()
    return sent, invalid


def report(label: str, sent: int, invalid: int, dropped: int, rss: tuple[float, float]) -> None:
    print(
        f"\n{label}: {sent} inputs ({invalid} fail their schema), {dropped} counted (dropped, "
        f"or recorded raw), RSS {rss[0]:.0f} -> {rss[1]:.0f} MiB (the test process)"
    )


@pytest.fixture
def lockstep(hosted, router_endpoint):
    """A lockstep bridge of one C172, reset, and a session beside it."""
    hosted(BRIDGE, 1)
    session = open_session(connect=[router_endpoint])
    env = RemoteEnv("c172", BRIDGE, 0, session=session)
    env.reset(seed=3)
    yield session, env
    env.close()
    session.close()


def test_the_recorder_records_every_input_and_goes_on(lockstep, tmp_path):
    session, env = lockstep
    plan = [
        (KEYS.verb("state"), States), (KEYS.instance_verb(0, "event"), Event),
        (KEYS.verb("diagnostics"), Diagnostics), ("skybridge/agent/pilot/status", AgentStatus),
        ("skybridge/agent/trainer/metrics", TrainingMetrics),
        ("skybridge/agent/pilot/navigate", AgentNavigate),
    ]  # fmt: skip
    path = tmp_path / "fuzzed.mcap"
    before = rss_mib()
    with Recorder(session, path, keys=[k for k, _ in plan]) as recorder:
        sent, invalid = feed(session, plan, "recorder")
        for _ in range(5):
            env.step(np.zeros(4, dtype=np.float32))
        # The bridge's own publications on those keys (its diagnostics, the steps) come too.
        assert wait_until(lambda: recorder.stats().written >= sent + 5, timeout=60)
        assert recorder.problem() is None
    stats = recorder.stats()
    report("recorder", sent, invalid, stats.invalid, (before, rss_mib()))
    assert stats.error == ""
    assert stats.dropped == 0
    assert stats.invalid == invalid  # every input stored as it came; the bad ones counted
    recorded = payloads(path)
    for key, inputs in feed.sent.items():
        assert [p for p in recorded[key] if p in set(inputs)] == inputs, key  # all, in order
    steps = [s.step for m in recorded[KEYS.verb("state")][-5:] for s in decode(m, States).states]
    assert steps == [1, 2, 3, 4, 5]  # the valid traffic after it
    assert f"foxglove/c172/{BRIDGE}/0/location" in recorded


def test_the_mavlink_adapter_counts_what_it_drops_and_streams_on(lockstep):
    session, env = lockstep
    port = free_udp_port()
    gcs = ground_station(port)
    plan = [
        (KEYS.verb("state"), States), (KEYS.instance_verb(0, "event"), Event),
        ("skybridge/agent/pilot/status", AgentStatus),
        ("skybridge/agent/pilot/navigate", AgentNavigate),
    ]  # fmt: skip
    before = rss_mib()
    try:
        with serving_mavlink(session, f"udpout:127.0.0.1:{port}") as adapter:
            assert receive(gcs, "HEARTBEAT", timeout=10.0, system=1) is not None
            bad = adapter.counts["bad"]
            sent, invalid = feed(session, plan, "mavlink")
            assert wait_until(lambda: adapter.counts["bad"] - bad >= invalid, timeout=60)
            env.set_pose(latitude_deg=47.0, longitude_deg=-122.0)  # valid traffic: a new place
            assert wait_until(lambda: at(receive(gcs, "GLOBAL_POSITION_INT", system=1)), 10)
            dropped = adapter.counts["bad"] - bad
    finally:
        gcs.close()
    report("mavlink adapter", sent, invalid, dropped, (before, rss_mib()))
    assert invalid <= dropped <= sent


def at(position) -> bool:
    """A GLOBAL_POSITION_INT at 47 N 122 W, within a few metres."""
    return (
        position is not None
        and abs(position.lat - 470_000_000) < 1000
        and abs(position.lon + 1_220_000_000) < 1000
    )


def test_the_autopilot_counts_bad_targets_and_states_and_flies_on(hosted, router_endpoint):
    hosted(BRIDGE, 1, speed=4.0, variant="hold-trimmed", episode_s=900.0)
    session = open_session(connect=[router_endpoint])
    autopilot = Autopilot(session, load_policy(SHIPPED_C172_POLICY), BRIDGE, name="pilot")
    flown: list[int] = []
    flying = threading.Thread(target=lambda: flown.append(autopilot.fly_realtime(None)))
    before = rss_mib()
    try:
        flying.start()
        plan = [
            ("skybridge/agent/pilot/target", AgentTarget), (KEYS.verb("state"), States),
            ("skybridge/agent/pilot/navigate", AgentNavigate),
        ]  # fmt: skip
        sent, invalid = feed(session, plan, "autopilot")
        dropped = lambda: (  # noqa: E731
            autopilot.rejected_targets + autopilot.rejected_states + autopilot.rejected_commands
        )
        assert wait_until(lambda: dropped() >= invalid, timeout=60)
        # The fuzz's valid commands may leave it in a mission, whose waypoints set their own
        # altitudes: back to holding its targets first, then a target it must fly.
        session.put("skybridge/agent/pilot/navigate", encode(AgentNavigate(mode="hold")))
        assert wait_until(lambda: autopilot.navigator.mode == "hold", timeout=20)
        session.put("skybridge/agent/pilot/target", encode(AgentTarget(altitude_ft=6100.0)))
        probe = RemoteEnv("c172", BRIDGE, 0, session=session)
        assert wait_until(
            lambda: probe.telemetry(["target_altitude_ft"])["target_altitude_ft"] == 6100.0,
            timeout=20,
        )
        probe.close()
        assert flying.is_alive()
    finally:
        autopilot.stop.set()
        flying.join(10)
        autopilot.close()
        session.close()
    report("autopilot", sent, invalid, dropped(), (before, rss_mib()))
    assert flown[0] > 0  # it answered states with controls throughout
    assert invalid <= dropped() <= sent


def test_the_xpc_adapter_counts_bad_events_and_serves_on(lockstep):
    session, _ = lockstep
    before = rss_mib()
    with serving_xpc(session, BRIDGE) as (server, _):
        sent, invalid = feed(session, [(KEYS.instance_verb(0, "event"), Event)], "xpc")
        assert wait_until(lambda: server.counts["bad_events"] == invalid, timeout=60)
        time.sleep(0.2)
        assert server.counts["bad_events"] == invalid  # and no more: the valid ones were used
        client = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        client.settimeout(5.0)
        client.sendto(b"GETP\0\0", server.address)  # still serving: a position comes back
        assert client.recvfrom(100)[0][:4] == b"POSI"
        client.close()
    report("xpc adapter", sent, invalid, server.counts["bad_events"], (before, rss_mib()))
