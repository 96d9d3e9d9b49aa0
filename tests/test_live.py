"""``skybridge foxglove`` (recordings.live) against Foxglove's own WebSocket client
(tests/foxglove_ws.py): the raw and derived channels a recording has, live, within a second of
the bus."""

from __future__ import annotations

import json
import re
import subprocess
import sys
import threading
import time

import msgspec
import numpy as np
import pytest

from bridge.client import RemoteEnv, RemoteVectorEnv
from bridge.health import alive_tokens
from bridge.protocol import AgentKeys, States, TrainingMetrics, decode
from bridge.session import open_session
from recordings.channels import foxglove_schema, protocol_schema
from recordings.foxglove import LocationFix
from recordings.live import LiveConfig, LiveServer
from skybridge.cli import build_parser
from tests.bus import served, wait_until
from tests.foxglove_ws import ROOT, foxglove_client, free_port, read_client


def skybridge(*args: str) -> list[str]:
    return [sys.executable, "-m", "skybridge", *args]


def fly(env: RemoteEnv, until: threading.Event) -> None:
    """Step the bridged aircraft about 50 times a second until ``until`` is set."""
    env.reset(seed=0)
    while not until.wait(0.02):
        env.step(np.zeros(env.action_space.shape, np.float32))


def test_foxglove_client_gets_raw_and_derived_channels_matching_the_bus_within_a_second(
    router_endpoint, hosted
):
    hosted("live", 1)
    port = free_port()
    server = subprocess.Popen(
        skybridge("foxglove", "--port", str(port), "--connect", router_endpoint),
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
    )
    session = open_session(connect=[router_endpoint])
    on_bus: dict[int, bytes] = {}  # stamp_ns -> the States payload as the bus carried it
    state_key = "skybridge/c172/live/state"
    subscriber = session.declare_subscriber(
        state_key, lambda s: on_bus.setdefault(decode(s.payload.to_bytes(), States).stamp_ns,
                                               s.payload.to_bytes())
    )  # fmt: skip
    stop_flying = threading.Event()
    env = RemoteEnv("c172", "live", connect=[router_endpoint])
    flying = threading.Thread(target=fly, args=(env, stop_flying))
    try:
        assert alive_tokens(session, "skybridge/service/foxglove/foxglove", timeout=20.0)
        location = "foxglove/c172/live/0/location"
        client = foxglove_client(f"ws://127.0.0.1:{port}", 20, 30, state_key, location)
        flying.start()
        channels, messages = read_client(client)
    finally:
        stop_flying.set()
        if flying.is_alive():
            flying.join(10)
        env.close()
        subscriber.undeclare()
        server.terminate()
        output = server.communicate(timeout=20)[0]
        session.close()
    assert server.returncode == 0, output
    assert re.search(r"foxglove: \d+ messages, \d+ derived", output)  # its counts at the end
    # The channels a recording has: the protocol's schema on the raw one, Foxglove's on the
    # derived one.
    assert channels[state_key]["schemaName"] == "skybridge.States"
    assert channels[state_key]["schema"].encode() == protocol_schema(States)
    assert channels[location]["schemaName"] == "foxglove.LocationFix"
    assert channels[location]["schema"].encode() == foxglove_schema(LocationFix)
    assert {"encoding": "json", "schemaEncoding": "jsonschema"}.items() <= channels[
        location
    ].items()
    raw = [m for m in messages if m["topic"] == state_key]
    fixes = [m for m in messages if m["topic"] == location]
    assert len(raw) >= 20
    assert len(fixes) >= 20
    for message in raw:  # byte for byte what the bus carried, within a second of its stamp
        states = decode(message["text"].encode(), States)
        assert on_bus[states.stamp_ns] == message["text"].encode()
        assert -1 < message["received_ms"] - states.stamp_ns / 1e6 < 1000  # (Date.now(): ms)
    published = {
        s.stamp_ns: s.telemetry
        for payload in on_bus.values()
        for s in decode(payload, States).states
    }
    for message in fixes:  # each fix is the position of the state it was derived from
        fix = msgspec.json.decode(message["text"], type=LocationFix)
        telemetry = published[fix.timestamp.sec * 1_000_000_000 + fix.timestamp.nsec]
        assert fix.latitude == telemetry["latitude_deg"]
        assert fix.longitude == telemetry["longitude_deg"]
        latency_ms = message["received_ms"] - fix.timestamp.sec * 1e3 - fix.timestamp.nsec / 1e6
        assert -1 < latency_ms < 1000  # (Date.now(): whole ms)


def test_with_no_client_only_new_keys_are_derived_and_announced(router_endpoint, hosted):
    hosted("idle", 1)
    session = open_session(connect=[router_endpoint])
    live = LiveServer(session, LiveConfig(port=0))
    env = RemoteEnv("c172", "idle", connect=[router_endpoint])
    try:
        with served(live, live.serve):
            env.reset(seed=0)  # the state key's first message: its aircraft's channels
            assert wait_until(lambda: live.counts["derived"] >= 2, timeout=10.0)
            derived = live.counts["derived"]
            for _ in range(20):
                env.step(np.zeros(env.action_space.shape, np.float32))
            assert wait_until(
                lambda: live.counts["messages"] + live.counts["thinned"] >= 22, timeout=10.0
            )
            assert live.counts["derived"] == derived  # nobody watches: nothing more derived
            assert live.clients == 0
    finally:
        env.close()
        session.close()


def test_only_the_aircraft_messages_a_client_watches_are_derived(router_endpoint, hosted):
    hosted("watch", 2)
    session = open_session(connect=[router_endpoint])
    live = LiveServer(session, LiveConfig(port=0))
    envs = RemoteVectorEnv("c172", 2, connect=[router_endpoint], bridges=["watch"])
    location = "foxglove/c172/watch/1/location"
    try:
        with served(live, live.serve):
            envs.reset(seed=0)  # announces both aircraft's location, transform and scene
            assert wait_until(lambda: live.counts["derived"] >= 6, timeout=10.0)
            announced = live.counts["derived"]
            client = foxglove_client(live.url, 15, 30, location)
            assert wait_until(lambda: live.clients == 1, timeout=20.0)
            actions = np.zeros((2, *envs.single_action_space.shape), np.float32)
            while client.poll() is None:
                envs.step(actions)
                time.sleep(0.01)
            _, messages = read_client(client)
            assert wait_until(lambda: live.clients == 0, timeout=10.0)
            made = live.counts["derived"] - announced
    finally:
        envs.close()
        session.close()
    fixes = [m for m in messages if m["topic"] == location]
    assert len(fixes) == 15
    # One aircraft's location alone: not the other's, and neither transform nor scene (without
    # the watch, 2 aircraft x 2 messages a fix); a fix or two may fall between the client's last
    # message and its unsubscribe.
    assert 15 <= made <= 17


def test_a_lockstep_bridge_states_go_out_at_most_states_hz_a_second(router_endpoint, hosted):
    hosted("fast", 1)
    session = open_session(connect=[router_endpoint])
    live = LiveServer(session, LiveConfig(port=0, states_hz=20.0))
    env = RemoteEnv("c172", "fast", connect=[router_endpoint])
    state_key = "skybridge/c172/fast/state"
    try:
        with served(live, live.serve):
            env.reset(seed=0)
            assert wait_until(lambda: live.counts["messages"] >= 1, timeout=10.0)
            client = foxglove_client(live.url, 30, 30, state_key)
            assert wait_until(lambda: live.clients == 1, timeout=20.0)
            steps = 0
            while client.poll() is None:  # as fast as the bridge steps: hundreds a second
                env.step(np.zeros(env.action_space.shape, np.float32))
                steps += 1
            _, messages = read_client(client)
    finally:
        env.close()
        session.close()
    received_ms = [m["received_ms"] for m in messages if m["topic"] == state_key]
    assert len(received_ms) == 30
    assert received_ms[-1] - received_ms[0] >= 29 * 1000 / 20 * 0.9  # 20 a second, not more
    assert steps > 3 * 30  # the bus ran far faster
    assert live.counts["thinned"] > 2 * 30


def test_a_payload_that_fails_its_schema_goes_out_as_it_came_and_serving_goes_on(
    router_endpoint,
):
    session = open_session(connect=[router_endpoint])
    # (every States payload sent at once: none thinned out)
    live = LiveServer(session, LiveConfig(port=0, prefix="livebad", states_hz=1e9))
    key = "livebad/c172/b/state"
    good = msgspec.json.encode(States(bridge="b", stamp_ns=time.time_ns(), states=[]))
    try:
        with served(live, live.serve):
            session.put(key, good)  # the channel, announced to the client when it connects
            assert wait_until(lambda: live.counts["messages"] == 1, timeout=10.0)
            client = foxglove_client(live.url, 3, 30, key)
            assert wait_until(lambda: live.clients == 1, timeout=20.0)
            for payload in (b'{"bridge": 3}', b"not json at all", good):
                session.put(key, payload)
            _, messages = read_client(client)
            assert [m["text"].encode() for m in messages] == [
                b'{"bridge": 3}',
                b"not json at all",
                good,
            ]
            assert live.counts["invalid"] == 2
            session.put("livebad/other/key", b"\x00\x01")  # outside the layout: schemaless
            assert wait_until(lambda: live.counts["messages"] == 5, timeout=10.0)
            assert live.counts["dropped"] == 0
    finally:
        session.close()


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (["--port", "70000"], "port must be 0..65535"),
        (["--states-hz", "0"], "states_hz must be a finite number > 0"),
        (["--states-hz", "nan"], "states_hz must be a finite number > 0"),
        (["--prefix", "a*"], "prefix part 'a*' must be"),
        (["--layout", "/no-such-folder/layout.json"], "No such file or directory"),
        (["--layout", "unwritten.json", "--layout-bridge", "a b"], "bridge 'a b' must be"),
        (["--layout", "unwritten.json", "--layout-instance", "-1"], "instance must be >= 0"),
    ],
)
def test_foxglove_command_rejects_bad_input_with_a_clear_error(tmp_path, args, message):
    result = subprocess.run(
        skybridge("foxglove", *args),
        cwd=tmp_path,
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert result.returncode == 2
    assert message in " ".join(result.stderr.split())  # rich wraps long lines
    assert not any(tmp_path.iterdir())  # no layout written


def test_foxglove_command_refuses_a_port_in_use(router_endpoint):
    session = open_session(connect=[router_endpoint])
    live = LiveServer(session, LiveConfig(port=0))
    try:
        result = subprocess.run(
            skybridge("foxglove", "--port", str(live.port), "--connect", router_endpoint),
            capture_output=True,
            text=True,
            timeout=60,
        )
    finally:
        live.close()
        session.close()
    assert result.returncode == 2
    assert "Address already in use" in " ".join(result.stderr.split())


def test_the_documented_layout_is_what_the_command_writes_and_plots_real_training_figures(
    tmp_path,
):
    written = tmp_path / "layout.json"
    result = subprocess.run(
        skybridge("foxglove", "--layout", str(written)), capture_output=True, text=True, timeout=60
    )
    assert result.returncode == 0, result.stderr
    assert written.read_text() == (ROOT / "docs" / "foxglove-layout.json").read_text()
    # The training tab plots the metrics of `agent train`'s default agent, fields they carry.
    trainer = build_parser("agent").parse_args(["agent", "train"]).name
    (training,) = [
        t for t in json.loads(written.read_text())["content"]["tabs"] if t["title"] == "training"
    ]
    paths = [series["value"] for series in training["content"]["config"]["paths"]]
    assert paths
    for path in paths:
        topic, field = path.split(".")
        assert topic == AgentKeys(trainer).metrics
        assert field in TrainingMetrics.__struct_fields__
