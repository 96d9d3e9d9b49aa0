"""``skybridge xpc`` over real UDP on loopback, against a real-time bridge.

The client below is written from the X-Plane Connect byte layouts (the plugin's v1.3 messages,
as the research notes document them), not imported from any XPC client."""

from __future__ import annotations

import contextlib
import math
import socket
import struct
import time

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from bridge.client import RemoteEnv
from bridge.protocol import Control, Keys, encode
from bridge.session import open_session
from sim.units import M_PER_FT as FT
from skybridge.cli import main
from tests.bus import matched_publisher, serving_xpc, wait_until

NO_CHANGE = -998.0


class XpcClient:
    """A minimal X-Plane Connect client: one UDP socket, replies read from it."""

    def __init__(self, port: int, timeout: float = 2.0) -> None:
        self.server = ("127.0.0.1", port)
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind(("127.0.0.1", 0))
        self.sock.settimeout(timeout)

    def close(self) -> None:
        self.sock.close()

    def send(self, data: bytes) -> None:
        self.sock.sendto(data, self.server)

    def receive(self) -> bytes:
        return self.sock.recvfrom(65535)[0]

    def pause(self, value: int) -> None:
        self.send(struct.pack("<4sxB", b"SIMU", value))

    def ctrl(self, pitch, roll, yaw, throttle, ac: int | None = 0) -> None:
        """27 bytes (26 without the aircraft byte): gear -1 and flaps -998, unchanged."""
        data = struct.pack("<4sxffffbf", b"CTRL", pitch, roll, yaw, throttle, -1, NO_CHANGE)
        self.send(data if ac is None else data + struct.pack("<B", ac))

    def getc(self, ac: int = 0) -> tuple:
        self.send(struct.pack("<4sxB", b"GETC", ac))
        reply = self.receive()
        assert len(reply) == 31
        return struct.unpack("<4sxffffbfBf", reply)[1:]

    def posi(self, lat, lon, alt_m, pitch, roll, heading, ac: int = 0, legacy=False) -> None:
        layout = "<4sxBfffffff" if legacy else "<4sxBdddffff"
        self.send(struct.pack(layout, b"POSI", ac, lat, lon, alt_m, pitch, roll, heading, -1.0))

    def getp(self, ac: int = 0) -> tuple:
        self.send(struct.pack("<4sxB", b"GETP", ac))
        reply = self.receive()
        layout = {34: "<4sxBfffffff", 46: "<4sxBdddffff"}[len(reply)]
        header, _gear_handle, *values = struct.unpack(layout, reply)
        assert header == b"POSI"
        return tuple(values)  # lat, lon, alt m, pitch, roll, heading, gear

    def dref(self, name: str, values: list[float]) -> None:
        self.drefs({name: values})

    def drefs(self, writes: dict[str, list[float]]) -> None:
        """One DREF datagram writing every dataref of ``writes``, in order."""
        body = bytearray(b"DREF\0")
        for name, values in writes.items():
            body += struct.pack(f"<B{len(name)}s", len(name), name.encode())
            body += struct.pack(f"<B{len(values)}f", len(values), *values)
        self.send(bytes(body))

    def getd(self, names: list[str]) -> list[tuple[float, ...]]:
        data = bytearray(struct.pack("<4sxB", b"GETD", len(names)))
        for name in names:
            data += struct.pack(f"<B{len(name)}s", len(name), name.encode())
        self.send(bytes(data))
        reply = self.receive()
        assert reply[:4] == b"RESP"
        rows, offset = [], 6
        for _ in range(reply[5]):
            count = reply[offset]
            rows.append(struct.unpack_from(f"<{count}f", reply, offset + 1))
            offset += 1 + 4 * count
        assert offset == len(reply)
        return rows

    def text(self, message: str) -> None:
        encoded = message.encode()
        self.send(struct.pack(f"<4sxiiB{len(encoded)}s", b"TEXT", -1, -1, len(encoded), encoded))


@contextlib.contextmanager
def serving(router_endpoint, hosted, getp_size: int = 34):
    """Two real-time aircraft on bridge ``xpc``, the adapter on a free port, a client, and a
    probe that reads the bridge's own telemetry."""
    hosted("xpc", 2, speed=2.0, variant="hold-trimmed", episode_s=900.0)
    with contextlib.ExitStack() as stack:
        session = open_session(connect=[router_endpoint])
        stack.callback(session.close)
        server, thread = stack.enter_context(serving_xpc(session, "xpc", getp_size=getp_size))
        client = XpcClient(server.address[1])
        stack.callback(client.close)
        probes = [RemoteEnv("c172", "xpc", i, connect=[router_endpoint]) for i in (0, 1)]
        for probe in probes:
            stack.callback(probe.close)
        assert wait_until(lambda: probes[1].telemetry(["time_s"])["time_s"] > 0.5)
        yield server, client, probes, thread


@contextlib.contextmanager
def xpc_on(router_endpoint, hosted, name: str, seed: int | None = None, **bridge):
    """One aircraft on bridge ``name`` (lockstep unless ``bridge`` gives a speed), the adapter
    and a client: the server and the client."""
    hosted(name, 1, **bridge)
    with contextlib.ExitStack() as stack:
        session = open_session(connect=[router_endpoint])
        stack.callback(session.close)
        server, _ = stack.enter_context(serving_xpc(session, name, seed=seed))
        client = XpcClient(server.address[1])
        stack.callback(client.close)
        yield server, client


def test_reads_positions_controls_and_datarefs(router_endpoint, hosted):
    with serving(router_endpoint, hosted) as (server, client, (probe, _), _):
        lat, lon, alt_m, pitch, roll, heading, gear = client.getp(0)
        record = probe.telemetry()
        assert lat == pytest.approx(record["latitude_deg"], abs=0.01)
        assert lon == pytest.approx(record["longitude_deg"], abs=0.01)
        assert alt_m == pytest.approx(record["altitude_ft"] * FT, abs=15.0)
        assert heading == pytest.approx(record["heading_true_deg"], abs=5.0)
        assert pitch == pytest.approx(record["pitch_deg"], abs=5.0)
        assert roll == pytest.approx(record["roll_deg"], abs=5.0)
        assert gear == 1.0
        rates = ["P", "Q", "R", "Prad", "Qrad", "Rrad", "hpath", "vpath"]
        p, q, r, p_rad, q_rad, r_rad, hpath, vpath = client.getd(
            [f"sim/flightmodel/position/{name}" for name in rates]
        )
        record = probe.telemetry()  # a real-time bridge at 2x: the reads are one tick apart
        assert [p_rad[0], q_rad[0], r_rad[0]] == pytest.approx(
            [math.radians(d[0]) for d in (p, q, r)], abs=1e-6
        )
        track = math.degrees(math.atan2(record["velocity_east_fps"], record["velocity_north_fps"]))
        assert hpath[0] == pytest.approx(track % 360.0, abs=3.0)  # heading 164: southbound
        climb = -record["velocity_down_fps"] / record["groundspeed_kts"] / 1.6878
        assert vpath[0] == pytest.approx(math.degrees(math.atan(climb)), abs=1.0)
        names = [
            "sim/flightmodel/position/elevation",
            "sim/flightmodel/position/local_vz",
            "sim/flightmodel/position/P",
            "sim/flightmodel/engine/ENGN_running",
            "sim/flightmodel2/gear/on_ground",
            "sim/cockpit2/radios/indicators/gps_dme_distance_nm",  # no flight plan: 0
            "sim/not/a/dataref",  # unknown
        ]
        elevation, local_vz, p, running, on_ground, dme, test = client.getd(names)
        record = probe.telemetry()
        assert elevation[0] == pytest.approx(record["altitude_ft"] * FT, abs=15.0)
        assert local_vz[0] == pytest.approx(-record["velocity_north_fps"] * FT, abs=5.0)
        assert local_vz[0] > 10.0  # flying 164 deg: southwards, X-Plane's +z
        assert len(p) == 1
        assert running == (1.0, *[0.0] * 7)
        assert on_ground == (0.0, 0.0, 0.0)
        assert dme == (0.0,)
        assert test == ()  # unknown: an empty row, as the plugin answers
        assert client.getc(0) == (0.0, 0.0, 0.0, 0.5, 1, 0.0, 0, 0.0)  # the neutral controls
        assert server.counts["malformed"] == 0


def test_getp_answers_46_bytes_on_request(router_endpoint, hosted):
    with serving(router_endpoint, hosted, getp_size=46) as (_, client, (probe, _), _):
        client.send(struct.pack("<4sxB", b"GETP", 0))
        reply = client.receive()
        assert len(reply) == 46
        lat = struct.unpack_from("<d", reply, 6)[0]
        assert lat == pytest.approx(probe.telemetry(["latitude_deg"])["latitude_deg"], abs=0.01)


def advancing(probe: RemoteEnv) -> bool:
    """Whether the bridge moves this aircraft: its clock runs over 0.3 s of wall time."""
    before = probe.telemetry(["time_s"])["time_s"]
    time.sleep(0.3)
    return probe.telemetry(["time_s"])["time_s"] > before


def test_pauses_controls_and_places_the_aircraft(router_endpoint, hosted):
    with serving(router_endpoint, hosted) as (server, client, (first, second), _):
        client.pause(1)  # pause all
        assert wait_until(lambda: not advancing(first) and not advancing(second), timeout=5)
        client.pause(201)  # resume aircraft 1
        assert wait_until(lambda: advancing(second), timeout=5)
        assert not advancing(first)
        client.pause(2)  # toggle all: 0 runs, 1 stops
        assert wait_until(lambda: advancing(first) and not advancing(second), timeout=5)
        client.pause(0)
        assert wait_until(lambda: advancing(second), timeout=5)

        # Full right roll and full throttle, pitch and yaw unchanged: the bridge's aircraft
        # rolls right (CTRL order: pitch, roll, yaw, throttle).
        client.ctrl(NO_CHANGE, 1.0, NO_CHANGE, 1.0)
        assert wait_until(lambda: first.telemetry(["roll_deg"])["roll_deg"] > 30.0, timeout=10)
        assert client.getc(0)[:4] == (0.0, 1.0, 0.0, 1.0)
        assert second.telemetry(["roll_deg"])["roll_deg"] < 10.0  # aircraft 1 untouched
        client.ctrl(NO_CHANGE, -1.0, NO_CHANGE, NO_CHANGE, ac=None)  # legacy 26 bytes
        assert wait_until(lambda: first.telemetry(["roll_deg"])["roll_deg"] < 0.0, timeout=10)
        assert client.getc(0)[:4] == (0.0, -1.0, 0.0, 1.0)

        # POSI (46 bytes, doubles) places aircraft 1; the legacy 34-byte form moves only what
        # it gives (-998 keeps).
        client.posi(47.6, -122.2, 2000.0, 0.0, 0.0, 90.0, ac=1)
        assert wait_until(
            lambda: abs(second.telemetry(["altitude_ft"])["altitude_ft"] - 2000.0 / FT) < 50.0
        )
        record = second.telemetry()
        assert record["latitude_deg"] == pytest.approx(47.6, abs=0.01)
        assert record["longitude_deg"] == pytest.approx(-122.2, abs=0.01)
        assert record["heading_true_deg"] == pytest.approx(90.0, abs=10.0)
        lat, lon, alt_m, *_ = client.getp(1)
        assert (lat, lon) == (pytest.approx(47.6, abs=0.01), pytest.approx(-122.2, abs=0.01))
        assert alt_m == pytest.approx(second.telemetry()["altitude_ft"] * FT, abs=15.0)
        client.posi(NO_CHANGE, NO_CHANGE, 1800.0, *[NO_CHANGE] * 3, ac=1, legacy=True)
        assert wait_until(
            lambda: abs(second.telemetry(["altitude_ft"])["altitude_ft"] - 1800.0 / FT) < 50.0
        )
        assert second.telemetry(["latitude_deg"])["latitude_deg"] == pytest.approx(47.6, abs=0.02)

        # DREF writes the pause of each aircraft; GETD reads it back.
        client.dref("sim/operation/override/override_planepath", [1.0, 0.0])
        assert wait_until(lambda: not advancing(first), timeout=5)
        assert client.getd(["sim/operation/override/override_planepath"])[0][:2] == (1.0, 0.0)
        client.dref("sim/flightmodel/engine/ENGN_thro_override", [1.0])  # not on the bus
        client.text("hello from XPC")
        assert wait_until(lambda: server.last_text == "hello from XPC")
        assert server.counts["ignored_drefs"] == 1
        client.posi(95.0, 0.0, 1000.0, 0.0, 0.0, 0.0, ac=1)  # latitude out of range: refused
        client.posi(47.0, -122.0, 1000.0, 0.0, 0.0, 0.0, ac=20)  # past the plugin's slots
        assert wait_until(lambda: server.counts["rejected"] == 2)
        assert server.counts["malformed"] == 0


def test_posi_sentinels_keep_their_values_before_any_conversion(router_endpoint, hosted):
    """-998 means "unchanged" for every POSI value, the heading too (-998 % 360 is 82 deg),
    so an all -998 POSI moves nothing (a lockstep aircraft: its state only changes if set)."""
    with contextlib.ExitStack() as stack:
        server, client = stack.enter_context(xpc_on(router_endpoint, hosted, "xpc-lockstep"))
        probe = RemoteEnv("c172", "xpc-lockstep", 0, connect=[router_endpoint])
        stack.callback(probe.close)
        probe.reset(seed=4)
        before = probe.telemetry()

        client.posi(*[NO_CHANGE] * 6)
        client.getp()  # answered after the POSI: datagrams are handled in order
        assert probe.telemetry() == before
        client.posi(NO_CHANGE, NO_CHANGE, 2000.0, NO_CHANGE, NO_CHANGE, NO_CHANGE, legacy=True)
        client.getp()
        after = probe.telemetry()
        assert after["altitude_ft"] == pytest.approx(2000.0 / FT, abs=1.0)
        assert after["heading_true_deg"] == pytest.approx(before["heading_true_deg"], abs=0.5)
        assert after["latitude_deg"] == pytest.approx(before["latitude_deg"], abs=1e-6)
        assert server.counts["malformed"] == server.counts["rejected"] == 0


def test_an_unhosted_aircraft_is_an_empty_slot_that_reads_back_what_was_written(
    router_endpoint, hosted
):
    """Aircraft 2-19 of a two-aircraft bridge answer as X-Plane's unused multiplayer slots:
    zeros, then exactly what POSI and CTRL wrote (-998 keeps), flying none of it."""
    with serving(router_endpoint, hosted) as (server, client, (first, second), _):
        assert client.getp(5) == (0.0,) * 7
        assert client.getc(5) == (0.0, 0.0, 0.0, 0.0, 0, 0.0, 5, 0.0)
        before = [probe.telemetry(["latitude_deg", "roll_deg"]) for probe in (first, second)]
        client.posi(47.25, -122.5, 2500.0, 1.5, -2.25, 200.0, ac=5)
        client.posi(NO_CHANGE, NO_CHANGE, 2400.0, *[NO_CHANGE] * 3, ac=5, legacy=True)
        assert client.getp(5)[:6] == (47.25, -122.5, 2400.0, 1.5, -2.25, 200.0)
        client.ctrl(0.25, NO_CHANGE, -0.5, 0.75, ac=5)
        assert client.getc(5)[:4] == (0.25, 0.0, -0.5, 0.75)
        client.pause(105)  # accepted, and nothing to pause
        assert client.getc(19)[6] == 19  # the last slot
        after = [probe.telemetry(["latitude_deg", "roll_deg"]) for probe in (first, second)]
        for old, new in zip(before, after, strict=True):
            assert new["latitude_deg"] == pytest.approx(old["latitude_deg"], abs=0.01)
            assert abs(new["roll_deg"]) < 10.0  # neither hosted aircraft took the controls
        assert client.getc(0)[:4] == (0.0, 0.0, 0.0, 0.5)
        assert server.counts["rejected"] == server.counts["malformed"] == 0


def test_what_a_client_writes_reads_back_at_once_on_a_real_time_bridge(router_endpoint, hosted):
    """As NASA's Tests.py checks X-Plane: a paused POSI reads back as written (GETP and the
    position datarefs), and a CTRL's throttle reads back before the bridge's next tick."""
    elevation, theta, throttle = (
        "sim/flightmodel/position/elevation",
        "sim/flightmodel/position/theta",
        "sim/flightmodel/engine/ENGN_thro",
    )
    with serving(router_endpoint, hosted) as (_, client, (probe, _), _):
        client.pause(100)
        client.posi(37.524, -122.06899, 2500.0, 5.0, 7.0, 11.0)
        lat, lon, alt_m, pitch, roll, heading, _ = client.getp(0)
        assert (lat, lon) == (pytest.approx(37.524, abs=1e-5), pytest.approx(-122.06899, abs=1e-5))
        assert (alt_m, pitch, roll, heading) == pytest.approx((2500.0, 5.0, 7.0, 11.0), abs=1e-4)
        assert client.getd([elevation, theta]) == [(2500.0,), (5.0,)]
        assert probe.telemetry(["altitude_ft"])["altitude_ft"] * FT == pytest.approx(2500.0)
        client.pause(200)
        client.ctrl(NO_CHANGE, NO_CHANGE, NO_CHANGE, 0.875)
        assert client.getd([throttle])[0][0] == 0.875
        assert wait_until(lambda: probe.telemetry(["throttle"])["throttle"] == 0.875)
        assert client.getd([throttle])[0][0] == 0.875  # then as the bridge flies it


def test_reads_show_the_controls_flying_the_aircraft_whoever_sent_them(router_endpoint, hosted):
    """An autopilot on the bus (a Control, as `skybridge agent fly` sends) takes over from an
    XPC client: getCTRL and the yoke and throttle datarefs show its controls once they fly."""
    controls = [
        "sim/joystick/yoke_pitch_ratio",
        "sim/joystick/yoke_roll_ratio",
        "sim/joystick/yoke_heading_ratio",
        "sim/flightmodel/engine/ENGN_thro",
    ]
    with serving(router_endpoint, hosted) as (server, client, _, _):
        client.ctrl(0.5, 0.25, -0.25, 0.875)
        assert client.getc(0)[:4] == (0.5, 0.25, -0.25, 0.875)
        session = open_session(connect=[router_endpoint])
        try:
            autopilot = matched_publisher(session, Keys("c172", "xpc").instance_verb(0, "ctrl"))
            # aileron, elevator (+ pulls), rudder (+ yaws right), throttle (-1..1)
            autopilot.put(encode(Control(action=[-0.5, 0.25, 0.125, 0.0])))
            assert wait_until(lambda: client.getc(0)[:4] == (0.25, -0.5, 0.125, 0.5))
        finally:
            session.close()
        assert [row[0] for row in client.getd(controls)] == [0.25, -0.5, 0.125, 0.5]
        client.ctrl(NO_CHANGE, 0.75, NO_CHANGE, NO_CHANGE)  # -998 keeps what flies
        assert client.getc(0)[:4] == (0.25, 0.75, 0.125, 0.5)
        assert server.counts["rejected"] == server.counts["malformed"] == 0


def test_position_and_attitude_datarefs_place_the_aircraft_as_x_plane_does(router_endpoint, hosted):
    """A gym that resets by sendDREFs: one datagram of X-Plane's local position (x east, y up,
    z south, around lat_ref / lon_ref) and attitude places the aircraft once, and they read
    back as written; a pose the bridge refuses is refused with the datagram's other writes."""
    position = "sim/flightmodel/position/"
    with xpc_on(router_endpoint, hosted, "dref-reset", seed=5) as (server, client):
        gym_step(client, (0.0, 0.0, 0.0, 0.75))
        references = client.getd([position + "lat_ref", position + "lon_ref"])
        lat_ref, lon_ref = (row[0] for row in references)
        assert (lat_ref, lon_ref) == (47.5, -122.5)  # the centre of the start's 1 deg tile
        writes = {
            position + "local_x": [-1500.0],
            position + "local_y": [1900.0],
            position + "local_z": [2500.0],
            position + "psi": [200.0],
            position + "theta": [2.5],
            position + "phi": [-4.0],
        }
        client.drefs(writes)
        read = client.getd(list(writes))
        assert [row[0] for row in read] == pytest.approx(
            [-1500.0, 1900.0, 2500.0, 200.0, 2.5, -4.0], abs=0.01
        )
        lat, _, alt_m, *_ = client.getp()
        assert lat == pytest.approx(lat_ref - math.degrees(2500.0 / 6_371_008.8), abs=1e-5)
        assert alt_m == pytest.approx(1900.0, abs=0.01)
        assert server.counts["steps"] == 1  # placing is not a step
        client.drefs({position + "phi": [500.0], "sim/joystick/yoke_roll_ratio": [0.5]})
        assert wait_until(lambda: server.counts["rejected"] == 1)  # roll past 180 deg
        assert client.getd([position + "phi"])[0][0] == pytest.approx(-4.0, abs=0.01)
        assert client.getc()[1] == 0.0  # the refused datagram's yoke write: not done
        assert server.counts["malformed"] == 0


def test_velocity_and_rate_datarefs_after_a_posi_set_the_motion_as_x_plane_does(
    router_endpoint, hosted
):
    """A teleport gym's reset (QPlane's shape): sendPOSI, then one sendDREFs of the local
    velocity (m/s: x east, y up, z south), accelerations and body rates. The motion reads back
    as written and the next step flies it; the accelerations are X-Plane's own outputs."""
    position = "sim/flightmodel/position/"
    with xpc_on(router_endpoint, hosted, "motion-reset", seed=2) as (server, client):
        gym_step(client, (0.0, 0.0, 0.0, 0.75))
        client.posi(47.4, -122.3, 1800.0, 0.0, 0.0, 90.0)
        motion = {
            position + "local_vx": [45.0],  # east
            position + "local_vy": [2.0],  # climbing
            position + "local_vz": [-10.0],  # north
            **{position + f"local_a{axis}": [0.0] for axis in "xyz"},
            position + "P": [3.0],
            position + "Qrad": [math.radians(-1.5)],
            position + "R": [0.5],
        }
        client.drefs(motion)
        names = [position + n for n in ("local_vx", "local_vy", "local_vz", "P", "Q", "R")]
        assert [row[0] for row in client.getd(names)] == pytest.approx(
            [45.0, 2.0, -10.0, 3.0, -1.5, 0.5], abs=1e-4
        )
        assert client.getp()[:3] == pytest.approx((47.4, -122.3, 1800.0), abs=1e-5)  # float32
        local = [position + n for n in ("local_x", "local_y", "local_z")]
        x0, y0, z0 = (row[0] for row in client.getd(local))
        gym_step(client, (0.0, 0.0, 0.0, 0.75))  # 0.1 s of the motion just set
        x1, y1, z1 = (row[0] for row in client.getd(local))
        assert x1 - x0 == pytest.approx(4.5, abs=0.3)
        assert y1 - y0 == pytest.approx(0.2, abs=0.1)
        assert z1 - z0 == pytest.approx(-1.0, abs=0.3)
        client.drefs({position + "local_vx": [300.0]})  # 580 kt: past what the bridge places
        assert wait_until(lambda: server.counts["rejected"] == 1)
        assert server.counts["malformed"] == 0


def test_the_ground_stands_at_the_configured_terrain_elevation(router_endpoint, hosted):
    """On a bridge whose terrain is KSEA's field (433 ft), y_agl reads above it, and a POSI
    below the task's floor over it ends the flight as a crash the client sees."""
    position = "sim/flightmodel/position/"
    terrain = {"terrain_elevation_ft": 433.0}
    with xpc_on(router_endpoint, hosted, "terrain", seed=1, initial=terrain) as (_, client):
        gym_step(client, (0.0, 0.0, 0.0, 0.75))
        (elevation,), (y_agl,) = client.getd([position + "elevation", position + "y_agl"])
        assert y_agl == pytest.approx(elevation - 433.0 * FT, abs=0.5)
        client.posi(NO_CHANGE, NO_CHANGE, 433.0 * FT + 20.0, 0.0, 0.0, NO_CHANGE)  # 66 ft up
        gym_step(client, (0.0, 0.0, 0.0, 0.75))
        assert client.getd(["sim/flightmodel2/misc/has_crashed"]) == [(1.0,)]  # under 100 ft


def test_switches_and_cockpit_datarefs_read_back_what_was_written(router_endpoint, hosted):
    """Gear handle, flaps and speedbrake (CTRL, POSI, DREF) and cockpit settings (DREF) are
    held and read back as written, as X-Plane holds them; out of range, a write is refused
    whole and changes nothing."""
    gear, flaps, speedbrake = (
        "sim/cockpit/switches/gear_handle_status",
        "sim/flightmodel/controls/flaprqst",
        "sim/flightmodel/controls/sbrkrqst",
    )
    altitude, brightness = (
        "sim/cockpit/autopilot/altitude",
        "sim/cockpit2/switches/panel_brightness_ratio",
    )
    with serving(router_endpoint, hosted) as (server, client, _, _):
        assert client.getd([gear, flaps, speedbrake, altitude, brightness]) == [
            (1.0,), (0.0,), (0.0,), (0.0,), (1.0,) * 4,
        ]  # fmt: skip
        client.send(
            struct.pack("<4sxffffbfBf", b"CTRL", *[NO_CHANGE] * 4, 0, 0.5, 0, -0.5)
        )  # 31 bytes: gear up, half flaps, speedbrake -0.5
        assert client.getc(0)[4:] == (0, 0.5, 0, -0.5)
        assert client.getd([gear, flaps, speedbrake]) == [(0.0,), (0.5,), (-0.5,)]
        client.posi(*[NO_CHANGE] * 6)  # gear -1: unchanged
        assert client.getd([gear]) == [(0.0,)]
        client.dref(gear, [1.0])
        client.dref(altitude, [4000.0])
        client.dref(brightness, [0.25, 0.5])
        assert client.getd([gear, altitude, brightness]) == [
            (1.0,), (4000.0,), (0.25, 0.5, 1.0, 1.0),
        ]  # fmt: skip
        client.dref(gear, [3.0])  # the gear handle is up (0) or down (1)
        client.send(struct.pack("<4sxffffbfB", b"CTRL", 0.5, 0.5, 0.5, 0.875, 5, 0.0, 0))
        assert wait_until(lambda: server.counts["rejected"] == 2)
        assert client.getd([gear, flaps]) == [(1.0,), (0.5,)]  # as before both
        assert client.getc(0)[:4] == (0.0, 0.0, 0.0, 0.5)  # the refused CTRL moved nothing
        assert server.counts["malformed"] == 0


def test_getd_of_no_datarefs_repeats_the_clients_last_request(router_endpoint, hosted):
    """The plugin's GETD with a count of 0 repeats that client's previous GETD; before any, it
    has nothing to answer."""
    with serving(router_endpoint, hosted) as (server, client, _, _):
        other = XpcClient(server.address[1], timeout=0.5)
        try:
            other.send(struct.pack("<4sxB", b"GETD", 0))
            with pytest.raises(TimeoutError):
                other.receive()
            assert server.counts["rejected"] == 1
            names = ["sim/flightmodel/position/elevation", "sim/time/total_running_time_sec"]
            first = client.getd(names)
            other.getd(["sim/flightmodel/engine/ENGN_running"])
            repeated = client.getd([])  # a count of 0: this client's last request
            assert [len(row) for row in repeated] == [1, 1]
            assert repeated[0][0] == pytest.approx(first[0][0], abs=15.0)
            assert repeated[1][0] >= first[1][0]  # the clock read again, not a cached reply
            assert other.getd([]) == [(1.0, *[0.0] * 7)]  # the other client's own request
        finally:
            other.close()
        assert server.counts["malformed"] == 0


def test_conn_moves_the_replies_to_another_port(router_endpoint, hosted):
    with serving(router_endpoint, hosted) as (_, client, _, _):
        other = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        try:
            other.bind(("127.0.0.1", 0))
            other.settimeout(2.0)
            client.send(struct.pack("<4sxH", b"CONN", other.getsockname()[1]))
            assert other.recvfrom(64)[0][:4] == b"CONF"
            client.send(struct.pack("<4sxB", b"GETP", 0))
            assert len(other.recvfrom(64)[0]) == 34
        finally:
            other.close()


# What GYM_XPLANE_ML's step reads after its pause (adderbyte/GYM_XPLANE_ML, envs/
# xplane_envBase.py), in its order: the state variables, then one getDREF each.
GYM_STATE = [f"sim/flightmodel/position/local_v{axis}" for axis in "xyz"]
GYM_SINGLES = [
    "sim/cockpit2/radios/indicators/gps_dme_distance_nm",
    "sim/flightmodel/position/P",
    "sim/flightmodel/position/Q",
    "sim/flightmodel/position/R",
    "sim/flightmodel/controls/hstab1_elv2def",
    "sim/flightmodel/controls/vstab2_rud1def",
    "sim/time/total_running_time_sec",
    "sim/flightmodel2/gear/on_ground",
    "sim/flightmodel/engine/ENGN_running",
]


def gym_step(client: XpcClient, action: tuple[float, float, float, float]) -> dict:
    """GYM_XPLANE_ML's step as datagrams: getCTRL, resume, sendCTRL, pause, then its reads."""
    client.getc()
    client.pause(0)
    client.ctrl(*action)
    client.pause(1)
    state = client.getd(GYM_STATE)
    posi = client.getp()
    singles = {name: client.getd([name])[0] for name in GYM_SINGLES}
    crashed = client.getd(["sim/flightmodel2/misc/has_crashed"])[0][0]
    return {"state": state, "posi": posi, "crashed": crashed, **singles}


CLOCK = "sim/time/total_running_time_sec"


def test_a_lockstep_adapter_follows_another_pilot_that_flies_the_aircraft(router_endpoint, hosted):
    """As `skybridge up` runs: an autopilot on the bus resets and steps a lockstep aircraft the
    XPC client only watches. A read before the first reset does not stick: the reads follow
    the states the bridge publishes."""
    with contextlib.ExitStack() as stack:
        server, client = stack.enter_context(xpc_on(router_endpoint, hosted, "watched"))
        pilot = RemoteEnv("c172", "watched", 0, connect=[router_endpoint])
        stack.callback(pilot.close)
        client.getp()  # before any episode: whatever the bridge holds
        pilot.reset(seed=3)
        for _ in range(20):
            pilot.step(np.array([0.0, 0.0, 0.0, 0.5], dtype=np.float32))
        flown = pilot.telemetry(["time_s", "altitude_ft"])
        assert flown["time_s"] == pytest.approx(2.0, abs=1e-6)
        assert wait_until(lambda: client.getd([CLOCK])[0][0] == pytest.approx(2.0, abs=1e-4))
        assert client.getp()[2] == pytest.approx(flown["altitude_ft"] * FT, abs=0.01)
        assert server.counts["steps"] == 0  # the adapter moved nothing


def test_a_lockstep_bridge_moves_one_agent_step_per_turn_of_the_clients_loop(
    router_endpoint, hosted
):
    """GYM_XPLANE_ML's pause-per-step loop and a free-running one (CTRL, reads) each take
    exactly one 0.1 s step per turn, however long the client takes; the same seed flies the
    same flight on a fresh bridge and adapter."""
    flights = []
    for name in ("lockstep-a", "lockstep-b"):
        with xpc_on(router_endpoint, hosted, name, seed=11) as (server, client):
            flight = [gym_step(client, (0.0625, -0.125, 0.0, 0.75)) for _ in range(10)]
            queried = server.counts["handled"] - server.counts["state_reads"]
            flight += [gym_step(client, (0.0625, -0.125, 0.0, 0.75)) for _ in range(5)]
            clocks = [step[CLOCK][0] for step in flight]
            assert clocks == pytest.approx([0.1 * k for k in range(1, 16)], abs=1e-4)
            assert server.counts["steps"] == 15
            # Once the bridge publishes to the adapter, a turn's 12 reads and its getCTRL (the
            # controls that flew) come from the state its step published: its 3 other
            # datagrams (resume, CTRL, pause) answer without reading the aircraft.
            assert server.counts["handled"] - server.counts["state_reads"] == queried + 3 * 5
            time.sleep(0.3)  # wall time moves nothing
            assert client.getd([CLOCK])[0][0] == pytest.approx(1.5, abs=1e-4)
            client.pause(0)  # free-running: one step per CTRL, taken at the next read
            for k in range(1, 4):
                client.ctrl(NO_CHANGE, 0.25, NO_CHANGE, NO_CHANGE)
                client.ctrl(NO_CHANGE, 0.375, NO_CHANGE, NO_CHANGE)  # coalesced: the latest flies
                first, second = client.getd([CLOCK])[0][0], client.getd([CLOCK])[0][0]
                assert first == second == pytest.approx(1.5 + 0.1 * k, abs=1e-4)
            assert client.getc()[:4] == (0.0625, 0.375, 0.0, 0.75)
            assert flight[-1]["posi"][4] < -1.0  # left roll held for 1.5 s: banking left
            assert server.counts["malformed"] == server.counts["rejected"] == 0
            flights.append([(step["posi"], step["state"]) for step in flight])
    assert flights[0] == flights[1]


def test_a_lockstep_crash_holds_until_a_posi_places_the_aircraft(router_endpoint, hosted):
    """Full nose-down at full throttle ends the flight in a failure: the aircraft then reads
    as X-Plane's crash (has_crashed, on the ground, engine stopped) and holds still, turn
    after turn, until a POSI places it, which starts a new flight there."""
    with xpc_on(router_endpoint, hosted, "lockstep-crash", seed=2) as (server, client):
        for _ in range(600):
            step = gym_step(client, (-1.0, 0.0, 0.0, 1.0))
            if step["crashed"]:
                break
        assert step["crashed"] == 1.0
        assert step["sim/flightmodel2/gear/on_ground"] == (1.0, 1.0, 1.0)
        assert step["sim/flightmodel/engine/ENGN_running"][0] == 0.0
        assert client.getd(["sim/flightmodel/failures/onground_any"]) == [(1.0,)]
        held = gym_step(client, (0.0, 0.0, 0.0, 0.5))
        assert held["posi"] == step["posi"]
        assert held[CLOCK] == step[CLOCK]
        steps = server.counts["steps"]

        client.posi(47.45, -122.31, 2000.0, 0.0, 0.0, 164.0)
        placed = gym_step(client, (0.0, 0.0, 0.0, 0.6))
        assert placed["crashed"] == 0.0
        assert placed["sim/flightmodel/engine/ENGN_running"][0] == 1.0
        assert placed["posi"][2] == pytest.approx(2000.0, abs=5.0)
        assert placed[CLOCK][0] == pytest.approx(0.1, abs=1e-4)  # a new flight's first step
        assert server.counts["steps"] == steps + 1
        assert server.counts["malformed"] == server.counts["rejected"] == 0


def test_a_real_time_crash_holds_still_until_a_posi_starts_a_new_flight(router_endpoint, hosted):
    """A real-time bridge no longer starts a new episode by itself after a failure: the
    aircraft holds where it crashed, reads as crashed, and a POSI places it and flies on."""
    real_time = {"speed": 4.0, "variant": "hold-trimmed", "episode_s": 900.0}
    with xpc_on(router_endpoint, hosted, "rt-crash", **real_time) as (server, client):
        crashed = "sim/flightmodel2/misc/has_crashed"
        assert wait_until(lambda: client.getd([CLOCK])[0][0] > 0.5)
        assert client.getd([crashed]) == [(0.0,)]
        client.ctrl(-1.0, 0.0, 0.0, 1.0)  # full nose-down, full throttle
        assert wait_until(lambda: client.getd([crashed]) == [(1.0,)], timeout=30)
        held = client.getd([CLOCK, "sim/flightmodel/engine/ENGN_running"])
        assert held[1][0] == 0.0
        time.sleep(0.5)  # 2 s of simulated time at 4x: nothing moves, nothing restarts
        assert client.getd([CLOCK]) == held[:1]
        client.ctrl(0.0, 0.0, 0.0, 0.75)
        client.posi(47.45, -122.31, 1800.0, 0.0, 0.0, 164.0)
        assert client.getd([crashed]) == [(0.0,)]
        assert wait_until(lambda: client.getd([CLOCK])[0][0] > 0.5)  # a new episode's clock
        assert client.getp()[2] == pytest.approx(1800.0, abs=100.0)
        assert server.counts["malformed"] == server.counts["rejected"] == 0


HEADERS = [b"CONN", b"SIMU", b"CTRL", b"GETC", b"POSI", b"GETP", b"DREF", b"GETD", b"TEXT"]
datagrams = st.one_of(
    st.binary(max_size=80),
    st.builds(lambda h, body: h + b"\0" + body, st.sampled_from(HEADERS), st.binary(max_size=60)),
    # The exact lengths of the fixed messages, with random contents.
    st.builds(
        lambda h, n, body: h + b"\0" + body[:n],
        st.sampled_from(HEADERS),
        st.sampled_from([1, 2, 21, 22, 26, 29, 41]),
        st.binary(min_size=41, max_size=41),
    ),
)


def test_random_datagrams_never_stop_the_adapter(router_endpoint, hosted):
    with serving(router_endpoint, hosted) as (server, client, _, thread):
        fuzzer = XpcClient(server.address[1])
        sent = 0

        @settings(max_examples=200, deadline=None, suppress_health_check=list(HealthCheck))
        @given(datagrams)
        def send_one(datagram: bytes) -> None:
            nonlocal sent
            fuzzer.send(datagram)
            sent += 1

        try:
            send_one()
        finally:
            fuzzer.close()
        assert wait_until(lambda: sum(server.counts[k] for k in COUNTED) >= sent, timeout=20)
        assert thread.is_alive()
        assert server.counts["malformed"] > 0
        assert server.counts["errors"] == 0  # every datagram was handled or refused cleanly
        assert len(client.getp(0)) == 7  # still answering


COUNTED = ("handled", "malformed", "rejected", "unsupported", "errors")


def test_xpc_command_rejects_bad_input(capsys):
    assert main(["xpc", "--port", "70000"]) == 2
    assert "error:" in capsys.readouterr().err
    with pytest.raises(SystemExit) as exit_info:
        main(["xpc", "--getp-size", "40"])
    assert exit_info.value.code == 2
