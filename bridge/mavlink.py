"""``skybridge mavlink``: every aircraft on the bus as a MAVLink 2 vehicle, as SITL presents one.

Each instance of every bridge (a liveliness token ``<prefix>/c172/B/i``) becomes one vehicle
with its own system id (1, 2, ... in order of appearance; component 1). Over one MAVLink
connection (``udpout:127.0.0.1:14550`` by default, where QGroundControl listens) the adapter
streams, per vehicle:

==================== ======== ==============================================================
message              default  from
==================== ======== ==============================================================
HEARTBEAT            1 Hz     fixed wing, generic autopilot; armed while airborne; custom mode
                              MANUAL (0, no autopilot), AUTOPILOT (1, a policy flies it),
                              PAUSED (2)
SYS_STATUS           1 Hz     simulated sensors, all healthy
ATTITUDE             20 Hz    the last ``State`` telemetry
GLOBAL_POSITION_INT  5 Hz
GPS_RAW_INT          5 Hz     a perfect 3D fix
VFR_HUD              4 Hz
HOME_POSITION        0.5 Hz   where the vehicle was first seen in its current episode
==================== ======== ==============================================================

The telemetry comes from the bridges' ``States`` publications (and a ``get`` query when a
vehicle appears, asked again every second until one is answered: a bridge too busy to answer
in time must not leave an idle aircraft mute); a paused or idle aircraft keeps streaming its
last state. A GCS changes the rates with ``MAV_CMD_SET_MESSAGE_INTERVAL`` or
``REQUEST_DATA_STREAM``.

QGroundControl's connect sequence is answered without timeouts: ``AUTOPILOT_VERSION``, the
parameter protocol over :data:`PARAMETERS`, the mission protocol (``MISSION_COUNT`` 0), a NAK
to every MAVLink FTP request (there are no files) and ``COMMAND_ACK UNSUPPORTED`` for what the
vehicle does not do. ``DO_SET_MODE`` to custom mode PAUSED (2) pauses the aircraft on its
bridge, to MANUAL or AUTOPILOT releases it. Target commands (``DO_CHANGE_ALTITUDE``,
``DO_REPOSITION`` altitude and yaw, ``GUIDED_CHANGE_HEADING`` / ``_ALTITUDE``, and writes of
the ``TGT_*`` parameters) become an ``AgentTarget`` put on the target key of the agent flying
that aircraft (found from its ``AgentStatus``), acknowledged ``ACCEPTED``; values outside
:class:`Envelope`, or an aircraft no autopilot flies, are ``DENIED`` with the reason in a
``STATUSTEXT``. The policy flies heading and altitude only, so speed commands
(``DO_CHANGE_SPEED``, ``GUIDED_CHANGE_SPEED``) are denied too.

With ``--signing-key FILE`` (32 bytes, or 64 hex digits) every message sent is signed, and
every received message but a GCS ``HEARTBEAT`` or ``RADIO_STATUS`` must carry a valid
signature: the others are rejected and counted (:attr:`MavlinkAdapter.rejected_signatures`).
"""

from __future__ import annotations

import argparse
import contextlib
import math
import os
import queue
import select
import struct
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import zenoh
from rich.console import Console

from bridge.cli import add_bus_arguments, open_bus_session, stop_on_signals
from bridge.client import Bus
from bridge.health import add_service_name_argument
from bridge.protocol import (
    DEFAULT_PREFIX,
    AgentKeys,
    AgentStatus,
    AgentTarget,
    Event,
    GetReply,
    GetRequest,
    Keys,
    PauseReply,
    PauseRequest,
    ProtocolError,
    ServiceKeys,
    States,
    decode,
    encode,
)
from sim.fdm import M_PER_FT, MPS_PER_KT

os.environ.setdefault("MAVLINK20", "1")  # pymavlink picks the wire version at import
from pymavlink import mavutil

DIALECT = "ardupilotmega"  # common + the GUIDED_CHANGE_* commands
mavutil.set_dialect(DIALECT)
mav = mavutil.mavlink

DEFAULT_OUT = "udpout:127.0.0.1:14550"

# HEARTBEAT custom_mode values.
MODE_MANUAL, MODE_AUTOPILOT, MODE_PAUSED = 0, 1, 2
MODE_NAMES = {MODE_MANUAL: "manual", MODE_AUTOPILOT: "autopilot", MODE_PAUSED: "paused"}

# Default stream intervals in seconds, by message id.
STREAMS: dict[int, float] = {
    mav.MAVLINK_MSG_ID_HEARTBEAT: 1.0,
    mav.MAVLINK_MSG_ID_SYS_STATUS: 1.0,
    mav.MAVLINK_MSG_ID_ATTITUDE: 1.0 / 20,
    mav.MAVLINK_MSG_ID_GLOBAL_POSITION_INT: 1.0 / 5,
    mav.MAVLINK_MSG_ID_GPS_RAW_INT: 1.0 / 5,
    mav.MAVLINK_MSG_ID_VFR_HUD: 1.0 / 4,
    mav.MAVLINK_MSG_ID_HOME_POSITION: 2.0,
}
# REQUEST_DATA_STREAM groups (ArduPilot's tables, restricted to what this vehicle sends).
DATA_STREAMS: dict[int, tuple[int, ...]] = {
    mav.MAV_DATA_STREAM_EXTENDED_STATUS: (
        mav.MAVLINK_MSG_ID_SYS_STATUS,
        mav.MAVLINK_MSG_ID_GPS_RAW_INT,
    ),
    mav.MAV_DATA_STREAM_POSITION: (mav.MAVLINK_MSG_ID_GLOBAL_POSITION_INT,),
    mav.MAV_DATA_STREAM_EXTRA1: (mav.MAVLINK_MSG_ID_ATTITUDE,),
    mav.MAV_DATA_STREAM_EXTRA2: (mav.MAVLINK_MSG_ID_VFR_HUD,),
}
DATA_STREAMS[mav.MAV_DATA_STREAM_ALL] = tuple(m for ms in DATA_STREAMS.values() for m in ms)
# The parameters: (name, telemetry field, writable target field or None).
PARAMETERS: tuple[tuple[str, str, str | None], ...] = (
    ("TGT_HDG_DEG", "target_heading_deg", "heading_deg"),
    ("TGT_ALT_FT", "target_altitude_ft", "altitude_ft"),
    ("ARSPD_KCAS", "airspeed_kcas", None),
    ("AP_ENGAGED", "", None),
)
CAPABILITIES = (
    mav.MAV_PROTOCOL_CAPABILITY_MAVLINK2
    | mav.MAV_PROTOCOL_CAPABILITY_COMMAND_INT
    | mav.MAV_PROTOCOL_CAPABILITY_PARAM_FLOAT
)
# Frames of a target altitude: relative to home, or above mean sea level.
_RELATIVE_FRAMES = {mav.MAV_FRAME_GLOBAL_RELATIVE_ALT, mav.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT}
_AMSL_FRAMES = {mav.MAV_FRAME_GLOBAL, mav.MAV_FRAME_GLOBAL_INT}
UNSIGNED_ALLOWED = frozenset({mav.MAVLINK_MSG_ID_HEARTBEAT, mav.MAVLINK_MSG_ID_RADIO_STATUS})
FTP_NAK, FTP_ERR_FILE_NOT_FOUND = 129, 10  # MAVLink FTP opcode and error code
MIN_INTERVAL_S = 0.01  # streams run at most at 100 Hz
AGENT_LOST_S = 3.0  # an autopilot silent this long no longer flies its aircraft
TELEMETRY_RETRY_S = 1.0  # a vehicle whose bridge did not answer its get asks again this often


@dataclass(frozen=True)
class Envelope:
    """Target values a GCS may command; anything else is ``DENIED``."""

    min_altitude_ft: float = 1000.0
    max_altitude_ft: float = 12_000.0

    def check_altitude(self, altitude_ft: float) -> str | None:
        """The reason ``altitude_ft`` is refused, or ``None``."""
        if not math.isfinite(altitude_ft):
            return "altitude is not a number"
        if not self.min_altitude_ft <= altitude_ft <= self.max_altitude_ft:
            return (
                f"altitude {altitude_ft:.0f} ft outside "
                f"{self.min_altitude_ft:.0f}-{self.max_altitude_ft:.0f} ft"
            )
        return None

    @staticmethod
    def check_heading(heading_deg: float) -> str | None:
        if not math.isfinite(heading_deg) or not 0.0 <= heading_deg <= 360.0:
            return f"heading {heading_deg} outside 0-360 deg"
        return None


def read_signing_key(path: Path) -> bytes:
    """A 32-byte MAVLink 2 signing key from ``path``: raw bytes, or 64 hex digits."""
    data = path.read_bytes()
    if len(data) == 32:
        return data
    text = data.decode("ascii", errors="replace").strip()
    try:
        key = bytes.fromhex(text)
    except ValueError:
        key = b""
    if len(key) != 32:
        raise ValueError(f"{path}: a signing key is 32 bytes or 64 hex digits")
    return key


def allow_unsigned(_mav: Any, msg_id: int) -> bool:
    """Signing callback: only a GCS's heartbeat and radio status may come unsigned."""
    return msg_id in UNSIGNED_ALLOWED


@dataclass
class Vehicle:
    """One aircraft on the bus as a MAVLink system."""

    sysid: int
    bridge: str
    instance: int
    telemetry: dict[str, Any] = field(default_factory=dict)
    episode: int = -1
    paused: bool = False
    home: tuple[float, float, float] | None = None  # lat, lon, altitude ft
    intervals: dict[int, float] = field(default_factory=lambda: dict(STREAMS))
    due: dict[int, float] = field(default_factory=dict)
    seq: int = 0  # the next MAVLink sequence number
    fetch_due: float = 0.0  # when to ask its bridge for the telemetry, while it has none

    def update(self, telemetry: dict[str, Any], episode: int | None = None) -> None:
        self.telemetry = telemetry
        if episode is not None and episode != self.episode:
            self.episode, self.home = episode, None
        if self.home is None:
            self.home = (
                telemetry["latitude_deg"],
                telemetry["longitude_deg"],
                telemetry["altitude_ft"],
            )


class MavlinkAdapter:
    """Presents the aircraft on ``session`` as MAVLink vehicles on ``out``; call :meth:`run`.

    Zenoh callbacks only queue what they receive; one thread (:meth:`run`) owns the MAVLink
    connection (pymavlink's ``send`` is not thread-safe) and the vehicles.
    """

    def __init__(
        self,
        session: zenoh.Session,
        out: str = DEFAULT_OUT,
        signing_key: bytes | None = None,
        sim: str = "c172",
        prefix: str = DEFAULT_PREFIX,
        envelope: Envelope | None = None,
    ) -> None:
        self.session, self.sim, self.prefix = session, sim, prefix
        self.envelope = envelope or Envelope()
        try:
            self.conn = mavutil.mavlink_connection(
                out, source_system=1, source_component=1, dialect=DIALECT
            )
        except Exception as exc:  # pymavlink raises whatever its transport raises
            raise ValueError(f"cannot open MAVLink connection {out!r}: {exc}") from None
        if signing_key is not None:
            self.conn.setup_signing(signing_key, True, allow_unsigned)
        self.signing = signing_key is not None
        self.vehicles: dict[tuple[str, int], Vehicle] = {}
        self._sysids: dict[tuple[str, int], int] = {}
        self._agents: dict[tuple[str, int], tuple[AgentStatus, float]] = {}
        self._live_agents: set[str] = set()
        self._inbox: queue.SimpleQueue[tuple[str, Any]] = queue.SimpleQueue()
        self._speaker: Vehicle | None = None  # the vehicle the encoder last spoke as
        self._after_ack: list[Callable[[], None]] = []  # what a command sends once acknowledged
        self.counts = {"commands": 0, "accepted": 0, "denied": 0, "unsupported": 0, "bad": 0}
        self.ground_stations: set[tuple[int, int]] = set()  # (system, component) heard from
        self.stop = threading.Event()
        self._started = time.monotonic()
        self.bus = Bus(sim, prefix=prefix, timeout=2.0, session=session)
        keys = Keys(sim, "*", prefix)
        agents = AgentKeys("*", prefix)
        self._declared = [
            session.liveliness().declare_subscriber(
                keys.instance("*"), lambda s: self._inbox.put(("token", s)), history=True
            ),
            session.liveliness().declare_subscriber(
                agents.base, lambda s: self._inbox.put(("agent", s)), history=True
            ),
            session.declare_subscriber(keys.verb("state"), lambda s: self._inbox.put(("state", s))),
            session.declare_subscriber(
                keys.instance_verb("*", "event"), lambda s: self._inbox.put(("event", s))
            ),
            session.declare_subscriber(agents.status, lambda s: self._inbox.put(("status", s))),
        ]

    # -- counters -------------------------------------------------------------------------------

    @property
    def sent(self) -> int:
        """MAVLink messages sent, over every vehicle."""
        return self.conn.mav.total_packets_sent

    @property
    def rejected_signatures(self) -> int:
        """Messages refused for a missing or bad signature."""
        return self.conn.mav.signing.reject_count if self.signing else 0

    def close(self) -> None:
        for entity in self._declared:
            entity.undeclare()
        self.bus.close()
        self.conn.close()

    # -- the loop -------------------------------------------------------------------------------

    def run(self) -> None:
        """Serve until :attr:`stop` is set."""
        while not self.stop.is_set():
            self._drain_bus()
            self._fetch_missing_telemetry()
            self._receive()
            now = time.monotonic()
            wake = now + 0.05
            for vehicle in list(self.vehicles.values()):
                wake = min(wake, self._send_due(vehicle, now))
            timeout = max(0.0, wake - time.monotonic())
            with contextlib.suppress(OSError, ValueError):
                select.select([self.conn.port], [], [], timeout)

    def _drain_bus(self) -> None:
        items = []
        while not self._inbox.empty():
            items.append(self._inbox.get())
        # Instances that appear together get their system ids in (bridge, index) order.
        items.sort(key=lambda item: str(item[1].key_expr) if item[0] == "token" else "~")
        for kind, sample in items:
            try:
                getattr(self, f"_on_{kind}")(sample)
            except (ProtocolError, ValueError, KeyError):
                self.counts["bad"] += 1

    def _on_token(self, sample: zenoh.Sample) -> None:
        *_, bridge, index = str(sample.key_expr).split("/")
        key = (bridge, int(index))
        if sample.kind == zenoh.SampleKind.DELETE:
            self.vehicles.pop(key, None)
            return
        if key in self.vehicles:
            return
        sysid = self._sysids.setdefault(key, len(self._sysids) + 1)
        if sysid > 254:
            return  # MAVLink has 254 vehicle ids
        vehicle = Vehicle(sysid, *key)
        vehicle.due = {msg_id: time.monotonic() for msg_id in vehicle.intervals}
        self.vehicles[key] = vehicle  # its telemetry is fetched before the loop serves it

    def _fetch_missing_telemetry(self) -> None:
        """One ``get`` for each vehicle that has no telemetry and is due (a new one at once),
        all sent together; a vehicle that gets no answer (its bridge was too busy, or gone)
        asks again after :data:`TELEMETRY_RETRY_S`."""
        now = time.monotonic()
        missing = [v for v in self.vehicles.values() if not v.telemetry and v.fetch_due <= now]
        if not missing:
            return
        calls = [
            (
                v.bridge,
                Keys(self.sim, v.bridge, self.prefix).instance_verb(v.instance, "get"),
                GetRequest(),
            )
            for v in missing
        ]
        replies = self.bus.query_all(calls, GetReply, return_exceptions=True)
        retry = time.monotonic() + TELEMETRY_RETRY_S
        for vehicle, reply in zip(missing, replies, strict=True):
            if isinstance(reply, GetReply) and reply.values[0]:
                vehicle.update(reply.values[0])
            else:
                vehicle.fetch_due = retry

    def _on_state(self, sample: zenoh.Sample) -> None:
        for state in decode(sample.payload.to_bytes(), States).states:
            vehicle = self.vehicles.get((state.bridge, state.instance))
            if vehicle is not None:
                vehicle.update(state.telemetry, state.episode)
                vehicle.paused = state.paused

    def _on_event(self, sample: zenoh.Sample) -> None:
        event = decode(sample.payload.to_bytes(), Event)
        vehicle = self.vehicles.get((event.bridge, event.instance))
        if vehicle is not None and event.kind in ("pause", "resume"):
            vehicle.paused = event.kind == "pause"

    def _on_status(self, sample: zenoh.Sample) -> None:
        status = decode(sample.payload.to_bytes(), AgentStatus)
        self._agents[(status.bridge, status.instance)] = (status, time.monotonic())

    def _on_agent(self, sample: zenoh.Sample) -> None:
        name = str(sample.key_expr).rsplit("/", 1)[-1]
        if sample.kind == zenoh.SampleKind.DELETE:
            self._live_agents.discard(name)
        else:
            self._live_agents.add(name)

    def agent_of(self, vehicle: Vehicle) -> AgentStatus | None:
        """The autopilot flying ``vehicle``, if one is on the bus and recently active."""
        entry = self._agents.get((vehicle.bridge, vehicle.instance))
        if entry is None:
            return None
        status, seen = entry
        if status.mode == "stopped" or status.agent not in self._live_agents:
            return None
        if not vehicle.paused and time.monotonic() - seen > AGENT_LOST_S:
            return None
        return status

    def mode_of(self, vehicle: Vehicle) -> int:
        if vehicle.paused:
            return MODE_PAUSED
        return MODE_AUTOPILOT if self.agent_of(vehicle) is not None else MODE_MANUAL

    # -- sending --------------------------------------------------------------------------------

    def _as(self, vehicle: Vehicle) -> Any:
        """The MAVLink encoder, speaking as ``vehicle`` (with its own sequence numbers, from
        which a GCS counts lost messages)."""
        encoder = self.conn.mav
        if self._speaker is not vehicle:
            if self._speaker is not None:
                self._speaker.seq = encoder.seq
            encoder.seq, self._speaker = vehicle.seq, vehicle
        encoder.srcSystem, encoder.srcComponent = vehicle.sysid, 1
        return encoder

    def _send_due(self, vehicle: Vehicle, now: float) -> float:
        """Send the streams that are due; return when the next one is."""
        wake = math.inf
        for msg_id, interval in vehicle.intervals.items():
            if interval <= 0:
                continue
            due = vehicle.due.get(msg_id, now)
            if due <= now:
                self.send_message(vehicle, msg_id)
                due += interval
                if due < now:  # fell behind (a slow query): restart the schedule
                    due = now + interval
                vehicle.due[msg_id] = due
            wake = min(wake, due)
        return wake

    def send_message(self, vehicle: Vehicle, msg_id: int) -> bool:
        """Send one message of a stream (or one asked for); False if this vehicle has none."""
        sender = self._senders().get(msg_id)
        if sender is None or (msg_id != mav.MAVLINK_MSG_ID_HEARTBEAT and not vehicle.telemetry):
            return False
        try:
            sender(vehicle)
        except (KeyError, TypeError, ValueError, struct.error):  # a sim without these fields
            self.counts["bad"] += 1
            return False
        return True

    def _senders(self) -> dict[int, Callable[[Vehicle], None]]:
        return {
            mav.MAVLINK_MSG_ID_HEARTBEAT: self._heartbeat,
            mav.MAVLINK_MSG_ID_SYS_STATUS: self._sys_status,
            mav.MAVLINK_MSG_ID_ATTITUDE: self._attitude,
            mav.MAVLINK_MSG_ID_GLOBAL_POSITION_INT: self._global_position,
            mav.MAVLINK_MSG_ID_GPS_RAW_INT: self._gps_raw,
            mav.MAVLINK_MSG_ID_VFR_HUD: self._vfr_hud,
            mav.MAVLINK_MSG_ID_HOME_POSITION: self._home_position,
            mav.MAVLINK_MSG_ID_AUTOPILOT_VERSION: self._autopilot_version,
        }

    def _boot_ms(self) -> int:
        return int((time.monotonic() - self._started) * 1000) & 0xFFFFFFFF

    def _heartbeat(self, vehicle: Vehicle) -> None:
        mode = self.mode_of(vehicle)
        airborne = bool(vehicle.telemetry) and not vehicle.telemetry.get("on_ground", True)
        base = mav.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
        if airborne:
            base |= mav.MAV_MODE_FLAG_SAFETY_ARMED
        if mode == MODE_AUTOPILOT:
            base |= mav.MAV_MODE_FLAG_GUIDED_ENABLED | mav.MAV_MODE_FLAG_STABILIZE_ENABLED
        status = mav.MAV_STATE_ACTIVE if airborne and mode != MODE_PAUSED else mav.MAV_STATE_STANDBY
        self._as(vehicle).heartbeat_send(
            mav.MAV_TYPE_FIXED_WING, mav.MAV_AUTOPILOT_GENERIC, base, mode, status
        )

    def _sys_status(self, vehicle: Vehicle) -> None:
        sensors = (
            mav.MAV_SYS_STATUS_SENSOR_3D_GYRO
            | mav.MAV_SYS_STATUS_SENSOR_3D_ACCEL
            | mav.MAV_SYS_STATUS_SENSOR_ABSOLUTE_PRESSURE
            | mav.MAV_SYS_STATUS_SENSOR_DIFFERENTIAL_PRESSURE
            | mav.MAV_SYS_STATUS_SENSOR_GPS
        )
        # The geofence health bit is set without a fence, as ArduPilot does: "no breach".
        health = sensors | mav.MAV_SYS_STATUS_GEOFENCE
        # No battery on a simulated fuel engine: UINT16_MAX / -1 mean "not measured".
        self._as(vehicle).sys_status_send(
            sensors, sensors, health, 0, 0xFFFF, -1, -1, 0, 0, 0, 0, 0, 0
        )

    def _attitude(self, vehicle: Vehicle) -> None:
        t = vehicle.telemetry
        yaw = math.radians((t["heading_true_deg"] + 180.0) % 360.0 - 180.0)
        self._as(vehicle).attitude_send(
            self._boot_ms(),
            math.radians(t["roll_deg"]),
            math.radians(t["pitch_deg"]),
            yaw,
            math.radians(t["roll_rate_dps"]),
            math.radians(t["pitch_rate_dps"]),
            math.radians(t["yaw_rate_dps"]),
        )

    def _global_position(self, vehicle: Vehicle) -> None:
        t = vehicle.telemetry
        home_ft = vehicle.home[2] if vehicle.home else t["altitude_ft"]
        self._as(vehicle).global_position_int_send(
            self._boot_ms(),
            round(t["latitude_deg"] * 1e7),
            round(t["longitude_deg"] * 1e7),
            round(t["altitude_ft"] * M_PER_FT * 1000),
            round((t["altitude_ft"] - home_ft) * M_PER_FT * 1000),
            _cm_s(t["velocity_north_fps"] * M_PER_FT),
            _cm_s(t["velocity_east_fps"] * M_PER_FT),
            _cm_s(t["velocity_down_fps"] * M_PER_FT),
            round(t["heading_true_deg"] * 100) % 36000,
        )

    def _gps_raw(self, vehicle: Vehicle) -> None:
        t = vehicle.telemetry
        track = math.degrees(math.atan2(t["velocity_east_fps"], t["velocity_north_fps"])) % 360
        self._as(vehicle).gps_raw_int_send(
            int(time.time() * 1e6),
            mav.GPS_FIX_TYPE_3D_FIX,
            round(t["latitude_deg"] * 1e7),
            round(t["longitude_deg"] * 1e7),
            round(t["altitude_ft"] * M_PER_FT * 1000),
            100,  # HDOP 1.0
            100,
            min(0xFFFE, round(t["groundspeed_kts"] * MPS_PER_KT * 100)),
            round(track * 100) % 36000,
            12,
        )

    def _vfr_hud(self, vehicle: Vehicle) -> None:
        t = vehicle.telemetry
        self._as(vehicle).vfr_hud_send(
            t["airspeed_kcas"] * MPS_PER_KT,
            t["groundspeed_kts"] * MPS_PER_KT,
            round(t["heading_true_deg"]) % 360,
            round(100 * min(1.0, max(0.0, t["throttle"]))),
            t["altitude_ft"] * M_PER_FT,
            t["vertical_speed_fpm"] * M_PER_FT / 60.0,
        )

    def _home_position(self, vehicle: Vehicle) -> None:
        lat, lon, alt_ft = vehicle.home or (0.0, 0.0, 0.0)
        altitude_mm = round(alt_ft * M_PER_FT * 1000)
        self._as(vehicle).home_position_send(
            round(lat * 1e7), round(lon * 1e7), altitude_mm, 0, 0, 0, [1, 0, 0, 0], 0, 0, 0
        )

    def _autopilot_version(self, vehicle: Vehicle) -> None:
        agent = self.agent_of(vehicle)
        policy = (agent.policy if agent else "").encode()[:8].ljust(8, b"\0")
        self._as(vehicle).autopilot_version_send(
            CAPABILITIES, 1, 0, 0, 0, list(policy), [0] * 8, [0] * 8, 0, 0, vehicle.sysid
        )

    def _statustext(self, vehicle: Vehicle, severity: int, text: str) -> None:
        self._as(vehicle).statustext_send(severity, text.encode()[:50])

    def _ack(self, vehicle: Vehicle, msg: Any, command: int, result: int) -> None:
        key = {
            mav.MAV_RESULT_ACCEPTED: "accepted",
            mav.MAV_RESULT_DENIED: "denied",
            mav.MAV_RESULT_UNSUPPORTED: "unsupported",
        }.get(result)
        if key:
            self.counts[key] += 1
        self._as(vehicle).command_ack_send(
            command, result, 0, 0, msg.get_srcSystem(), msg.get_srcComponent()
        )
        after, self._after_ack = self._after_ack, []
        for send in after:
            send()

    # -- receiving ------------------------------------------------------------------------------

    def _receive(self) -> None:
        while True:
            try:
                msg = self.conn.recv_msg()
            except mav.MAVError:
                continue  # a bad signature or a broken frame: counted by pymavlink
            if msg is None:
                return
            if msg.get_type() == "HEARTBEAT":
                self.ground_stations.add((msg.get_srcSystem(), msg.get_srcComponent()))
            handler = getattr(self, f"_handle_{msg.get_type().lower()}", None)
            if handler is None:
                continue
            target = getattr(msg, "target_system", 0)
            for vehicle in list(self.vehicles.values()):
                if target in (0, vehicle.sysid):
                    try:
                        handler(vehicle, msg)
                    except (ValueError, OverflowError, TypeError, struct.error):
                        self.counts["bad"] += 1

    def _handle_command_long(self, vehicle: Vehicle, msg: Any) -> None:
        params = (msg.param1, msg.param2, msg.param3, msg.param4, msg.param5, msg.param6)
        self._command(vehicle, msg, msg.command, (*params, msg.param7), None)

    def _handle_command_int(self, vehicle: Vehicle, msg: Any) -> None:
        lat = math.nan if msg.x == 0x7FFFFFFF else msg.x / 1e7
        lon = math.nan if msg.y == 0x7FFFFFFF else msg.y / 1e7
        params = (msg.param1, msg.param2, msg.param3, msg.param4, lat, lon, msg.z)
        self._command(vehicle, msg, msg.command, params, msg.frame)

    def _command(
        self, vehicle: Vehicle, msg: Any, command: int, p: tuple[float, ...], frame: int | None
    ) -> None:
        self.counts["commands"] += 1
        try:
            self._command_or_raise(vehicle, msg, command, p, frame)
        except (ValueError, OverflowError):  # a NaN or infinite parameter where a number is due
            self._after_ack.clear()
            self._ack(vehicle, msg, command, mav.MAV_RESULT_DENIED)

    def _command_or_raise(
        self, vehicle: Vehicle, msg: Any, command: int, p: tuple[float, ...], frame: int | None
    ) -> None:
        target: dict[str, float] = {}
        reason: str | None = None
        if command == mav.MAV_CMD_DO_CHANGE_ALTITUDE:
            reason = self._altitude_target(vehicle, p[0], int(p[1]), target)
        elif command == mav.MAV_CMD_GUIDED_CHANGE_ALTITUDE:
            amsl = mav.MAV_FRAME_GLOBAL if frame is None else frame
            reason = self._altitude_target(vehicle, p[6], amsl, target)
        elif command == mav.MAV_CMD_DO_REPOSITION:
            if math.isfinite(p[4]) or math.isfinite(p[5]):
                reason = "reposition: altitude and yaw only, NaN lat/lon"
            if reason is None and math.isfinite(p[3]):
                reason = self.envelope.check_heading(p[3] % 360.0)
                target["heading_deg"] = p[3] % 360.0
            if reason is None and math.isfinite(p[6]):
                amsl = mav.MAV_FRAME_GLOBAL if frame is None else frame
                reason = self._altitude_target(vehicle, p[6], amsl, target)
            if reason is None and not target:
                reason = "nothing to change"
        elif command == mav.MAV_CMD_GUIDED_CHANGE_HEADING:
            reason = self.envelope.check_heading(p[1])
            target["heading_deg"] = p[1] % 360.0
        elif command in (mav.MAV_CMD_DO_CHANGE_SPEED, mav.MAV_CMD_GUIDED_CHANGE_SPEED):
            reason = "airspeed is not a target the policy flies"
        else:
            self._ack(vehicle, msg, command, self._other_command(vehicle, command, p))
            return
        if reason is None:
            reason = self._retarget(vehicle, target)
        if reason is not None:
            self._after_ack.append(
                lambda: self._statustext(vehicle, mav.MAV_SEVERITY_WARNING, reason)
            )
            self._ack(vehicle, msg, command, mav.MAV_RESULT_DENIED)
        else:
            self._ack(vehicle, msg, command, mav.MAV_RESULT_ACCEPTED)

    def _altitude_target(
        self, vehicle: Vehicle, altitude_m: float, frame: int, target: dict[str, float]
    ) -> str | None:
        if frame in _RELATIVE_FRAMES:
            if vehicle.home is None:
                return "no home position yet"
            altitude_ft = altitude_m / M_PER_FT + vehicle.home[2]
        elif frame in _AMSL_FRAMES:
            altitude_ft = altitude_m / M_PER_FT
        else:
            return f"altitude frame {frame}: use 0 (AMSL) or 3 (relative)"
        target["altitude_ft"] = altitude_ft
        return self.envelope.check_altitude(altitude_ft)

    def _retarget(self, vehicle: Vehicle, target: dict[str, float]) -> str | None:
        """Put ``target`` on the target key of the autopilot flying ``vehicle``."""
        agent = self.agent_of(vehicle)
        if agent is None:
            return "no autopilot flies this aircraft"
        self.session.put(AgentKeys(agent.agent, self.prefix).target, encode(AgentTarget(**target)))
        vehicle.telemetry = {**vehicle.telemetry, **{f"target_{k}": v for k, v in target.items()}}
        return None

    def _other_command(self, vehicle: Vehicle, command: int, p: tuple[float, ...]) -> int:
        """The message-rate, message-request and capability commands; UNSUPPORTED otherwise."""
        if command == mav.MAV_CMD_SET_MESSAGE_INTERVAL:
            msg_id, interval_us = int(p[0]), p[1]
            if msg_id not in STREAMS:
                return mav.MAV_RESULT_UNSUPPORTED
            if 0 < interval_us < MIN_INTERVAL_S * 1e6 or not math.isfinite(interval_us):
                return mav.MAV_RESULT_DENIED
            if interval_us == 0:
                vehicle.intervals[msg_id] = STREAMS[msg_id]
            else:
                vehicle.intervals[msg_id] = -1.0 if interval_us < 0 else interval_us / 1e6
            vehicle.due[msg_id] = time.monotonic()
            return mav.MAV_RESULT_ACCEPTED
        if command == mav.MAV_CMD_GET_MESSAGE_INTERVAL:
            interval = vehicle.intervals.get(int(p[0]))
            if interval is None:
                return mav.MAV_RESULT_UNSUPPORTED
            us = -1 if interval <= 0 else round(interval * 1e6)
            self._after_ack.append(lambda: self._as(vehicle).message_interval_send(int(p[0]), us))
            return mav.MAV_RESULT_ACCEPTED
        if command == mav.MAV_CMD_DO_SET_MODE:
            return self._set_mode(vehicle, int(p[1]))
        if command == mav.MAV_CMD_REQUEST_MESSAGE:
            return self._request(vehicle, int(p[0]))
        if command == mav.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES:
            return self._request(vehicle, mav.MAVLINK_MSG_ID_AUTOPILOT_VERSION)
        if command == mav.MAV_CMD_GET_HOME_POSITION:
            return self._request(vehicle, mav.MAVLINK_MSG_ID_HOME_POSITION)
        return mav.MAV_RESULT_UNSUPPORTED

    def _set_mode(self, vehicle: Vehicle, mode: int) -> int:
        """PAUSED pauses the aircraft on its bridge; the others release it (what flies it
        then is whoever flies it: the mode follows)."""
        if mode not in MODE_NAMES:
            return mav.MAV_RESULT_DENIED
        key = Keys(self.sim, vehicle.bridge, self.prefix).instance_verb(vehicle.instance, "pause")
        request = PauseRequest(paused=mode == MODE_PAUSED)
        reply = self.bus.query_all([(vehicle.bridge, key, request)], PauseReply, True)[0]
        if not isinstance(reply, PauseReply):
            return mav.MAV_RESULT_FAILED
        vehicle.paused = reply.paused[0]
        return mav.MAV_RESULT_ACCEPTED

    def _request(self, vehicle: Vehicle, msg_id: int) -> int:
        """Send message ``msg_id`` once, after the acknowledgement."""
        if msg_id not in self._senders() or not vehicle.telemetry:
            return mav.MAV_RESULT_UNSUPPORTED
        self._after_ack.append(lambda: self.send_message(vehicle, msg_id))
        return mav.MAV_RESULT_ACCEPTED

    def _handle_request_data_stream(self, vehicle: Vehicle, msg: Any) -> None:
        for msg_id in DATA_STREAMS.get(msg.req_stream_id, ()):
            on = msg.start_stop and msg.req_message_rate > 0
            rate = min(msg.req_message_rate, 1.0 / MIN_INTERVAL_S)
            vehicle.intervals[msg_id] = 1.0 / rate if on else -1.0
            vehicle.due[msg_id] = time.monotonic()

    def _handle_param_request_list(self, vehicle: Vehicle, msg: Any) -> None:
        agent = self.agent_of(vehicle)
        if agent is not None:
            self._statustext(vehicle, mav.MAV_SEVERITY_INFO, f"policy {agent.policy}")
        for index in range(len(PARAMETERS)):
            self._param_value(vehicle, index)

    def _handle_param_request_read(self, vehicle: Vehicle, msg: Any) -> None:
        index = self._param_index(msg.param_id) if msg.param_index < 0 else msg.param_index
        if index is not None and 0 <= index < len(PARAMETERS):
            self._param_value(vehicle, index)

    def _handle_param_set(self, vehicle: Vehicle, msg: Any) -> None:
        index = self._param_index(msg.param_id)
        if index is None:
            return
        name, _, writable = PARAMETERS[index]
        if writable is None:
            self._statustext(vehicle, mav.MAV_SEVERITY_WARNING, f"{name} is read-only")
        else:
            check = (
                self.envelope.check_heading
                if writable == "heading_deg"
                else self.envelope.check_altitude
            )
            reason = check(msg.param_value) or self._retarget(vehicle, {writable: msg.param_value})
            if reason is not None:
                self._statustext(vehicle, mav.MAV_SEVERITY_WARNING, f"{name}: {reason}")
        self._param_value(vehicle, index)  # the value now in force, as the protocol asks

    @staticmethod
    def _param_index(param_id: str | bytes) -> int | None:
        name = param_id.decode(errors="replace") if isinstance(param_id, bytes) else param_id
        name = name.rstrip("\0")
        return next((i for i, (n, _, _) in enumerate(PARAMETERS) if n == name), None)

    def _param_value(self, vehicle: Vehicle, index: int) -> None:
        name, source, _ = PARAMETERS[index]
        if source:
            value = float(vehicle.telemetry.get(source, math.nan))
        else:
            value = 0.0 if self.agent_of(vehicle) is None else 1.0
        self._as(vehicle).param_value_send(
            name.encode(), value, mav.MAV_PARAM_TYPE_REAL32, len(PARAMETERS), index
        )

    def _handle_file_transfer_protocol(self, vehicle: Vehicle, msg: Any) -> None:
        """No files: every MAVLink FTP request gets a NAK at once, so a GCS that tries FTP
        first (MAVProxy's parameter download) falls back without waiting for a timeout."""
        seq, session, opcode = struct.unpack_from("<HBB", bytes(msg.payload))
        header = struct.pack("<HBBBBBBI", (seq + 1) & 0xFFFF, session, FTP_NAK, 1, opcode, 0, 0, 0)
        payload = (header + bytes([FTP_ERR_FILE_NOT_FOUND])).ljust(251, b"\0")
        self._as(vehicle).file_transfer_protocol_send(
            0, msg.get_srcSystem(), msg.get_srcComponent(), list(payload)
        )

    def _handle_mission_request_list(self, vehicle: Vehicle, msg: Any) -> None:
        self._as(vehicle).mission_count_send(
            msg.get_srcSystem(), msg.get_srcComponent(), 0, msg.mission_type
        )


def _cm_s(metres_per_s: float) -> int:
    return max(-32768, min(32767, round(metres_per_s * 100)))


def register(subparsers: argparse._SubParsersAction) -> None:
    parser = subparsers.add_parser(
        "mavlink",
        help="present every aircraft on the bus as a MAVLink 2 vehicle (QGroundControl, MAVProxy)",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    parser.add_argument(
        "--out",
        default=DEFAULT_OUT,
        help=f"MAVLink connection, as pymavlink writes it (default {DEFAULT_OUT}: "
        "QGroundControl's port; udpin:0.0.0.0:14550 waits for a GCS instead)",
    )
    parser.add_argument(
        "--signing-key",
        type=Path,
        default=None,
        metavar="FILE",
        help="sign every message and refuse unsigned commands (32 bytes or 64 hex digits)",
    )
    parser.add_argument("--sim", default="c172", help="sim whose aircraft to present")
    add_service_name_argument(parser, "mavlink")
    add_bus_arguments(parser)
    parser.set_defaults(handler=run)


def run(args: argparse.Namespace) -> int:
    console = Console(stderr=True)
    try:
        key = None if args.signing_key is None else read_signing_key(args.signing_key)
        Keys(args.sim, "*", args.prefix)
        service = ServiceKeys("mavlink", args.name, args.prefix)
        session = open_bus_session(args)
    except (OSError, ValueError) as exc:
        console.print(f"[red]error:[/red] {exc}")
        return 2
    with contextlib.ExitStack() as stack:
        stack.callback(session.close)
        try:
            adapter = MavlinkAdapter(session, args.out, key, args.sim, args.prefix)
        except ValueError as exc:
            console.print(f"[red]error:[/red] {exc}")
            return 2
        stack.callback(adapter.close)
        stack.callback(session.liveliness().declare_token(service.token).undeclare)
        stack.callback(stop_on_signals(adapter.stop))
        signed = ", signed" if key else ""
        console.print(f"mavlink: {args.sim} aircraft as MAVLink 2 vehicles on {args.out}{signed}")
        adapter.run()
        console.print(
            f"mavlink: {adapter.counts['commands']} commands ({adapter.counts['accepted']} "
            f"accepted, {adapter.counts['denied']} denied), "
            f"{adapter.rejected_signatures} refused for their signature"
        )
    return 0
