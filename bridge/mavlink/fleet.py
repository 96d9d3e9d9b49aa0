"""The aircraft on the bus as MAVLink vehicles: each instance of every bridge (a liveliness
token ``<prefix>/<sim>/B/i``) is one :class:`Vehicle`, with its own system id, the telemetry of
its bridge's ``States``, its pause state and the autopilot flying it (from ``AgentStatus``).
A vehicle takes telemetry only if every field its streamed messages are made of is a number
their fields can carry (:data:`TELEMETRY_RANGES`); otherwise it keeps what it had.

:class:`Fleet` is the adapter's side of the bus: what comes in (tokens, ``States``, events,
agent status) and what the services put on it (a pause, an autopilot's target). Whatever
comes in that cannot be used is handed to its ``reject`` callback and dropped.
"""

from __future__ import annotations

import queue
import time
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from typing import Any

import msgspec
import zenoh

from bridge.bus import BridgeError, Bus
from bridge.mavlink.dialect import mav
from bridge.protocol import (
    AgentKeys,
    AgentNavigate,
    AgentStatus,
    AgentTarget,
    Event,
    GetReply,
    GetRequest,
    Keys,
    MissionItem,
    NavigationMode,
    PauseReply,
    PauseRequest,
    States,
    decode,
    encode,
    home_below,
    payload_bytes,
)
from sim.units import M_PER_FT

# HEARTBEAT custom_mode values, ArduPlane's numbers, so that ground stations that read a fixed
# wing's modes from ArduPlane's table (MAVProxy's ``mode auto``) name and send them: the policy
# holding its heading and altitude targets is ArduPlane's CRUISE. Paused has no ArduPlane mode:
# its number lies outside the table (MAVProxy shows "Mode(100)").
MODE_MANUAL, MODE_AUTOPILOT, MODE_PAUSED = 0, 7, 100
MODE_AUTO, MODE_RTL, MODE_LOITER, MODE_GUIDED = 10, 11, 12, 15
MODE_NAMES = {
    MODE_MANUAL: "manual",
    MODE_AUTOPILOT: "autopilot",
    MODE_PAUSED: "paused",
    MODE_AUTO: "auto",
    MODE_RTL: "rtl",
    MODE_LOITER: "loiter",
    MODE_GUIDED: "guided",
}
# The autopilot's navigation mode (AgentStatus.navigation) each flying mode is.
NAVIGATION_MODES: dict[int, NavigationMode] = {
    MODE_MANUAL: "manual",
    MODE_AUTOPILOT: "hold",
    MODE_AUTO: "auto",
    MODE_RTL: "rtl",
    MODE_LOITER: "loiter",
    MODE_GUIDED: "guided",
}
FLYING_MODES = {navigation: mode for mode, navigation in NAVIGATION_MODES.items()}
# Frames of an altitude: relative to home, or above mean sea level.
RELATIVE_FRAMES = {mav.MAV_FRAME_GLOBAL_RELATIVE_ALT, mav.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT}
AMSL_FRAMES = {mav.MAV_FRAME_GLOBAL, mav.MAV_FRAME_GLOBAL_INT}
AGENT_LOST_S = 3.0  # an autopilot silent this long no longer flies its aircraft
TELEMETRY_RETRY_S = 1.0  # a vehicle whose bridge did not answer its get asks again this often
# The telemetry the streamed messages are made of, and the values their fields carry: a
# position, an altitude whose millimetres (above sea level and above home) fit an int32, a
# ground speed that is not negative (a uint16 once clamped); the rest go to float32 fields or
# are clamped, so any value that means something fits.
_ANY = (-1e6, 1e6)
TELEMETRY_RANGES: dict[str, tuple[float, float]] = {
    "latitude_deg": (-90.0, 90.0),
    "longitude_deg": (-180.0, 180.0),
    "altitude_ft": (-3e6, 3e6),
    "altitude_agl_ft": (-3e6, 3e6),
    "groundspeed_kts": (0.0, 1e6),
    **dict.fromkeys(
        (
            "heading_true_deg",
            "roll_deg",
            "pitch_deg",
            "roll_rate_dps",
            "pitch_rate_dps",
            "yaw_rate_dps",
            "velocity_north_fps",
            "velocity_east_fps",
            "velocity_down_fps",
            "airspeed_kcas",
            "vertical_speed_fpm",
            "throttle",
        ),
        _ANY,
    ),
}
Rejector = Callable[[str, Exception], None]  # what could not be used (a key), and why


class FrameError(ValueError):
    """An altitude frame that is neither above mean sea level nor relative to home."""


def guided_command(
    latitude_deg: float, longitude_deg: float, altitude_ft: float | None = None
) -> AgentNavigate:
    """GUIDED to a point (then circling it), checked as the bus checks it: ``ValueError``
    (msgspec's ``ValidationError``) for a point or altitude out of range."""
    fields = {"mode": "guided", "latitude_deg": latitude_deg, "longitude_deg": longitude_deg}
    if altitude_ft is not None:
        fields["altitude_ft"] = altitude_ft
    return msgspec.convert(fields, AgentNavigate)


def check_telemetry(telemetry: Mapping[str, Any]) -> str | None:
    """The reason ``telemetry`` cannot make a vehicle's messages, or ``None``."""
    for name, (low, high) in TELEMETRY_RANGES.items():
        value = telemetry.get(name)
        if isinstance(value, bool) or not isinstance(value, int | float):
            return f"{name} is {type(value).__name__}, not a number"
        if not low <= value <= high:  # NaN too
            return f"{name} {value!r} outside {low:g}..{high:g}"
    return None


@dataclass
class Vehicle:
    """One aircraft on the bus as a MAVLink system."""

    sysid: int
    bridge: str
    instance: int
    telemetry: dict[str, Any] = field(default_factory=dict)
    episode: int = -1
    paused: bool = False
    home: tuple[float, float, float] | None = None  # lat, lon, terrain ft (AMSL)
    intervals: dict[int, float] = field(default_factory=dict)  # stream intervals by message id
    due: dict[int, float] = field(default_factory=dict)
    seq: int = 0  # the next MAVLink sequence number
    fetch_due: float = 0.0  # when to ask its bridge for the telemetry, while it has none
    notices: list[tuple[int, str]] = field(default_factory=list)  # STATUSTEXTs to send
    reached: list[int] = field(default_factory=list)  # mission items reached, to announce
    reached_seen: int = 0  # the autopilot's count of items reached, as last announced
    upload: Any = None  # a mission upload under way (bridge.mavlink.missions)

    def altitude_ft(self, altitude_m: float, frame: int) -> float:
        """An altitude in MAVLink ``frame`` as feet above mean sea level: :class:`FrameError`
        for a frame neither AMSL nor relative, ``ValueError`` for a relative one before home
        is known."""
        if frame in RELATIVE_FRAMES:
            if self.home is None:
                raise ValueError("no home position yet")
            return altitude_m / M_PER_FT + self.home[2]
        if frame in AMSL_FRAMES:
            return altitude_m / M_PER_FT
        raise FrameError(f"altitude frame {frame}: use 0 or 5 (AMSL), 3 or 6 (relative)")

    def update(self, telemetry: dict[str, Any], episode: int | None = None) -> None:
        """Take ``telemetry`` (of ``episode``, if known); raise ``ValueError``, keeping the
        telemetry it had, if it fails :func:`check_telemetry`."""
        reason = check_telemetry(telemetry)
        if reason is not None:
            raise ValueError(reason)
        self.telemetry = telemetry
        if episode is not None and episode != self.episode:
            self.episode, self.home = episode, None
        if self.home is None:
            self.home = home_below(telemetry)


class Fleet:
    """The vehicles of the ``sim`` aircraft on ``session``, each streaming ``intervals`` (seconds
    by message id) until a GCS changes them.

    Zenoh callbacks only queue what they receive; the thread that owns the vehicles applies it
    with :meth:`drain`. A sample or answer that cannot be used goes to ``reject``, with its key.
    """

    def __init__(
        self,
        session: zenoh.Session,
        sim: str,
        prefix: str,
        intervals: Mapping[int, float],
        reject: Rejector,
    ) -> None:
        self.session, self.sim, self.prefix = session, sim, prefix
        self._reject = reject
        self._intervals = dict(intervals)
        self.vehicles: dict[tuple[str, int], Vehicle] = {}
        self._sysids: dict[tuple[str, int], int] = {}
        self._agents: dict[tuple[str, int], tuple[AgentStatus, float]] = {}
        self._live_agents: set[str] = set()
        self.missions: dict[str, list[MissionItem]] = {}  # the last mission put, by agent
        self._inbox: queue.SimpleQueue[tuple[str, zenoh.Sample]] = queue.SimpleQueue()
        self._intake: dict[str, Callable[[zenoh.Sample], None]] = {
            "token": self._on_token,
            "agent": self._on_agent,
            "state": self._on_state,
            "event": self._on_event,
            "status": self._on_status,
            "navigate": self._on_navigate,
        }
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
            session.declare_subscriber(agents.navigate, lambda s: self._inbox.put(("navigate", s))),
        ]

    def close(self) -> None:
        for entity in self._declared:
            entity.undeclare()
        self.bus.close()

    # -- what comes in --------------------------------------------------------------------------

    def drain(self) -> None:
        """Apply what the bus has delivered; reject each sample that cannot be used."""
        items = []
        while not self._inbox.empty():
            items.append(self._inbox.get())
        # Instances that appear together get their system ids in (bridge, index) order.
        items.sort(key=lambda item: str(item[1].key_expr) if item[0] == "token" else "~")
        for kind, sample in items:
            try:
                self._intake[kind](sample)
            except Exception as exc:  # any peer may put anything: it must not stop the adapter
                self._reject(str(sample.key_expr), exc)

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
        vehicle = Vehicle(sysid, *key, intervals=dict(self._intervals))
        vehicle.due = {msg_id: time.monotonic() for msg_id in vehicle.intervals}
        self.vehicles[key] = vehicle  # its telemetry is fetched before the loop serves it

    def fetch_missing_telemetry(self) -> None:
        """One ``get`` for each vehicle that has no telemetry and is due (a new one at once),
        all sent together; a vehicle that gets no answer (its bridge was too busy, or gone)
        asks again after :data:`TELEMETRY_RETRY_S`."""
        now = time.monotonic()
        missing = [v for v in self.vehicles.values() if not v.telemetry and v.fetch_due <= now]
        if not missing:
            return
        calls = [(v.bridge, self._instance_key(v, "get"), GetRequest()) for v in missing]
        replies = self.bus.query_all(calls, GetReply, return_exceptions=True)
        retry = time.monotonic() + TELEMETRY_RETRY_S
        for (_, key, _), vehicle, reply in zip(calls, missing, replies, strict=True):
            if isinstance(reply, BridgeError):  # it answered, with what no bridge sends
                self._reject(key, reply)
            elif isinstance(reply, GetReply) and reply.values and reply.values[0]:
                try:
                    vehicle.update(reply.values[0])
                except ValueError as exc:
                    self._reject(key, exc)
            if not vehicle.telemetry:
                vehicle.fetch_due = retry

    def _on_state(self, sample: zenoh.Sample) -> None:
        """Apply each usable ``State``; then raise if one was not (the sample counts once)."""
        unusable: list[str] = []
        for state in decode(payload_bytes(sample.payload), States).states:
            vehicle = self.vehicles.get((state.bridge, state.instance))
            if vehicle is None:
                continue
            try:
                vehicle.update(state.telemetry, state.episode)
            except ValueError as exc:
                unusable.append(f"{state.bridge}/{state.instance}: {exc}")
                continue
            vehicle.paused = state.paused
        if unusable:
            raise ValueError(f"{len(unusable)} unusable telemetry, first {unusable[0]}")

    def _on_event(self, sample: zenoh.Sample) -> None:
        event = decode(payload_bytes(sample.payload), Event)
        vehicle = self.vehicles.get((event.bridge, event.instance))
        if vehicle is None:
            return
        if event.kind in ("pause", "resume"):
            vehicle.paused = event.kind == "pause"
        elif event.kind == "episode_end":
            vehicle.notices.append(
                (mav.MAV_SEVERITY_WARNING, f"episode {event.episode} ended: {event.detail}")
            )

    def _on_status(self, sample: zenoh.Sample) -> None:
        status = decode(payload_bytes(sample.payload), AgentStatus)
        key = (status.bridge, status.instance)
        self._agents[key] = (status, time.monotonic())
        vehicle = self.vehicles.get(key)
        if vehicle is None:
            return
        if status.mission_reached < vehicle.reached_seen:  # a new mission: counts start again
            vehicle.reached_seen = 0
        if status.mission_reached > vehicle.reached_seen and status.last_reached is not None:
            vehicle.reached.append(status.last_reached)
        vehicle.reached_seen = status.mission_reached

    def _on_navigate(self, sample: zenoh.Sample) -> None:
        command = decode(payload_bytes(sample.payload), AgentNavigate)
        if command.mission is not None:
            agent = str(sample.key_expr).split("/")[-2]
            self.missions[agent] = list(command.mission)

    def _on_agent(self, sample: zenoh.Sample) -> None:
        name = str(sample.key_expr).rsplit("/", 1)[-1]
        if sample.kind == zenoh.SampleKind.DELETE:
            self._live_agents.discard(name)
        else:
            self._live_agents.add(name)

    # -- what the services ask ------------------------------------------------------------------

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
        agent = self.agent_of(vehicle)
        return MODE_MANUAL if agent is None else FLYING_MODES[agent.navigation]

    def mission_of(self, vehicle: Vehicle) -> list[MissionItem]:
        """The mission last put for the autopilot flying ``vehicle`` (none without one)."""
        agent = self.agent_of(vehicle)
        return [] if agent is None else self.missions.get(agent.agent, [])

    def navigate(self, vehicle: Vehicle, command: AgentNavigate) -> str | None:
        """Put ``command`` on the navigate key of the autopilot flying ``vehicle``; the reason
        it cannot be, or ``None``."""
        agent = self.agent_of(vehicle)
        if agent is None:
            return "no autopilot flies this aircraft"
        self.session.put(AgentKeys(agent.agent, self.prefix).navigate, encode(command))
        if command.mission is not None:
            self.missions[agent.agent] = list(command.mission)
        return None

    def set_mission_current(self, vehicle: Vehicle, seq: int) -> str | None:
        """Fly the mission on from MAVLink's item ``seq`` (1 is the first after home); the
        reason it cannot, or ``None``."""
        count = len(self.mission_of(vehicle))
        if not 1 <= seq <= count:
            return f"set current: no item {seq} (1..{count})"
        return self.navigate(vehicle, AgentNavigate(current=seq - 1))

    def retarget(self, vehicle: Vehicle, target: dict[str, float]) -> str | None:
        """Put ``target`` on the target key of the autopilot flying ``vehicle``; the reason
        it cannot be, or ``None``."""
        agent = self.agent_of(vehicle)
        if agent is None:
            return "no autopilot flies this aircraft"
        self.session.put(AgentKeys(agent.agent, self.prefix).target, encode(AgentTarget(**target)))
        vehicle.telemetry = {**vehicle.telemetry, **{f"target_{k}": v for k, v in target.items()}}
        return None

    def pause(self, vehicle: Vehicle, paused: bool) -> bool:
        """Pause or release ``vehicle``'s aircraft on its bridge; False if it did not answer."""
        request = PauseRequest(paused=paused)
        key = self._instance_key(vehicle, "pause")
        reply = self.bus.query_all([(vehicle.bridge, key, request)], PauseReply, True)[0]
        if not isinstance(reply, PauseReply):
            return False
        vehicle.paused = reply.paused[0]
        return True

    def _instance_key(self, vehicle: Vehicle, verb: str) -> str:
        return Keys(self.sim, vehicle.bridge, self.prefix).instance_verb(vehicle.instance, verb)
