"""Issue 22: nothing a peer sends stops or subverts the MAVLink adapter. Bad ``States`` and
``get`` answers on a real Zenoh bus, a forged signature and junk datagrams over loopback UDP,
against a real adapter and a pymavlink ground station."""

from __future__ import annotations

import contextlib
import json
import logging
import random
import select
import socket
import threading
import time

import pytest

from bridge.mavlink import mav, mavutil
from bridge.mavlink.udpin import SUBSCRIPTION_S
from bridge.protocol import GetReply, Keys, encode
from bridge.session import open_session
from tests.bus import serving_mavlink, wait_until
from tests.test_mavlink import KEY, command, free_udp_port, ground_station, receive


@contextlib.contextmanager
def bus_and_gcs(router_endpoint, out_kind="udpout", signing_key=None):
    """A session on the router, the adapter on it and a GCS: with ``udpout`` the adapter sends
    to the GCS's port (as to QGroundControl's); with ``udpin`` the GCS sends to the adapter's."""
    with contextlib.ExitStack() as stack:
        session = open_session(connect=[router_endpoint])
        stack.callback(session.close)
        port = free_udp_port()
        if out_kind == "udpout":
            gcs = ground_station(port)
        else:
            gcs = mavutil.mavlink_connection(
                f"udpout:127.0.0.1:{port}", source_system=255, source_component=190
            )
        stack.callback(gcs.close)
        out = f"{out_kind}:127.0.0.1:{port}"
        adapter = stack.enter_context(serving_mavlink(session, out, signing_key))
        yield session, adapter, gcs, port


@contextlib.contextmanager
def no_thread_dies(monkeypatch):
    """Fail if a thread (the adapter's) ends with an exception within the block."""
    crashes: list[threading.ExceptHookArgs] = []
    monkeypatch.setattr(threading, "excepthook", crashes.append)
    try:
        yield
    finally:  # the crash explains whatever failed in the block
        assert not [f"{c.exc_type.__name__}: {c.exc_value}" for c in crashes]


def fresh(gcs, kind: str, system: int, timeout: float = 5.0):
    """The first ``kind`` from ``system`` sent after what is queued now."""
    while gcs.recv_match(blocking=False) is not None:
        pass
    return receive(gcs, kind, timeout, system=system)


def spliced(value: object, raw: bytes) -> bytes:
    """``value`` as JSON, with ``raw`` written where it has the string ``"@"``."""
    return json.dumps(value).encode().replace(b'"@"', raw)


def states(bridge: str, telemetry: bytes) -> bytes:
    """A bridge's ``States`` of instance 0 with ``telemetry`` (JSON written by hand, as the
    encoder would refuse some of it)."""
    state = {"bridge": bridge, "instance": 0, "episode": 0, "step": 1, "paused": False}
    message = {
        "bridge": bridge,
        "stamp_ns": 1,
        "states": [{**state, "stamp_ns": 1, "telemetry": "@"}],
    }
    return spliced(message, telemetry)


def with_latitude(telemetry: dict, raw: bytes) -> bytes:
    return spliced({**telemetry, "latitude_deg": "@"}, raw)


def put_all(session, key: str, payloads: list[bytes]) -> None:
    publisher = session.declare_publisher(key)
    try:
        assert wait_until(lambda: publisher.matching_status.matching)
        time.sleep(0.3)  # the adapter's subscription has reached this session
        for payload in payloads:
            publisher.put(payload)
    finally:
        publisher.undeclare()


def test_unusable_states_are_counted_dropped_and_logged_once(
    router_endpoint, hosted, monkeypatch, caplog
):
    """A real-time bridge's aircraft streams; then its ``state`` key carries an 845-byte
    ``States`` with latitude 1e308, 1e15, a string or no latitude, 3,000-deep nesting and
    random bytes. Each is counted once and logged once for the key; the aircraft's messages
    go on, with its genuine position."""
    caplog.set_level(logging.WARNING, logger="bridge.mavlink")
    hosted("tough", 1, speed=1.0, variant="hold-trimmed", episode_s=900.0)
    with no_thread_dies(monkeypatch), bus_and_gcs(router_endpoint) as (session, adapter, gcs, _):
        before = receive(gcs, "GLOBAL_POSITION_INT", system=1)
        telemetry = dict(adapter.vehicles[("tough", 0)].telemetry)
        missing = {k: v for k, v in telemetry.items() if k != "latitude_deg"}
        deep = b'{"a": ' * 3000 + b"1" + b"}" * 3000
        bad = [
            states("tough", with_latitude(telemetry, raw))
            for raw in (b"1e308", b"1e15", b'"north"', deep)
        ]
        bad += [states("tough", json.dumps(missing).encode()), random.Random(22).randbytes(845)]
        assert len(bad[1]) > 800  # a real one's size
        counted = adapter.counts["bad"]
        key = Keys("c172", "tough").verb("state")
        put_all(session, key, bad)
        assert wait_until(lambda: adapter.counts["bad"] == counted + len(bad))
        position = fresh(gcs, "GLOBAL_POSITION_INT", system=1)
        assert position.time_boot_ms > before.time_boot_ms
        genuine = adapter.vehicles[("tough", 0)].telemetry["latitude_deg"]
        assert position.lat / 1e7 == pytest.approx(genuine, abs=1e-3)  # it moves < 30 ft/s
        assert adapter.counts["bad"] == counted + len(bad)  # no encoder saw them either
        logged = [r for r in caplog.records if r.getMessage().startswith(key)]
        assert len(logged) == 1, [r.getMessage() for r in logged]
        assert not any(r.exc_info for r in caplog.records)  # no traceback


def test_a_vehicle_takes_only_usable_telemetry_and_keeps_its_last(
    router_endpoint, make_env, monkeypatch
):
    """A peer poses as bridge ``ghost`` (its tokens and a ``get`` queryable): its answers are
    garbage, no values, a record without latitude, then a real one, a second apart as the
    adapter asks again. The vehicle streams the real record; a ``States`` with latitude 1e15
    leaves it there, a usable one moves it."""
    env = make_env()
    env.reset(seed=1)
    telemetry = env.telemetry()
    missing = {k: v for k, v in telemetry.items() if k != "latitude_deg"}
    answers = [
        b"\x00 not json",
        encode(GetReply(values=[])),
        encode(GetReply(values=[missing])),
        encode(GetReply(values=[telemetry])),
    ]
    asked: list[int] = []
    keys = Keys("c172", "ghost")
    with no_thread_dies(monkeypatch), bus_and_gcs(router_endpoint) as (session, adapter, gcs, _):

        def answer(query) -> None:
            asked.append(1)
            query.reply(query.key_expr, answers[min(len(asked), len(answers)) - 1])

        queryable = session.declare_queryable(keys.instance_verb(0, "get"), answer)
        tokens = [session.liveliness().declare_token(k) for k in (keys.base, keys.instance(0))]
        try:
            position = receive(gcs, "GLOBAL_POSITION_INT", timeout=10.0, system=1)
            assert len(asked) == len(answers)
            assert position.lat == round(telemetry["latitude_deg"] * 1e7)
            assert adapter.counts["bad"] == 2  # the garbage and the record without latitude
            put_all(
                session, keys.verb("state"), [states("ghost", with_latitude(telemetry, b"1e15"))]
            )
            assert wait_until(lambda: adapter.counts["bad"] == 3)
            assert fresh(gcs, "GLOBAL_POSITION_INT", system=1).lat == position.lat
            moved = with_latitude(telemetry, b"%r" % (telemetry["latitude_deg"] + 0.5))
            put_all(session, keys.verb("state"), [states("ghost", moved)])
            assert wait_until(lambda: adapter.vehicles[("ghost", 0)].telemetry != telemetry)
            moved_lat = fresh(gcs, "GLOBAL_POSITION_INT", system=1).lat
            assert abs(moved_lat - (position.lat + 5_000_000)) <= 1
        finally:
            for token in tokens:
                token.undeclare()
            queryable.undeclare()


def test_a_forged_signature_cannot_make_the_gcs_stream_look_replayed(router_endpoint, hosted):
    """pymavlink alone records a stream's timestamp before it checks the signature: one frame
    with a garbage signature and timestamp 2^48 - 1, claiming the GCS's (link, system, component),
    would make the GCS's later signed commands too old to be accepted."""
    hosted("signed", 1)
    with bus_and_gcs(router_endpoint, signing_key=KEY) as (_, adapter, gcs, _):
        gcs.setup_signing(KEY, sign_outgoing=True)
        receive(gcs, "HEARTBEAT", system=1)
        interval = mav.MAV_CMD_SET_MESSAGE_INTERVAL
        attitude = mav.MAVLINK_MSG_ID_ATTITUDE
        assert command(gcs, interval, attitude, 500_000).result == mav.MAV_RESULT_ACCEPTED
        forger = mav.MAVLink(None, srcSystem=255, srcComponent=190)
        forger.signing.secret_key = bytes(range(1, 33))  # not the key: a garbage signature
        forger.signing.sign_outgoing = True
        forger.signing.link_id = gcs.mav.signing.link_id
        forger.signing.timestamp = (1 << 48) - 1  # the latest a 48-bit timestamp can say
        frame = forger.command_long_encode(1, 1, interval, 0, attitude, 1e6, 0, 0, 0, 0, 0)
        rejected = adapter.rejected_signatures
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as attacker:
            vehicle_port = adapter.conn.port.getsockname()[1]
            attacker.sendto(frame.pack(forger), ("127.0.0.1", vehicle_port))
        assert wait_until(lambda: adapter.rejected_signatures == rejected + 1)
        ack = command(gcs, interval, attitude, 250_000)
        assert ack.result == mav.MAV_RESULT_ACCEPTED
        assert ack.get_signed()
        assert adapter.vehicles[("signed", 0)].intervals[attitude] == 0.25


def received(listeners: list[socket.socket], seconds: float) -> int:
    """How many datagrams ``listeners`` receive in ``seconds``."""
    count, end = 0, time.monotonic() + seconds
    while (left := end - time.monotonic()) > 0:
        ready, _, _ = select.select(listeners, [], [], left)
        for listener in ready:
            listener.recv(65535)
            count += 1
    return count


def test_udpin_streams_only_to_ground_stations_that_talk_mavlink(router_endpoint, hosted):
    """In ``udpin`` mode pymavlink streams to whoever sends a datagram: 20 sockets that send
    one junk byte (and one an HTTP request) get nothing here; a GCS's HEARTBEAT gets the
    stream, which stops :data:`SUBSCRIPTION_S` after it falls silent."""
    hosted("listen", 1)
    with (
        bus_and_gcs(router_endpoint, "udpin") as (_, adapter, gcs, port),
        contextlib.ExitStack() as stack,
    ):
        assert wait_until(lambda: ("listen", 0) in adapter.vehicles)
        strangers = [
            stack.enter_context(socket.socket(socket.AF_INET, socket.SOCK_DGRAM)) for _ in range(21)
        ]
        for i, stranger in enumerate(strangers[:20]):
            stranger.sendto(bytes([0xFD if i % 2 else i]), ("127.0.0.1", port))
        strangers[20].sendto(b"GET / HTTP/1.1\r\nHost: 127.0.0.1\r\n\r\n", ("127.0.0.1", port))
        assert received(strangers, 2.5) == 0
        gcs.mav.heartbeat_send(mav.MAV_TYPE_GCS, mav.MAV_AUTOPILOT_INVALID, 0, 0, 0)
        silent_since = time.monotonic()
        receive(gcs, "HEARTBEAT", system=1)
        assert receive(gcs, "ATTITUDE", system=1) is not None
        assert received(strangers, 0.5) == 0
        time.sleep(max(0.0, silent_since + SUBSCRIPTION_S + 0.5 - time.monotonic()))
        while gcs.recv_match(blocking=False) is not None:
            pass
        assert gcs.recv_match(blocking=True, timeout=1.5) is None


def test_signed_udpin_streams_only_to_a_ground_station_that_signs(router_endpoint, hosted):
    """With a signing key an unsigned GCS HEARTBEAT is read (QGroundControl's, before a key is
    set) but subscribes nobody: whoever cannot sign gets no stream, even from a forged
    address. The same GCS with the key gets it."""
    hosted("listensigned", 1)
    with bus_and_gcs(router_endpoint, "udpin", KEY) as (_, adapter, gcs, _):
        assert wait_until(lambda: ("listensigned", 0) in adapter.vehicles)
        gcs.mav.heartbeat_send(mav.MAV_TYPE_GCS, mav.MAV_AUTOPILOT_INVALID, 0, 0, 0)
        assert gcs.recv_match(blocking=True, timeout=2.0) is None
        assert wait_until(lambda: (255, 190) in adapter.ground_stations)  # it was read
        gcs.setup_signing(KEY, sign_outgoing=True)
        gcs.mav.heartbeat_send(mav.MAV_TYPE_GCS, mav.MAV_AUTOPILOT_INVALID, 0, 0, 0)
        assert receive(gcs, "HEARTBEAT", system=1).get_signed()
