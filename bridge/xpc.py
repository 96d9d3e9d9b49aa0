"""The X-Plane Connect UDP protocol over the bus, for existing XPC clients (``skybridge xpc``).

The adapter listens on UDP ``--port`` (49009, the plugin's) and speaks the plugin's binary
messages (v1.3 layouts: a 4-byte header, one ignored byte, little-endian fields) for the
instances of one bridge: XPC aircraft ``ac`` is instance ``ac`` of ``--bridge`` (the first
bridge found by default). Each message maps onto one bus call:

====  =====================================  ===========================================
XPC   reply                                  on the bus
====  =====================================  ===========================================
CONN  CONF, 6 bytes, to the new port         later replies to this client go there
SIMU  none                                   ``pause``: 0 resume all, 1 pause all, 2 toggle,
                                             100+ac pause one, 200+ac resume one
CTRL  none (26, 27 or 31 bytes)              a ``Control`` put on the instance's ``ctrl``
                                             key (flies on a real-time bridge); -998
                                             keeps a value; gear, flaps and speedbrake
                                             are held and read back, not flown
GETC  CTRL, 31 bytes                         the controls last put
POSI  none (34 or 46 bytes)                  ``set``; -998 keeps a value, altitude in m
GETP  POSI, 34 bytes (46 with --getp-size)   ``get`` of the position and attitude
DREF  none                                   the controls, the throttle and the pause
                                             datarefs are written; others are ignored
                                             and counted
GETD  RESP                                   ``get``, through :data:`DATAREFS`; unknown
                                             datarefs get an empty row, as the plugin;
                                             a count of 0 repeats the client's last GETD
TEXT  none                                   kept (``last_text``)
====  =====================================  ===========================================

On a real-time bridge the aircraft free-run as X-Plane's do. On a lockstep bridge the
client's loop makes the time, so a gym written for X-Plane runs as fast as its own code and
the same ``seed`` flies the same flight: an aircraft moves exactly one agent step (the
bridge's, 0.1 s by default) when a step is due and the client reads it (GETD, GETP) or pauses
it (SIMU, the pause dataref). Controls sent while it is not paused (CTRL, the control
datarefs) make a step due, and so does a resume; what was sent until the step is what it
flies. So the pause-per-step loop (resume, CTRL, pause, read) and the free-running one (CTRL,
read) both take one step per turn, and reading twice moves nothing. The first episode of
aircraft ``ac`` is reset with ``seed + ac``. When an episode ends the aircraft holds still
where it ended; a failure reads as X-Plane's crash (``has_crashed`` 1, on the ground, the
engine stopped) until a POSI places the aircraft, which starts a new episode there.

Every reply goes to the request's source address (or the port its ``CONN`` chose). An
aircraft number the bridge does not host (up to the plugin's 20) is an empty multiplayer
slot, as in X-Plane: GETP and GETC read zeros until POSI and CTRL write it, and then read back
exactly what was written; nothing flies there and SIMU pauses nothing. A datagram of the wrong
length, an unknown header, a non-finite value or a bad string is dropped and counted as
malformed; a well-formed request the bridge refuses (a position out of range, an aircraft
number from 20, a GETD repeat with nothing to repeat) is counted as rejected. Nothing stops
the adapter but SIGINT / SIGTERM. The X-Plane CTRL order is pitch, roll, yaw, throttle
(0..1); the bus's is aileron, elevator, rudder, throttle (-1..1, see ``sim/c172.py``).
"""

from __future__ import annotations

import contextlib
import logging
import math
import socket
import struct
import threading
from collections import OrderedDict
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import zenoh

from bridge.bus import BridgeError, BridgeLost, BridgeRejected, Bus
from bridge.protocol import (
    DEFAULT_PREFIX,
    Control,
    Event,
    GetReply,
    GetRequest,
    Message,
    PauseReply,
    PauseRequest,
    ProtocolError,
    ResetReply,
    ResetRequest,
    SetPoseReply,
    SetPoseRequest,
    States,
    StepReply,
    StepRequest,
    decode,
    encode,
    payload_bytes,
)
from sim.units import M_PER_FT, MPS_PER_KT, lat_lon_at, north_east_m

log = logging.getLogger(__name__)
DEFAULT_PORT = 49009
SENTINEL = -998.0
MAX_AIRCRAFT = 20  # the plugin's multiplayer tables
MAX_CLIENTS = 256  # the client addresses remembered (CONN ports, last GETD), oldest dropped
# How long a read waits for the state a move publishes (it comes right after the move's reply)
# before asking the bridge instead.
STATE_WAIT_S = 0.05

Telemetry = dict[str, Any]


def _engine(value: float) -> list[float]:
    """An X-Plane per-engine array (8 engines): the C172's one engine, then zeros."""
    return [float(value)] + [0.0] * 7


# Each dataref the adapter reads: its values from a telemetry record (X-Plane units and sizes).
DATAREFS: dict[str, Callable[[Telemetry], list[float]]] = {
    "sim/flightmodel/position/latitude": lambda t: [t["latitude_deg"]],
    "sim/flightmodel/position/longitude": lambda t: [t["longitude_deg"]],
    "sim/flightmodel/position/elevation": lambda t: [t["altitude_ft"] * M_PER_FT],
    "sim/flightmodel/position/y_agl": lambda t: [t["altitude_agl_ft"] * M_PER_FT],
    "sim/flightmodel/position/theta": lambda t: [t["pitch_deg"]],
    "sim/flightmodel/position/phi": lambda t: [t["roll_deg"]],
    "sim/flightmodel/position/psi": lambda t: [t["heading_true_deg"]],
    "sim/flightmodel/position/true_theta": lambda t: [t["pitch_deg"]],
    "sim/flightmodel/position/true_phi": lambda t: [t["roll_deg"]],
    "sim/flightmodel/position/true_psi": lambda t: [t["heading_true_deg"]],
    "sim/flightmodel/position/P": lambda t: [t["roll_rate_dps"]],
    "sim/flightmodel/position/Q": lambda t: [t["pitch_rate_dps"]],
    "sim/flightmodel/position/R": lambda t: [t["yaw_rate_dps"]],
    "sim/flightmodel/position/Prad": lambda t: [math.radians(t["roll_rate_dps"])],
    "sim/flightmodel/position/Qrad": lambda t: [math.radians(t["pitch_rate_dps"])],
    "sim/flightmodel/position/Rrad": lambda t: [math.radians(t["yaw_rate_dps"])],
    # The ground track and the flight path angle over the ground (deg).
    "sim/flightmodel/position/hpath": lambda t: [
        math.degrees(math.atan2(t["velocity_east_fps"], t["velocity_north_fps"])) % 360.0
    ],
    "sim/flightmodel/position/vpath": lambda t: [
        math.degrees(
            math.atan2(
                -t["velocity_down_fps"], math.hypot(t["velocity_north_fps"], t["velocity_east_fps"])
            )
        )
    ],
    # X-Plane's local frame: x east, y up, z south (m/s).
    "sim/flightmodel/position/local_vx": lambda t: [t["velocity_east_fps"] * M_PER_FT],
    "sim/flightmodel/position/local_vy": lambda t: [-t["velocity_down_fps"] * M_PER_FT],
    "sim/flightmodel/position/local_vz": lambda t: [-t["velocity_north_fps"] * M_PER_FT],
    "sim/flightmodel/position/indicated_airspeed": lambda t: [t["airspeed_kcas"]],
    "sim/flightmodel/position/true_airspeed": lambda t: [t["airspeed_ktas"] * MPS_PER_KT],
    "sim/flightmodel/position/groundspeed": lambda t: [t["groundspeed_kts"] * MPS_PER_KT],
    "sim/flightmodel/position/vh_ind_fpm": lambda t: [t["vertical_speed_fpm"]],
    "sim/flightmodel/position/vh_ind": lambda t: [t["vertical_speed_fpm"] * M_PER_FT / 60],
    "sim/flightmodel/position/alpha": lambda t: [t["alpha_deg"]],
    "sim/flightmodel/position/beta": lambda t: [t["beta_deg"]],
    "sim/flightmodel/misc/h_ind": lambda t: [t["altitude_ft"]],
    "sim/flightmodel/forces/g_nrml": lambda t: [t["load_factor"]],
    "sim/flightmodel2/misc/gforce_normal": lambda t: [t["load_factor"]],
    "sim/cockpit2/gauges/indicators/airspeed_kts_pilot": lambda t: [t["airspeed_kcas"]],
    "sim/cockpit2/gauges/indicators/altitude_ft_pilot": lambda t: [t["altitude_ft"]],
    "sim/cockpit2/gauges/indicators/vvi_fpm_pilot": lambda t: [t["vertical_speed_fpm"]],
    "sim/flightmodel/controls/wing1l_ail1def": lambda t: [t["aileron_deg"]],
    "sim/flightmodel/controls/hstab1_elv2def": lambda t: [t["elevator_deg"]],
    "sim/flightmodel/controls/vstab2_rud1def": lambda t: [t["rudder_deg"]],
    "sim/flightmodel2/gear/on_ground": lambda t: [float(t["on_ground"])] * 3,  # three wheels
    "sim/flightmodel/failures/onground_any": lambda t: [float(t["on_ground"])],
    "sim/flightmodel/failures/onground_all": lambda t: [float(t["on_ground"])],
    "sim/flightmodel2/misc/has_crashed": lambda t: [0.0],
    "sim/flightmodel/engine/ENGN_running": lambda t: _engine(float(t["engine_rpm"] > 300.0)),
    "sim/flightmodel/engine/ENGN_thro": lambda t: _engine(t["throttle"]),
    "sim/cockpit2/engine/indicators/engine_speed_rpm": lambda t: _engine(t["engine_rpm"]),
    "sim/flightmodel/engine/ENGN_tacrad": lambda t: _engine(t["engine_rpm"] * math.pi / 30),
    "sim/time/total_running_time_sec": lambda t: [t["time_s"]],
    "sim/time/total_flight_time_sec": lambda t: [t["time_s"]],
    # No flight plan on the bus, so no GPS destination (the gym env reads this every step).
    "sim/cockpit2/radios/indicators/gps_dme_distance_nm": lambda t: [0.0],
    "sim/cockpit/radios/gps_dme_dist_m": lambda t: [0.0],  # nautical miles, despite its name
    "sim/cockpit2/radios/indicators/gps_bearing_deg_mag": lambda t: [0.0],
    "sim/cockpit2/controls/wingsweep_ratio": lambda t: [0.0],  # a C172's wing does not sweep
}
# X-Plane's local frame (x east, y up, z south; metres) around its reference point, which
# X-Plane keeps at the centre of the scenery it has loaded: here the centre of the 1 x 1 deg
# tile aircraft 0 is first seen in, for the adapter's life (flat: sim.units.north_east_m).
LOCAL_DATAREFS = tuple(
    f"sim/flightmodel/position/{name}" for name in ("local_x", "local_y", "local_z")
)
REFERENCE_DATAREFS = ("sim/flightmodel/position/lat_ref", "sim/flightmodel/position/lon_ref")
# Writes that place aircraft 0, as X-Plane moves it when they are written (one DREF datagram
# is one placement): the pose field each sets, from its value.
POSE_DATAREFS: dict[str, tuple[str, Callable[[float], float]]] = {
    **{
        f"sim/flightmodel/position/{prefix}psi": ("heading_deg", lambda v: v % 360.0)
        for prefix in ("", "true_")
    },
    **{f"sim/flightmodel/position/{p}theta": ("pitch_deg", float) for p in ("", "true_")},
    **{f"sim/flightmodel/position/{p}phi": ("roll_deg", float) for p in ("", "true_")},
    "sim/flightmodel/position/local_y": ("altitude_ft", lambda metres: metres / M_PER_FT),
    # The velocity in the local frame (m/s: x east, y up, z south) and the body rates.
    "sim/flightmodel/position/local_vx": ("velocity_east_fps", lambda v: v / M_PER_FT),
    "sim/flightmodel/position/local_vy": ("velocity_down_fps", lambda v: -v / M_PER_FT),
    "sim/flightmodel/position/local_vz": ("velocity_north_fps", lambda v: -v / M_PER_FT),
    **{
        f"sim/flightmodel/position/{axis}{unit}": (f"{rate}_rate_dps", to_deg_s)
        for axis, rate in (("P", "roll"), ("Q", "pitch"), ("R", "yaw"))
        for unit, to_deg_s in (("", float), ("rad", math.degrees))
    },
}
# What a crashed aircraft reads instead (a lockstep flight that ended in a failure), as X-Plane
# shows a crash: on the ground, engine stopped, until the client places it again.
CRASHED_DATAREFS: dict[str, list[float]] = {
    "sim/flightmodel2/misc/has_crashed": [1.0],
    "sim/flightmodel/failures/onground_any": [1.0],
    "sim/flightmodel/failures/onground_all": [1.0],
    "sim/flightmodel2/gear/on_ground": [1.0] * 3,
    "sim/flightmodel/engine/ENGN_running": _engine(0.0),
}
# The requests CTRL carries beyond the four controls, held per aircraft and read back as
# written (index into the held gear handle, flaps, speedbrake); none of them flies: the bus
# carries four controls (fixed gear, no flaps or speedbrake on its C172).
SWITCH_DATAREFS = {
    "sim/cockpit/switches/gear_handle_status": 0,
    "sim/cockpit2/controls/gear_handle_down": 0,
    "sim/flightmodel/controls/flaprqst": 1,
    "sim/cockpit2/controls/flap_ratio": 1,
    "sim/flightmodel/controls/sbrkrqst": 2,
}
HOSTED_SWITCHES = (1.0, 0.0, 0.0)  # gear down (fixed), flaps and speedbrake retracted

# Cockpit settings X-Plane holds for any aircraft and the C172 on the bus has no use for:
# written by DREF, read back as written (their defaults until then).
COCKPIT_DATAREFS: dict[str, tuple[float, ...]] = {
    "sim/cockpit/autopilot/altitude": (0.0,),
    "sim/cockpit2/switches/panel_brightness_ratio": (1.0,) * 4,
    "sim/flightmodel/controls/parkbrake": (0.0,),
    "sim/test/test_float": (0.0,),  # X-Plane's own test dataref (a gym reads it to connect)
}
# The controls (XPC order and units): a write holds them, a read shows them flying.
CONTROL_DATAREFS = {
    "sim/joystick/yoke_pitch_ratio": 0,
    "sim/joystick/yoke_roll_ratio": 1,
    "sim/joystick/yoke_heading_ratio": 2,
    "sim/cockpit2/controls/yoke_pitch_ratio": 0,
    "sim/cockpit2/controls/yoke_roll_ratio": 1,
    "sim/cockpit2/controls/yoke_heading_ratio": 2,
    "sim/flightmodel/engine/ENGN_thro_use": 3,
}
PAUSE_DATAREF = "sim/operation/override/override_planepath"
THROTTLE_DATAREF = "sim/flightmodel/engine/ENGN_thro"
NEUTRAL = (0.0, 0.0, 0.0, 0.5)  # the bridge's neutral action in XPC units: half throttle
_POSE_FIELDS = ("latitude_deg", "longitude_deg", "altitude_ft", "pitch_deg", "roll_deg")
_GETP_FIELDS = (*_POSE_FIELDS, "heading_true_deg")
_POSI = {34: struct.Struct("<4sxBfffffff"), 46: struct.Struct("<4sxBdddffff")}
GETP_SIZES = tuple(sorted(_POSI))  # the GETP reply layouts a server can answer with
_CTRL = struct.Struct("<4sxffffbfBf")  # the 31-byte form; 26 and 27 bytes are its prefixes
_CTRL_VALUES = struct.Struct("<ffffbf")


class Malformed(ValueError):
    """A datagram that is not a valid XPC message."""


class Rejected(ValueError):
    """A valid XPC request the bridge (or the adapter) refuses."""


def _given(value: float) -> bool:
    """False for XPC's "no change" sentinel (-998, as the plugin tests it)."""
    return not -999.1 < value < -997.9


def _finite(*values: float) -> None:
    if not all(math.isfinite(v) for v in values):
        raise Malformed("non-finite value")


def _keep_given(held: list[float], values: list[float]) -> None:
    """Overwrite ``held`` with each value of ``values`` that is not the sentinel."""
    for i, value in enumerate(values):
        if _given(value):
            held[i] = value


def _check_switches(values: list[float]) -> None:
    """Rejected unless a given gear is 0 (up) to 1 (down): GETC and GETP send the handle as a
    byte. Flaps and speedbrake hold any value, as X-Plane's do (NASA's tests write -1.5)."""
    gear = values[0]
    if _given(gear) and not 0.0 <= gear <= 1.0:
        raise Rejected(f"gear {gear} outside 0 (up) .. 1 (down)")


def _switch_write(name: str, value: float) -> list[float]:
    """The switches a DREF write of ``name`` (one of :data:`SWITCH_DATAREFS`) sets."""
    switches = [SENTINEL] * 3
    switches[SWITCH_DATAREFS[name]] = value
    return switches


class _Clients(OrderedDict):
    """A per-client-address table that forgets its oldest entry past :data:`MAX_CLIENTS`, so
    datagrams from ever new ports cannot grow it without bound."""

    def __setitem__(self, key: Any, value: Any) -> None:
        super().__setitem__(key, value)
        self.move_to_end(key)
        if len(self) > MAX_CLIENTS:
            self.popitem(last=False)


TIME_LIMIT = "time_limit"  # the episode_end reason of a truncation (sim.c172), not a crash


@dataclass
class Flight:
    """A hosted aircraft's episode as the adapter sees it. On a lockstep bridge, where the
    client's loop makes time, ``due`` is set by controls and resumes, and the next read or
    pause takes the step; on a real-time bridge the bridge's events end and start it."""

    due: bool = False
    ended: str = ""  # why the episode ended ("" while it flies): the aircraft holds still
    crashed: bool = False  # ended by a failure (not the bridge's episode time limit)


@dataclass
class EmptySlot:
    """An aircraft number the bridge does not host: it keeps what POSI and CTRL write (XPC
    units; the pose as latitude, longitude, altitude m, pitch, roll, heading, gear deploy;
    the switches as :data:`SWITCH_DATAREFS`) and flies none of it, as X-Plane's unused
    multiplayer slots."""

    pose: list[float] = field(default_factory=lambda: [0.0] * 7)
    controls: list[float] = field(default_factory=lambda: [0.0] * 4)
    switches: list[float] = field(default_factory=lambda: [0.0] * 3)


class XpcServer:
    """Serves XPC on ``host:port`` for the instances of ``bridge``; call :meth:`serve`."""

    def __init__(
        self,
        session: zenoh.Session,
        bridge: str | None = None,
        host: str = "127.0.0.1",
        port: int = DEFAULT_PORT,
        getp_size: int = 34,
        sim: str = "c172",
        prefix: str = DEFAULT_PREFIX,
        discover_timeout: float = 5.0,
        seed: int | None = None,
    ) -> None:
        if getp_size not in _POSI:
            raise ValueError(f"GETP replies are 34 or 46 bytes, not {getp_size}")
        self.getp = _POSI[getp_size]
        self.bus = Bus(sim, prefix=prefix, timeout=2.0, session=session)
        try:
            self.info = self.bus.discover([bridge] if bridge else None, discover_timeout)[0]
            self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        except BaseException:
            self.bus.close()
            raise
        try:
            self.sock.bind((host, port))
        except OSError as exc:
            self.sock.close()
            self.bus.close()
            raise ValueError(f"cannot listen on udp {host}:{port}: {exc}") from None
        self.sock.settimeout(0.2)
        self.address = self.sock.getsockname()
        self.keys = self.bus.keys(self.info.bridge)
        self.count = min(self.info.count, MAX_AIRCRAFT)
        self.controls = [list(NEUTRAL) for _ in range(self.count)]
        self.switches = [list(HOSTED_SWITCHES) for _ in range(self.count)]
        self.cockpit = {name: list(values) for name, values in COCKPIT_DATAREFS.items()}
        self.reference: tuple[float, float] | None = None  # of the local frame: lat, lon
        self.paused = [False] * self.count
        self.lockstep = self.info.mode == "lockstep"
        self.flights = [Flight() for _ in range(self.count)]
        self.seed = seed
        self.resets = [0] * self.count  # the episodes this adapter started, per aircraft
        # Each aircraft's telemetry as of its latest move (see _telemetry): None until known.
        self.latest: list[Telemetry | None] = [None] * self.count
        # The state this adapter's last move published, awaited: the states before it are older
        # (real time: a POSI's; lockstep: any move's, whose own reply already gave it).
        self._posed: list[Telemetry | None] = [None] * self.count
        # Controls this adapter held since the latest state that flew them (real time: the
        # bridge flies them from its next tick; lockstep: the next step). Until then X-Plane
        # would already show them, so the reads do; after it, the reads show what flies.
        self._commanded = [False] * self.count
        self._latest_changed = threading.Condition()
        self.reply_ports: dict[tuple[str, int], int] = _Clients()
        self.last_getd: dict[tuple[str, int], list[str]] = _Clients()
        self.empty_slots = {ac: EmptySlot() for ac in range(self.count, MAX_AIRCRAFT)}
        self.counts = {
            "handled": 0,
            "replies": 0,
            "malformed": 0,
            "rejected": 0,
            "unsupported": 0,
            "ignored_drefs": 0,
            "steps": 0,  # lockstep: agent steps the client's loop took
            "state_reads": 0,  # reads answered from the published state, not a query
            "errors": 0,
            "bad_events": 0,  # bus events that did not decode: dropped
        }
        self.last_text = ""
        self.stop = threading.Event()
        self._ctrl = [
            session.declare_publisher(self.keys.instance_verb(i, "ctrl")) for i in range(self.count)
        ]
        self._events = session.declare_subscriber(
            self.keys.instance_verb("*", "event"), self._on_event
        )
        self._states = session.declare_subscriber(self.keys.verb("state"), self._on_states)

    def close(self) -> None:
        self._states.undeclare()
        self._events.undeclare()
        for publisher in self._ctrl:
            publisher.undeclare()
        self.sock.close()
        self.bus.close()

    def _on_event(self, sample: zenoh.Sample) -> None:
        try:
            event = decode(payload_bytes(sample.payload), Event)
        except ProtocolError:
            self.counts["bad_events"] += 1
            return
        if self.lockstep or event.instance >= self.count:
            return  # lockstep: the client's own loop makes its time and ends its episodes
        if event.kind in ("pause", "resume"):
            self.paused[event.instance] = event.kind == "pause"
        elif event.kind == "episode_end":  # the real-time bridge holds the aircraft there
            ended = event.detail or "ended"
            self.flights[event.instance] = Flight(ended=ended, crashed=ended != TIME_LIMIT)
        elif event.kind == "episode_start":
            self.flights[event.instance] = Flight()

    def _on_states(self, sample: zenoh.Sample) -> None:
        try:
            message = decode(payload_bytes(sample.payload), States)
        except ProtocolError:
            self.counts["bad_events"] += 1
            return
        with self._latest_changed:
            for state in message.states:
                ac = state.instance
                if ac >= self.count:
                    continue
                posed = self._posed[ac]
                if posed is not None:
                    if state.telemetry != posed:
                        continue  # put before this adapter's last move
                    self._posed[ac] = None
                self.latest[ac] = state.telemetry  # lockstep: another pilot's move, too
                if not self.lockstep:  # lockstep: only this adapter's own step flies its controls
                    self._commanded[ac] = False
            self._latest_changed.notify_all()

    # -- the loop -------------------------------------------------------------------------------

    def serve(self) -> None:
        """Answer datagrams until :attr:`stop` is set."""
        while not self.stop.is_set():
            try:
                data, source = self.sock.recvfrom(65535)
            except TimeoutError:
                continue
            except OSError:
                if self.stop.is_set():
                    return
                continue  # e.g. ECONNREFUSED from an earlier reply to a closed port
            reply = self.handle(data, source)
            if reply is not None:
                destination = (source[0], self.reply_ports.get(source, source[1]))
                with contextlib.suppress(OSError):
                    self.sock.sendto(reply, destination)
                    self.counts["replies"] += 1

    def handle(self, data: bytes, source: tuple[str, int]) -> bytes | None:
        """The reply to one datagram (or ``None``); every failure is counted, never raised."""
        try:
            if len(data) < 5:
                raise Malformed("shorter than a header")
            header = data[:4].decode("ascii", errors="replace")
            handler = _HANDLERS.get(header)
            if handler is None:
                key = "unsupported" if header in _KNOWN_UNSUPPORTED else "malformed"
                self.counts[key] += 1
                return None
            reply = handler(self, data, source)
        except Malformed:
            self.counts["malformed"] += 1
            return None
        except (Rejected, BridgeRejected, BridgeError, BridgeLost, TimeoutError):
            self.counts["rejected"] += 1
            return None
        except Exception:  # a bug, not bad input: log it and keep serving, as the bridge does
            log.exception("XPC datagram %r from %s failed", data[:64], source)
            self.counts["errors"] += 1
            return None
        self.counts["handled"] += 1
        return reply

    # -- bus calls ------------------------------------------------------------------------------

    def _aircraft(self, ac: int) -> int:
        """``ac`` if the bridge hosts it; else Rejected."""
        if not 0 <= ac < self.count:
            raise Rejected(f"no aircraft {ac}: bridge {self.info.bridge} hosts {self.count}")
        return ac

    def _empty_slot(self, ac: int) -> EmptySlot | None:
        """The empty slot ``ac`` names, ``None`` for a hosted aircraft; Rejected past the
        plugin's slots."""
        if not 0 <= ac < MAX_AIRCRAFT:
            raise Rejected(f"no aircraft {ac}: XPC numbers aircraft 0 to {MAX_AIRCRAFT - 1}")
        return self.empty_slots.get(ac)

    def _query(self, ac: int, verb: str, request: Message, reply_type: type[Message]) -> Any:
        key = self.keys.instance_verb(self._aircraft(ac), verb)
        return self.bus.query_all([(self.info.bridge, key, request)], reply_type)[0]

    def _telemetry(self, ac: int) -> Telemetry:
        """Aircraft ``ac``'s telemetry, as X-Plane's datarefs hold the last frame's values.

        On a lockstep bridge, after the step the client's loop is due: each move of the
        adapter's reads the state it left in the same round trip (:meth:`_move`), and the
        states the bridge publishes for other clients' moves follow. On a real-time bridge: the
        latest state the bridge published; after a POSI, the one it published for the pose (at
        most :data:`STATE_WAIT_S` away: the bridge puts it right after the reply). Until a state is
        known, or if none comes in time, the read asks the bridge: a query, never a stale
        answer."""
        self._aircraft(ac)
        if self.lockstep:
            self._take_due_step(ac)
        wait_s = 0.0 if self.lockstep else STATE_WAIT_S
        with self._latest_changed:
            if self._latest_changed.wait_for(lambda: self.latest[ac] is not None, wait_s):
                self.counts["state_reads"] += 1
                return self.latest[ac]
        telemetry = self._query(ac, "get", GetRequest(), GetReply).values[0]
        with self._latest_changed:
            if self.latest[ac] is None:
                self.latest[ac], self._posed[ac] = telemetry, None
        return telemetry

    def _move(self, ac: int, verb: str, request: Message, reply_type: type[Message]) -> Any:
        """A query that moves aircraft ``ac`` (a step or a POSI), keeping what reads answer
        after it up to date (see :meth:`_telemetry`)."""
        try:
            return self._move_once(ac, verb, request, reply_type)
        except BridgeError as exc:
            if exc.code != "not_reset":
                raise
        self._start_episode(ac)  # none under way: never started, or ended (a crash)
        return self._move_once(ac, verb, request, reply_type)

    def _move_once(self, ac: int, verb: str, request: Message, reply_type: type[Message]) -> Any:
        if self.lockstep:
            reply, telemetry = self._query_then_get(ac, verb, request, reply_type)
            with self._latest_changed:
                if self.latest[ac] != telemetry:  # its state has not come yet: skip older ones
                    self._posed[ac] = telemetry
                self.latest[ac] = telemetry
                if verb == "step":
                    self._commanded[ac] = False
            return reply
        reply = self._query(ac, verb, request, reply_type)
        posed = reply.values[0]
        with self._latest_changed:
            if self.latest[ac] != posed:  # its state has not come yet: await it
                self.latest[ac], self._posed[ac] = None, posed
        return reply

    def _query_then_get(
        self, ac: int, verb: str, request: Message, reply_type: type[Message]
    ) -> tuple[Any, Telemetry]:
        """``verb`` on aircraft ``ac``, then a ``get`` of all its telemetry, in one round trip
        (the bridge serves them in order)."""
        key = self.keys.instance_verb(self._aircraft(ac), verb)
        get_key = self.keys.instance_verb(ac, "get")
        calls = [(self.info.bridge, key, request), (self.info.bridge, get_key, GetRequest())]
        reply, got = self.bus.query_all(calls, [reply_type, GetReply])
        return reply, got.values[0]

    def _start_episode(self, ac: int) -> None:
        """Reset aircraft ``ac``, which has no episode under way (lockstep: never reset; either
        bridge: ended, and held there). The first episode this adapter starts on ``ac`` is
        seeded ``seed + ac``; later ones continue its generator, so a seed fixes them all."""
        seed = None if self.seed is None or self.resets[ac] else self.seed + ac
        self._query(ac, "reset", ResetRequest(seeds=[seed]), ResetReply)
        self.resets[ac] += 1
        self.flights[ac] = Flight(due=self.flights[ac].due)

    def _set_paused(self, ac: int, paused: bool) -> None:
        """SIMU or the pause dataref on hosted aircraft ``ac``. A real-time bridge pauses it; on
        a lockstep bridge a resume makes a step due, and a pause takes it."""
        if not self.lockstep:
            reply = self._query(ac, "pause", PauseRequest(paused=paused), PauseReply)
            self.paused[ac] = reply.paused[0]
            return
        if paused:
            self._take_due_step(ac)
        else:
            self.flights[ac].due = True
        self.paused[ac] = paused

    def _action(self, ac: int) -> list[float]:
        """The held XPC controls of ``ac`` as the bus's action (clipped to [-1, 1])."""
        pitch, roll, yaw, throttle = self.controls[ac]
        return [max(-1.0, min(1.0, a)) for a in (roll, pitch, yaw, 2.0 * throttle - 1.0)]

    def _put_controls(self, ac: int, values: list[float]) -> None:
        """Hold ``values`` (XPC pitch, roll, yaw, throttle; -998 keeps) on aircraft ``ac``:
        put on a real-time bridge; on a lockstep one (the adapter its only pilot), flown by the
        step they make due."""
        slot = self._empty_slot(ac)
        if slot is not None:
            _keep_given(slot.controls, values)
            return
        if not self.lockstep and not self._commanded[ac]:
            # -998 keeps what flies now, which another pilot on the bus may have set.
            self.controls[ac] = self._flown_controls(ac)
        _keep_given(self.controls[ac], values)
        self._commanded[ac] = True
        if self.lockstep:
            self.flights[ac].due = self.flights[ac].due or not self.paused[ac]
        else:
            self._ctrl[ac].put(encode(Control(action=self._action(ac))))

    def _flown_controls(self, ac: int) -> list[float]:
        """Hosted aircraft ``ac``'s controls (XPC pitch, roll, yaw, throttle) as its state shows
        them flying, whoever sent them, or this adapter's own until a state has flown them."""
        if self._commanded[ac]:
            return self.controls[ac]
        t = self._telemetry(ac)
        pitch, yaw = -t["elevator_cmd_norm"], -t["rudder_cmd_norm"]
        return [pitch, t["aileron_cmd_norm"], yaw, t["throttle"]]

    # -- lockstep: the client's loop makes time ---------------------------------------------

    def _take_due_step(self, ac: int) -> None:
        """Move ``ac`` one agent step if one is due and it flies; an episode that ends holds
        the aircraft where it ended (a crash reads as one) until a POSI places it."""
        flight = self.flights[ac]
        due, flight.due = flight.due, False
        if not due or flight.ended:
            return
        request = StepRequest(actions=[self._action(ac)])
        reply = self._move(ac, "step", request, StepReply)
        flight = self.flights[ac]  # a new one if the step had to start an episode
        self.counts["steps"] += 1
        if reply.terminated[0] or reply.truncated[0]:
            info = reply.infos[0]
            flight.ended = info.get("termination_reason") or info.get("truncation_reason", "")
            flight.crashed = bool(reply.terminated[0])
            log.info("xpc: aircraft %d: the episode ended (%s)", ac, flight.ended or "?")

    # -- messages -------------------------------------------------------------------------------

    def _conn(self, data: bytes, source: tuple[str, int]) -> bytes:
        if len(data) != 7:
            raise Malformed("CONN is 7 bytes")
        (port,) = struct.unpack_from("<H", data, 5)
        if port == 0:
            raise Malformed("CONN port 0")
        self.reply_ports[source] = port
        return struct.pack("<4sxB", b"CONF", 0)

    def _simu(self, data: bytes, source: tuple[str, int]) -> None:
        if len(data) != 6:
            raise Malformed("SIMU is 6 bytes")
        value = data[5]
        if value in (0, 1, 2):
            for ac in range(self.count):
                self._set_paused(ac, not self.paused[ac] if value == 2 else value == 1)
        elif 100 <= value < 100 + MAX_AIRCRAFT or 200 <= value < 200 + MAX_AIRCRAFT:
            ac = value % 100
            if self._empty_slot(ac) is None:
                self._set_paused(ac, value < 200)
        else:
            raise Malformed(f"SIMU value {value}")

    def _set_switches(self, ac: int, values: list[float]) -> None:
        """Hold aircraft ``ac``'s gear handle, flaps and speedbrake (:data:`SWITCH_DATAREFS`;
        -998 keeps one); a gear out of range refuses them all."""
        _check_switches(values)
        slot = self._empty_slot(ac)
        _keep_given(self.switches[ac] if slot is None else slot.switches, values)

    def _switches(self, ac: int) -> list[float]:
        slot = self._empty_slot(ac)
        return self.switches[ac] if slot is None else slot.switches

    def _ctrl_message(self, data: bytes, source: tuple[str, int]) -> None:
        if len(data) not in (26, 27, 31):
            raise Malformed("CTRL is 26, 27 or 31 bytes")
        pitch, roll, yaw, throttle, gear, flaps = _CTRL_VALUES.unpack_from(data, 5)
        _finite(pitch, roll, yaw, throttle, flaps)
        speedbrake = struct.unpack_from("<f", data, 27)[0] if len(data) == 31 else SENTINEL
        _finite(speedbrake)
        ac = data[26] if len(data) > 26 else 0
        self._set_switches(ac, [SENTINEL if gear == -1 else float(gear), flaps, speedbrake])
        self._put_controls(ac, [pitch, roll, yaw, throttle])

    def _getc(self, data: bytes, source: tuple[str, int]) -> bytes:
        if len(data) != 6:
            raise Malformed("GETC is 6 bytes")
        ac = data[5]
        slot = self._empty_slot(ac)
        controls = self._flown_controls(ac) if slot is None else slot.controls
        gear, flaps, speedbrake = self._switches(ac)
        return _CTRL.pack(b"CTRL", *controls, int(gear), flaps, ac, speedbrake)

    def _posi(self, data: bytes, source: tuple[str, int]) -> None:
        layout = _POSI.get(len(data))
        if layout is None:
            raise Malformed("POSI is 34 or 46 bytes")
        _, ac, lat, lon, alt_m, pitch, roll, heading, gear = layout.unpack(data)
        _finite(lat, lon, alt_m, pitch, roll, heading, gear)
        if gear >= 0.0:  # the plugin sets the gear handle (and deploys it) from 0 up
            self._set_switches(ac, [gear, SENTINEL, SENTINEL])
        slot = self._empty_slot(ac)
        if slot is not None:
            _keep_given(slot.pose, [lat, lon, alt_m, pitch, roll, heading])
            if gear >= 0.0:
                slot.pose[6] = gear
            return
        # The sentinel is tested on the values as sent, before any conversion: -998 % 360
        # would be a heading of 82 deg.
        pose = {
            name: convert(value)
            for name, value, convert in (
                ("latitude_deg", lat, float),
                ("longitude_deg", lon, float),
                ("altitude_ft", alt_m, lambda metres: metres / M_PER_FT),
                ("pitch_deg", pitch, float),
                ("roll_deg", roll, float),
                ("heading_deg", heading, lambda degrees: degrees % 360.0),
            )
            if _given(value)
        }
        if pose:
            self._place(ac, pose)

    def _place(self, ac: int, pose: dict[str, float]) -> None:
        """Set hosted aircraft ``ac``'s pose; on a lockstep bridge this is how an XPC client
        resets a crashed aircraft (a new episode there)."""
        self._move(ac, "set", SetPoseRequest(**pose), SetPoseReply)
        self.flights[ac] = Flight(due=self.flights[ac].due)

    def _local_reference(self, telemetry: Telemetry) -> tuple[float, float]:
        if self.reference is None:
            self.reference = tuple(
                math.floor(telemetry[f]) + 0.5 for f in ("latitude_deg", "longitude_deg")
            )
        return self.reference

    def _local_position(self, telemetry: Telemetry) -> list[float]:
        """Aircraft 0's X-Plane local x, y, z (m)."""
        north, east = north_east_m(
            *self._local_reference(telemetry), telemetry["latitude_deg"], telemetry["longitude_deg"]
        )
        return [east, telemetry["altitude_ft"] * M_PER_FT, -north]

    def _pose_from_drefs(self, writes: list[tuple[str, tuple[float, ...]]]) -> dict[str, float]:
        """The pose a DREF's position and attitude writes give aircraft 0 (X-Plane's last
        write of a dataref wins); ``{}`` if it writes none."""
        pose = {
            POSE_DATAREFS[n][0]: POSE_DATAREFS[n][1](v[0]) for n, v in writes if n in POSE_DATAREFS
        }
        horizontal = {n: v[0] for n, v in writes if n in (LOCAL_DATAREFS[0], LOCAL_DATAREFS[2])}
        if horizontal:
            telemetry = self._telemetry(0)
            east, _, south = self._local_position(telemetry)
            east = horizontal.get(LOCAL_DATAREFS[0], east)
            south = horizontal.get(LOCAL_DATAREFS[2], south)
            latitude, longitude = lat_lon_at(*self._local_reference(telemetry), -south, east)
            pose |= {"latitude_deg": latitude, "longitude_deg": longitude}
        return pose

    def _getp(self, data: bytes, source: tuple[str, int]) -> bytes:
        if len(data) != 6:
            raise Malformed("GETP is 6 bytes")
        ac = data[5]
        handle = int(self._switches(ac)[0])  # byte 5, as the plugin sends it
        slot = self._empty_slot(ac)
        if slot is not None:
            return self.getp.pack(b"POSI", handle, *slot.pose)
        t = self._telemetry(ac)
        lat, lon, alt_ft, pitch, roll, heading = (t[f] for f in _GETP_FIELDS)
        # The gear deploys 1.0: the C172's is fixed.
        return self.getp.pack(
            b"POSI", handle, lat, lon, alt_ft * M_PER_FT, pitch, roll, heading, 1.0
        )

    def _dref(self, data: bytes, source: tuple[str, int]) -> None:
        writes = list(_rows(data, 5, with_values=True))
        if not writes:
            raise Malformed("DREF without datarefs")
        for name, values in writes:
            _finite(*values)
            if not values:
                raise Malformed(f"DREF {name} without values")
        for name, values in writes:  # all checked before any is written
            if name in SWITCH_DATAREFS:
                _check_switches(_switch_write(name, values[0]))
        pose = self._pose_from_drefs(writes)
        if pose:  # first: a pose the bridge refuses leaves every other write undone too
            self._place(0, pose)
        for name, values in writes:
            if name in POSE_DATAREFS or name in LOCAL_DATAREFS:
                continue
            if name in CONTROL_DATAREFS or name == THROTTLE_DATAREF:
                controls = [SENTINEL] * 4
                controls[CONTROL_DATAREFS.get(name, 3)] = values[0]
                self._put_controls(0, controls)
            elif name == PAUSE_DATAREF:
                for ac, value in enumerate(values[: self.count]):
                    self._set_paused(ac, value != 0.0)
            elif name in SWITCH_DATAREFS:
                self._set_switches(0, _switch_write(name, values[0]))
            elif name in COCKPIT_DATAREFS:
                held = self.cockpit[name]  # X-Plane writes an array from its first element
                held[: len(values)] = values[: len(held)]
            else:
                self.counts["ignored_drefs"] += 1

    def _getd(self, data: bytes, source: tuple[str, int]) -> bytes:
        if len(data) < 6:
            raise Malformed("GETD without a count")
        names = [name for name, _ in _rows(data, 6, with_values=False)]
        if len(names) != data[5]:
            raise Malformed(f"GETD says {data[5]} datarefs, has {len(names)}")
        if not names:  # the plugin's "repeat my last request"
            names = self.last_getd.get(source)
            if names is None:
                raise Rejected("GETD repeat before any GETD from this client")
        self.last_getd[source] = names
        reads_state = any(
            n in DATAREFS or n in LOCAL_DATAREFS or n in REFERENCE_DATAREFS for n in names
        )
        telemetry = self._telemetry(0) if reads_state else {}
        rows = [self._dataref(name, telemetry) for name in names]
        reply = bytearray(struct.pack("<4sxB", b"RESP", len(rows)))
        for row in rows:
            reply += struct.pack(f"<B{len(row)}f", len(row), *row)
        return bytes(reply)

    def _dataref(self, name: str, telemetry: Telemetry) -> list[float]:
        if self.flights[0].crashed and name in CRASHED_DATAREFS:
            return CRASHED_DATAREFS[name]
        if name == THROTTLE_DATAREF and self._commanded[0]:
            return _engine(self.controls[0][3])
        if name in CONTROL_DATAREFS:
            return [self._flown_controls(0)[CONTROL_DATAREFS[name]]]
        if name in DATAREFS:
            return [float(v) for v in DATAREFS[name](telemetry)]
        if name in LOCAL_DATAREFS:
            return [self._local_position(telemetry)[LOCAL_DATAREFS.index(name)]]
        if name in REFERENCE_DATAREFS:
            return [self._local_reference(telemetry)[REFERENCE_DATAREFS.index(name)]]
        if name in SWITCH_DATAREFS:
            return [self.switches[0][SWITCH_DATAREFS[name]]]
        if name in COCKPIT_DATAREFS:
            return list(self.cockpit[name])
        if name == PAUSE_DATAREF:
            return [float(p) for p in self.paused] + [0.0] * (MAX_AIRCRAFT - self.count)
        return []  # unknown: an empty row, as the plugin answers

    def _text(self, data: bytes, source: tuple[str, int]) -> None:
        if len(data) < 14 or len(data) != 14 + data[13]:
            raise Malformed("TEXT length")
        self.last_text = data[14:].decode("utf-8", errors="replace")


def _rows(data: bytes, offset: int, with_values: bool):
    """The ``(name, values)`` rows of a DREF (``with_values``) or GETD body from ``offset``;
    the body must end exactly on a row."""
    while offset < len(data):
        size = data[offset]
        name_bytes = data[offset + 1 : offset + 1 + size]
        offset += 1 + size
        if size == 0 or len(name_bytes) != size:
            raise Malformed("bad dataref name")
        try:
            name = name_bytes.decode("ascii")
        except UnicodeDecodeError:
            raise Malformed("dataref name is not ASCII") from None
        values: tuple[float, ...] = ()
        if with_values:
            if offset >= len(data):
                raise Malformed(f"DREF {name} without a value count")
            count = data[offset]
            end = offset + 1 + 4 * count
            if end > len(data):
                raise Malformed(f"DREF {name} truncated")
            values = struct.unpack_from(f"<{count}f", data, offset + 1)
            offset = end
        yield name, values


_HANDLERS: dict[str, Callable[[XpcServer, bytes, tuple[str, int]], bytes | None]] = {
    "CONN": XpcServer._conn,
    "SIMU": XpcServer._simu,
    "CTRL": XpcServer._ctrl_message,
    "GETC": XpcServer._getc,
    "POSI": XpcServer._posi,
    "GETP": XpcServer._getp,
    "DREF": XpcServer._dref,
    "GETD": XpcServer._getd,
    "TEXT": XpcServer._text,
}
# Valid XPC (or X-Plane) messages this adapter does not act on: counted, not malformed.
_KNOWN_UNSUPPORTED = frozenset(
    {"DATA", "VIEW", "WYPT", "COMM", "GETT", "POST", "DSEL", "USEL", "DCOC", "UCOC", "MOUS"}
    | {"CHAR", "MENU", "SOUN", "FAIL", "RECO", "PAPT", "VEHN", "VEH1", "VEHA", "GSET"}
    | {"OBJN", "OBJL", "ISET", "BOAT"}
)
