"""``skybridge mavlink`` and ``skybridge monitor`` over real UDP on loopback: a pymavlink ground
station talks to the adapter, which talks to a real-time bridge flown by the shipped policy."""

from __future__ import annotations

import contextlib
import io
import json
import math
import os
import signal
import socket
import struct
import subprocess
import sys
import threading
import time
from collections import defaultdict

import pytest
from rich.console import Console

from agent.policy import SHIPPED_C172_POLICY, load_policy
from bridge.client import Bus, RemoteEnv
from bridge.mavlink import (
    MODE_AUTOPILOT,
    MODE_MANUAL,
    MODE_PAUSED,
    STREAMS,
    mav,
    mavutil,
    read_signing_key,
)
from bridge.protocol import Keys
from bridge.session import open_session
from sim.units import M_PER_FT as FT
from skybridge.cli import main
from skybridge.fly import Autopilot
from skybridge.monitor import table
from tests.bus import serving_mavlink, start_bridge_process, stop, wait_until

KEY = bytes(range(32))


def free_udp_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as probe:
        probe.bind(("127.0.0.1", 0))
        return probe.getsockname()[1]


def ground_station(port: int):
    """A GCS as QGroundControl is one: it listens and answers the vehicle's address."""
    return mavutil.mavlink_connection(
        f"udpin:127.0.0.1:{port}", source_system=255, source_component=190, dialect="ardupilotmega"
    )


@contextlib.contextmanager
def flying(
    router_endpoint, hosted, signing_key=None, adapter=True, count=2, speed=1.0, episode_s=900.0
):
    """A real-time bridge ``mav`` (``speed`` times real time) with ``count`` aircraft, the
    first flown by the shipped policy, the MAVLink adapter sending to a fresh loopback port,
    and a ground station listening there."""
    hosted("mav", count, speed=speed, variant="hold-trimmed", episode_s=episode_s)
    with contextlib.ExitStack() as stack:
        session = open_session(connect=[router_endpoint])
        stack.callback(session.close)
        autopilot = Autopilot(session, load_policy(SHIPPED_C172_POLICY), "mav", name="ap-mav")
        stack.callback(autopilot.close)
        flight = threading.Thread(target=autopilot.fly_realtime, args=(None,))
        flight.start()
        stack.callback(flight.join, 10.0)
        stack.callback(autopilot.stop.set)
        port = free_udp_port()
        gcs = ground_station(port)
        stack.callback(gcs.close)
        vehicle = None
        if adapter:
            out = f"udpout:127.0.0.1:{port}"
            vehicle = stack.enter_context(serving_mavlink(session, out, signing_key))
        yield gcs, vehicle, autopilot, port


def receive(gcs, kind: str, timeout: float = 5.0, system: int | None = None, **fields):
    """The next message of type ``kind`` (from ``system``, if given) whose attributes equal
    ``fields``."""
    deadline = time.monotonic() + timeout
    while (left := deadline - time.monotonic()) > 0:
        msg = gcs.recv_match(type=kind, blocking=True, timeout=left)
        if msg is None or (system is not None and msg.get_srcSystem() != system):
            continue
        if all(getattr(msg, k) == v for k, v in fields.items()):
            return msg
    raise AssertionError(f"no {kind} {fields} within {timeout} s")


def rates(gcs, seconds: float) -> dict[str, float]:
    """Messages per second of each type from system 1, from the receive times of those sent
    from now on (what is already queued would arrive in a burst)."""
    while gcs.recv_match(blocking=False) is not None:
        pass
    times: dict[str, list[float]] = defaultdict(list)
    end = time.monotonic() + seconds
    while time.monotonic() < end:
        msg = gcs.recv_match(blocking=True, timeout=0.1)
        if msg is not None and msg.get_srcSystem() == 1:
            times[msg.get_type()].append(time.monotonic())
    return {kind: (len(t) - 1) / (t[-1] - t[0]) for kind, t in times.items() if len(t) > 2}


def command(gcs, cmd: int, *params: float, timeout: float = 5.0, sysid: int = 1):
    params = (*params, *[0.0] * (7 - len(params)))
    gcs.mav.command_long_send(sysid, 1, cmd, 0, *params)
    return receive(gcs, "COMMAND_ACK", timeout, command=cmd)


def test_streams_arrive_at_their_rates_and_follow_rate_requests(router_endpoint, hosted):
    with flying(router_endpoint, hosted) as (gcs, _, _, _):
        heartbeat = receive(gcs, "HEARTBEAT", custom_mode=MODE_AUTOPILOT)  # the policy flies it
        assert heartbeat.type == mav.MAV_TYPE_FIXED_WING
        assert heartbeat.autopilot == mav.MAV_AUTOPILOT_GENERIC
        assert heartbeat.base_mode & mav.MAV_MODE_FLAG_SAFETY_ARMED  # airborne
        measured = rates(gcs, 6.0)
        print("default stream rates (Hz):", {k: round(v, 2) for k, v in measured.items()})
        for msg_id, interval in STREAMS.items():
            name = mav.mavlink_map[msg_id].msgname
            assert measured[name] == pytest.approx(1.0 / interval, rel=0.2), name
        probe = RemoteEnv("c172", "mav", connect=[router_endpoint])
        try:  # the vehicle shows where the bridge says the aircraft is (it moves < 30 ft/s)
            position = receive(gcs, "GLOBAL_POSITION_INT", system=1)
            altitude = probe.telemetry(["altitude_ft"])["altitude_ft"]
        finally:
            probe.close()
        assert position.alt / 1000 / FT == pytest.approx(altitude, abs=30.0)
        assert position.lat / 1e7 == pytest.approx(47.45, abs=0.1)
        # A GCS asks for other rates: ATTITUDE at 8 Hz (SET_MESSAGE_INTERVAL), VFR_HUD at 2 Hz
        # (REQUEST_DATA_STREAM EXTRA2) and no GPS_RAW_INT.
        ack = command(gcs, mav.MAV_CMD_SET_MESSAGE_INTERVAL, mav.MAVLINK_MSG_ID_ATTITUDE, 125_000)
        assert ack.result == mav.MAV_RESULT_ACCEPTED
        ack = command(gcs, mav.MAV_CMD_SET_MESSAGE_INTERVAL, mav.MAVLINK_MSG_ID_GPS_RAW_INT, -1)
        assert ack.result == mav.MAV_RESULT_ACCEPTED
        gcs.mav.request_data_stream_send(1, 1, mav.MAV_DATA_STREAM_EXTRA2, 2, 1)
        time.sleep(0.3)
        changed = rates(gcs, 4.0)
        print("requested stream rates (Hz):", {k: round(v, 2) for k, v in changed.items()})
        assert changed["ATTITUDE"] == pytest.approx(8.0, rel=0.2)
        assert changed["VFR_HUD"] == pytest.approx(2.0, rel=0.2)
        assert "GPS_RAW_INT" not in changed
        assert changed["GLOBAL_POSITION_INT"] == pytest.approx(5.0, rel=0.2)  # untouched


def test_answers_the_qgroundcontrol_connect_sequence(router_endpoint, hosted):
    with flying(router_endpoint, hosted) as (gcs, vehicle, autopilot, _):
        receive(gcs, "HEARTBEAT", custom_mode=MODE_AUTOPILOT)
        gcs.mav.heartbeat_send(mav.MAV_TYPE_GCS, mav.MAV_AUTOPILOT_INVALID, 0, 0, 0)
        ack = command(gcs, mav.MAV_CMD_REQUEST_MESSAGE, mav.MAVLINK_MSG_ID_AUTOPILOT_VERSION)
        assert ack.result == mav.MAV_RESULT_ACCEPTED
        version = receive(gcs, "AUTOPILOT_VERSION")
        assert version.capabilities & mav.MAV_PROTOCOL_CAPABILITY_MAVLINK2
        assert (
            bytes(version.flight_custom_version).rstrip(b"\0") == autopilot.policy.name.encode()[:8]
        )
        gcs.mav.param_request_list_send(1, 1)
        params = {}
        while len(params) < 4:
            value = receive(gcs, "PARAM_VALUE")
            params[value.param_id] = value.param_value
            assert value.param_count == 4
        assert params["TGT_ALT_FT"] == pytest.approx(6000.0)
        assert params["TGT_HDG_DEG"] == pytest.approx(164.0)
        assert params["AP_ENGAGED"] == 1.0
        gcs.mav.mission_request_list_send(1, 1)
        assert receive(gcs, "MISSION_COUNT").count == 1  # no mission: only home, item 0
        gcs.mav.mission_request_int_send(1, 1, 0)
        home = receive(gcs, "MISSION_ITEM_INT", seq=0)
        assert home.z == pytest.approx(0.0, abs=1.0)  # on the ground (sea level), not aloft
        receive(gcs, "HOME_POSITION", altitude=round(home.z * 1000))
        position = receive(gcs, "GLOBAL_POSITION_INT", system=1)
        assert position.relative_alt / 1000 / FT == pytest.approx(6000.0, abs=300.0)
        # MAVLink FTP (MAVProxy fetches parameters so first): a NAK at once, no files.
        open_file_ro = struct.pack("<HBBBBBBI", 7, 0, 4, 0, 0, 0, 0, 0) + b"@PARAM/param.pck"
        gcs.mav.file_transfer_protocol_send(0, 1, 1, list(open_file_ro.ljust(251, b"\0")))
        seq, _, opcode, size, req_opcode = struct.unpack_from(
            "<HBBBB", bytes(receive(gcs, "FILE_TRANSFER_PROTOCOL").payload)
        )
        assert (seq, opcode, size, req_opcode) == (8, 129, 1, 4)
        ack = command(gcs, mav.MAV_CMD_NAV_TAKEOFF)
        assert ack.result == mav.MAV_RESULT_DENIED
        assert "take-off" in receive(gcs, "STATUSTEXT").text
        ack = command(gcs, mav.MAV_CMD_DO_SET_SERVO, 1, 1500)
        assert ack.result == mav.MAV_RESULT_UNSUPPORTED
        ack = command(gcs, mav.MAV_CMD_SET_MESSAGE_INTERVAL, math.nan, 1e5)  # a NaN message id
        assert ack.result == mav.MAV_RESULT_DENIED
        ack = command(gcs, mav.MAV_CMD_SET_MESSAGE_INTERVAL, mav.MAVLINK_MSG_ID_ATTITUDE, 10)
        assert ack.result == mav.MAV_RESULT_DENIED  # 100 kHz: faster than streams go
        # Out of the envelope, or not a target the policy flies: denied, with the reason.
        ack = command(gcs, mav.MAV_CMD_DO_CHANGE_ALTITUDE, 30_000 * FT, mav.MAV_FRAME_GLOBAL)
        assert ack.result == mav.MAV_RESULT_DENIED
        assert "outside" in receive(gcs, "STATUSTEXT").text
        ack = command(gcs, mav.MAV_CMD_DO_CHANGE_SPEED, 0, 50.0, -1)
        assert ack.result == mav.MAV_RESULT_DENIED
        assert "airspeed" in receive(gcs, "STATUSTEXT").text
        # A parameter write and the yaw of a reposition change the autopilot's target.
        gcs.mav.param_set_send(1, 1, b"TGT_HDG_DEG", 170.0, mav.MAV_PARAM_TYPE_REAL32)
        receive(gcs, "PARAM_VALUE", param_id="TGT_HDG_DEG")
        probe = RemoteEnv("c172", "mav", connect=[router_endpoint])
        try:
            assert wait_until(lambda: probe.telemetry()["target_heading_deg"] == 170.0)
            nan = math.nan
            ack = command(gcs, mav.MAV_CMD_DO_REPOSITION, -1, 0, 0, 175.0, nan, nan, nan)
            assert ack.result == mav.MAV_RESULT_ACCEPTED
            assert wait_until(lambda: probe.telemetry()["target_heading_deg"] == 175.0)
            ack = command(gcs, mav.MAV_CMD_DO_REPOSITION, -1, 0, 0, nan, 47.0, nan, 2000.0)
            assert ack.result == mav.MAV_RESULT_DENIED  # a latitude without a longitude
            assert "both" in receive(gcs, "STATUSTEXT").text
        finally:
            probe.close()
        # The second aircraft is vehicle 2; no autopilot flies it.
        receive(gcs, "HEARTBEAT", custom_mode=MODE_MANUAL)
        ack = command(gcs, mav.MAV_CMD_DO_CHANGE_ALTITUDE, 5900 * FT, 0, sysid=2)
        assert ack.result == mav.MAV_RESULT_DENIED
        assert ack.get_srcSystem() == 2
        assert "no autopilot" in receive(gcs, "STATUSTEXT").text
        # DO_SET_MODE PAUSED pauses the aircraft on its bridge; AUTOPILOT releases it.
        flag = mav.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
        ack = command(gcs, mav.MAV_CMD_DO_SET_MODE, flag, MODE_PAUSED)
        assert ack.result == mav.MAV_RESULT_ACCEPTED
        receive(gcs, "HEARTBEAT", custom_mode=MODE_PAUSED)
        ack = command(gcs, mav.MAV_CMD_DO_SET_MODE, flag, MODE_AUTOPILOT)
        assert ack.result == mav.MAV_RESULT_ACCEPTED
        receive(gcs, "HEARTBEAT", custom_mode=MODE_AUTOPILOT)
        assert vehicle.counts["denied"] == 7
        assert vehicle.counts["unsupported"] == 1


def test_a_vehicle_whose_bridge_did_not_answer_gets_its_telemetry_later(router_endpoint):
    """The adapter's ``get`` for an aircraft that appears while its bridge cannot answer (a
    bridge process frozen with SIGSTOP for longer than the query's timeout) is asked again:
    once the bridge runs, the idle lockstep aircraft, which publishes no ``State``, has its
    telemetry and answers the request for AUTOPILOT_VERSION."""
    bridge = start_bridge_process(router_endpoint, "frozen", 1, "--sim", "c172:hold")
    with contextlib.ExitStack() as stack:
        stack.callback(stop, bridge)
        stack.callback(os.kill, bridge.pid, signal.SIGCONT)
        session = open_session(connect=[router_endpoint])
        stack.callback(session.close)
        bus = Bus("c172", session=session)
        stack.callback(bus.close)
        assert wait_until(lambda: "frozen" in bus.alive(), timeout=30)  # serving queries
        os.kill(bridge.pid, signal.SIGSTOP)
        port = free_udp_port()
        gcs = ground_station(port)
        stack.callback(gcs.close)
        adapter = stack.enter_context(serving_mavlink(session, f"udpout:127.0.0.1:{port}"))
        assert wait_until(lambda: ("frozen", 0) in adapter.vehicles, timeout=10)
        vehicle = adapter.vehicles[("frozen", 0)]
        # the first get went unanswered: no telemetry, and the next get is scheduled
        assert wait_until(lambda: vehicle.fetch_due > 0, timeout=10)
        assert vehicle.telemetry == {}
        os.kill(bridge.pid, signal.SIGCONT)
        assert wait_until(lambda: vehicle.telemetry, timeout=10)
        receive(gcs, "HEARTBEAT")  # the ground station learns where the vehicle is
        ack = command(gcs, mav.MAV_CMD_REQUEST_MESSAGE, mav.MAVLINK_MSG_ID_AUTOPILOT_VERSION)
        assert ack.result == mav.MAV_RESULT_ACCEPTED
        receive(gcs, "AUTOPILOT_VERSION")


def test_do_change_altitude_is_acknowledged_and_flown(router_endpoint, hosted):
    """The shipped policy flies the aircraft in real time (speed 1); DO_CHANGE_ALTITUDE
    commands 150 ft higher."""
    with flying(router_endpoint, hosted) as (gcs, _, _, _):
        receive(gcs, "HEARTBEAT", custom_mode=MODE_AUTOPILOT)
        ack = command(gcs, mav.MAV_CMD_DO_CHANGE_ALTITUDE, 6150 * FT, mav.MAV_FRAME_GLOBAL)
        assert ack.result == mav.MAV_RESULT_ACCEPTED
        started = time.monotonic()
        altitude = math.nan
        while time.monotonic() - started < 60.0:
            altitude = receive(gcs, "GLOBAL_POSITION_INT", system=1).alt / 1000 / FT
            if abs(altitude - 6150.0) < 10.0:
                break
        print(f"reached {altitude:.0f} ft after {time.monotonic() - started:.1f} s")
        assert abs(altitude - 6150.0) < 10.0  # in the altitude band
        probe = RemoteEnv("c172", "mav", connect=[router_endpoint])
        try:  # the bridge reports what MAVLink showed
            record = probe.telemetry(["altitude_ft", "target_altitude_ft"])
        finally:
            probe.close()
        assert record["target_altitude_ft"] == pytest.approx(6150.0, abs=0.01)
        assert abs(record["altitude_ft"] - 6150.0) < 20.0


def test_signing_rejects_unsigned_and_wrongly_signed_commands(router_endpoint, hosted):
    with flying(router_endpoint, hosted, signing_key=KEY) as (gcs, vehicle, _, _):
        heartbeat = receive(gcs, "HEARTBEAT")
        assert heartbeat._header.incompat_flags & mav.MAVLINK_IFLAG_SIGNED  # telemetry signed
        gcs.mav.command_long_send(
            1, 1, mav.MAV_CMD_DO_CHANGE_ALTITUDE, 0, 5900 * FT, 0, 0, 0, 0, 0, 0
        )
        with pytest.raises(AssertionError):
            receive(gcs, "COMMAND_ACK", timeout=1.5)
        assert vehicle.rejected_signatures == 1
        gcs.setup_signing(bytes(32), sign_outgoing=True)  # the wrong key
        gcs.mav.command_long_send(
            1, 1, mav.MAV_CMD_DO_CHANGE_ALTITUDE, 0, 5900 * FT, 0, 0, 0, 0, 0, 0
        )
        with pytest.raises(AssertionError):
            receive(gcs, "COMMAND_ACK", timeout=1.5)
        assert vehicle.rejected_signatures == 2
        assert vehicle.counts["commands"] == 0
        gcs.setup_signing(KEY, sign_outgoing=True)
        ack = command(gcs, mav.MAV_CMD_DO_CHANGE_ALTITUDE, 5900 * FT, mav.MAV_FRAME_GLOBAL)
        assert ack.result == mav.MAV_RESULT_ACCEPTED
        assert ack.get_signed()


def skybridge(*args: str) -> list[str]:
    return [sys.executable, "-m", "skybridge", *args]


def test_malformed_state_publications_are_counted_and_change_nothing(router_endpoint, hosted):
    """Garbage and a ``States`` with an unknown field on the bridge's ``state`` key: the
    adapter and the autopilot count and drop each, and go on with the valid ones."""
    with flying(router_endpoint, hosted) as (gcs, vehicle, autopilot, _):
        receive(gcs, "HEARTBEAT")
        assert wait_until(lambda: len(vehicle.vehicles) == 2 and autopilot.step > 0)
        bad, step = vehicle.counts["bad"], autopilot.step
        session = open_session(connect=[router_endpoint])
        try:
            publisher = session.declare_publisher(Keys("c172", "mav").verb("state"))
            assert wait_until(lambda: publisher.matching_status.matching)
            time.sleep(0.3)  # both subscriptions have reached this session
            publisher.put(b"\x00 not json")
            publisher.put(b'{"bridge": "mav", "stamp_ns": 1, "states": [], "extra": 1}')
            assert wait_until(lambda: vehicle.counts["bad"] == bad + 2)
            assert wait_until(lambda: autopilot.rejected_states == 2)
        finally:
            session.close()
        assert wait_until(lambda: autopilot.step > step + 5)  # still flying on valid States
        assert receive(gcs, "ATTITUDE", system=1) is not None


def test_monitor_once_json_reports_the_vehicle(router_endpoint, hosted):
    with flying(router_endpoint, hosted, adapter=False) as (gcs, _, _, port):
        gcs.close()  # the monitor listens on this port instead
        adapter = subprocess.Popen(
            skybridge("mavlink", "--out", f"udpout:127.0.0.1:{port}", "--connect", router_endpoint),
            stdout=subprocess.DEVNULL,
            stderr=subprocess.PIPE,
        )
        try:
            listen = f"udpin:127.0.0.1:{port}"
            monitor = subprocess.run(
                skybridge("monitor", "--connect", listen, "--once", "--json", "--timeout", "30"),
                capture_output=True,
                text=True,
                timeout=60,
            )
        finally:
            adapter.terminate()
            _, adapter_err = adapter.communicate(timeout=10)
        assert monitor.returncode == 0, monitor.stderr
        assert adapter.returncode == 0, adapter_err
        records = json.loads(monitor.stdout)["vehicles"]
        vehicle, idle = records
        assert (vehicle["sysid"], idle["sysid"]) == (1, 2)  # instances 0 and 1
        assert idle["mode"] == "manual"
        assert idle["autopilot_engaged"] is False
        assert vehicle["mode"] == "autopilot"
        assert vehicle["armed"] is True
        # Near the target: the policy trades the trimmed start's excess speed for ~120 ft first.
        assert vehicle["altitude_ft"] == pytest.approx(6000.0, abs=150.0)
        assert vehicle["target_altitude_ft"] == pytest.approx(6000.0)
        assert vehicle["target_heading_deg"] == pytest.approx(164.0)
        assert 50.0 < vehicle["airspeed_kts"] < 150.0
        assert vehicle["mission"] == {"current": 0, "items": 0, "distance_m": 0, "crosstrack_m": 0}
        assert vehicle["link"]["heartbeats"] >= 1
        assert 0.0 <= vehicle["link"]["loss_pct"] <= 5.0
        screen = Console(file=io.StringIO(), width=200)
        screen.print(table(records))  # the live view's table, from the same records
        rows = [line for line in screen.file.getvalue().splitlines() if "autopilot" in line]
        assert len(rows) == 1
        assert f"{vehicle['altitude_ft']:.0f}" in rows[0]
        assert "manual" in screen.file.getvalue()


@pytest.mark.parametrize(
    "args",
    [
        ["mavlink", "--signing-key", "/nonexistent/key"],
        ["mavlink", "--out", "nosuchkind:1"],
        ["mavlink", "--out", "flight.tlog"],  # pymavlink would read it as a log
        ["monitor", "--connect", "nosuchkind:1", "--once"],
        ["monitor", "--once", "--timeout", "-1"],
    ],
)
def test_commands_reject_bad_input_with_a_clear_error(args, capsys):
    assert main(args) == 2
    err = capsys.readouterr().err
    assert "error:" in err
    assert "Traceback" not in err


def test_signing_key_file_is_32_bytes_or_64_hex_digits(tmp_path):
    (tmp_path / "raw").write_bytes(KEY)
    (tmp_path / "hex").write_text(KEY.hex() + "\n")
    (tmp_path / "short").write_text("abcd")
    assert read_signing_key(tmp_path / "raw") == KEY
    assert read_signing_key(tmp_path / "hex") == KEY
    with pytest.raises(ValueError, match="32 bytes"):
        read_signing_key(tmp_path / "short")
