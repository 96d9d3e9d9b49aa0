"""Foxglove well-known messages derived from the bus, so Foxglove Studio shows a flight with no
setup: a ``foxglove.LocationFix`` per aircraft (Map panel), a ``foxglove.FrameTransform`` and a
simple ``foxglove.SceneUpdate`` model per aircraft (3D panel), and ``foxglove.Log`` for events.

The messages are :class:`msgspec.Struct` types named after Foxglove's schemas; their JSON
Schemas, written into each recording, are generated from these Structs (:func:`schema_of`) with
Foxglove's titles and no ``$ref`` (Foxglove resolves internal references, but the inlined form is
the shape of Foxglove's own published files). Foxglove recognises a well-known type by the
schema *name* alone, which is exactly ``foxglove.<Type>``. The tests validate every derived
message against Foxglove's published schema files (``tests/data/foxglove``).

Frames: ``map`` is East-North-Up with its origin at sea level below the first position the
recording sees; each aircraft is the frame ``<sim>/<bridge>/<i>``, x forward, y left, z up.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Annotated, Any

import msgspec
from msgspec import Meta, Struct

from bridge.protocol import Event, Message, State, States
from sim.units import M_PER_FT, north_east_m

MAP_FRAME = "map"
LOG_TOPIC = "foxglove/log"

LOG_INFO, LOG_WARNING, LOG_ERROR = 2, 3, 4
# Episode ends that are a crash (ERROR) or another failure (WARNING); the time limit is INFO.
CRASHES = frozenset({"ground_contact"})


class Time(Struct):
    sec: Annotated[int, Meta(ge=0)]
    nsec: Annotated[int, Meta(ge=0, le=999_999_999)]

    @classmethod
    def from_ns(cls, ns: int) -> Time:
        return cls(sec=ns // 1_000_000_000, nsec=ns % 1_000_000_000)


class Duration(Struct):
    sec: int
    nsec: Annotated[int, Meta(ge=0, le=999_999_999)]


class Vector3(Struct):
    x: float
    y: float
    z: float


class Quaternion(Struct):
    x: float
    y: float
    z: float
    w: float


class Pose(Struct):
    position: Vector3
    orientation: Quaternion


class Color(Struct):
    r: float
    g: float
    b: float
    a: float


class KeyValuePair(Struct):
    key: str
    value: str


class LocationFix(Struct):
    timestamp: Time
    frame_id: str
    latitude: float
    longitude: float
    altitude: float  # metres
    position_covariance: Annotated[list[float], Meta(min_length=9, max_length=9)]
    position_covariance_type: Annotated[int, Meta(ge=0, le=3)]  # 0 = unknown
    heading: float  # radians, clockwise from north
    velocity: Vector3  # ENU, m/s
    color: Color
    metadata: list[KeyValuePair]


class FrameTransform(Struct):
    timestamp: Time
    parent_frame_id: str
    child_frame_id: str
    translation: Vector3
    rotation: Quaternion


class CubePrimitive(Struct):
    pose: Pose
    size: Vector3
    color: Color


class TextPrimitive(Struct):
    pose: Pose
    billboard: bool
    font_size: float
    scale_invariant: bool
    color: Color
    text: str


class SceneEntity(Struct):
    timestamp: Time
    frame_id: str
    id: str
    lifetime: Duration
    frame_locked: bool
    metadata: list[KeyValuePair]
    arrows: list[Any]
    cubes: list[CubePrimitive]
    spheres: list[Any]
    cylinders: list[Any]
    lines: list[Any]
    triangles: list[Any]
    texts: list[TextPrimitive]
    models: list[Any]


class SceneEntityDeletion(Struct):
    timestamp: Time
    type: Annotated[int, Meta(ge=0, le=1)]
    id: str


class SceneUpdate(Struct):
    deletions: list[SceneEntityDeletion]
    entities: list[SceneEntity]


class Log(Struct):
    timestamp: Time
    level: Annotated[int, Meta(ge=0, le=5)]  # 2 INFO, 3 WARNING, 4 ERROR
    message: str
    name: str
    file: str
    line: Annotated[int, Meta(ge=0)]


WELL_KNOWN = (LocationFix, FrameTransform, SceneUpdate, Log)
_TITLES = {"Time": "time", "Duration": "duration"}


def schema_name(message_type: type[Struct]) -> str:
    return f"foxglove.{message_type.__name__}"


def schema_of(message_type: type[Struct]) -> dict[str, Any]:
    """The JSON Schema of one well-known type, ``$ref``-free, titled as Foxglove titles it."""
    generated = msgspec.json.schema(message_type)
    defs = generated.get("$defs", {})

    def inline(node: Any) -> Any:
        if isinstance(node, list):
            return [inline(item) for item in node]
        if not isinstance(node, dict):
            return node
        if "$ref" in node:
            name = node["$ref"].rsplit("/", 1)[-1]
            return {**inline(defs[name]), "title": _TITLES.get(name, f"foxglove.{name}")}
        return {key: inline(value) for key, value in node.items() if key != "$defs"}

    return inline(generated)


_encoder = msgspec.json.Encoder()


@dataclass(frozen=True)
class Derived:
    """One well-known message to write beside the raw channels."""

    topic: str
    type: type[Struct]
    data: bytes
    publish_time: int


def aircraft_of(key: str) -> str:
    """``<sim>/<bridge>/<i>`` of an instance key ``<prefix>/<sim>/<bridge>/<i>/<leaf>``."""
    return "/".join(key.split("/")[-4:-1])


def aircraft_of_state(key: str, state: State) -> str:
    """``<sim>/<bridge>/<i>`` of a ``State`` that came in a ``States`` message on the bridge key
    ``<prefix>/<sim>/<bridge>/state``."""
    return "/".join([*key.split("/")[-3:-1], str(state.instance)])


def orientation(heading_deg: float, pitch_deg: float, roll_deg: float) -> Quaternion:
    """The attitude as a quaternion of the aircraft's x-forward, y-left, z-up frame in ENU:
    yaw (counter-clockwise from east), then pitch (nose up), then roll (right wing down)."""
    yaw = math.radians(90.0 - heading_deg)
    pitch = -math.radians(pitch_deg)  # nose up is a negative turn about the left-pointing y
    roll = math.radians(roll_deg)
    cy, sy = math.cos(yaw / 2), math.sin(yaw / 2)
    cp, sp = math.cos(pitch / 2), math.sin(pitch / 2)
    cr, sr = math.cos(roll / 2), math.sin(roll / 2)
    return Quaternion(
        x=sr * cp * cy - cr * sp * sy,
        y=cr * sp * cy + sr * cp * sy,
        z=cr * cp * sy - sr * sp * cy,
        w=cr * cp * cy + sr * sp * sy,
    )


_IDENTITY = Quaternion(x=0.0, y=0.0, z=0.0, w=1.0)
_PALETTE = (
    Color(r=0.12, g=0.47, b=0.71, a=1.0),
    Color(r=1.0, g=0.5, b=0.05, a=1.0),
    Color(r=0.17, g=0.63, b=0.17, a=1.0),
    Color(r=0.84, g=0.15, b=0.16, a=1.0),
)
# A C172 of boxes in its own frame (metres): fuselage, wing, tailplane, fin.
_MODEL = (
    ((0.0, 0.0, 0.0), (8.3, 1.1, 1.4)),
    ((0.6, 0.0, 0.75), (1.5, 11.0, 0.15)),
    ((-3.9, 0.0, 0.1), (0.9, 3.4, 0.1)),
    ((-3.9, 0.0, 0.8), (1.1, 0.1, 1.4)),
)


def _cube(centre: tuple[float, ...], size: tuple[float, ...], color: Color) -> CubePrimitive:
    return CubePrimitive(
        pose=Pose(position=Vector3(*centre), orientation=_IDENTITY),
        size=Vector3(*size),
        color=color,
    )


def _everything(topic: str) -> bool:
    return True


@dataclass
class _Aircraft:
    name: str
    color: Color
    last_fix_s: float | None = None  # simulated time of the last fix
    last_fix_ns: int = 0  # and its stamp_ns
    last_scene_ns: int | None = None

    def topic(self, leaf: str) -> str:
        """``foxglove/<sim>/<bridge>/<i>/<leaf>``: the aircraft's ``location``,
        ``transform`` or ``scene``."""
        return f"foxglove/{self.name}/{leaf}"


@dataclass
class Deriver:
    """Turns raw ``States`` and ``Event`` payloads into well-known messages.

    Location and transform go out at most ``hz`` times per simulated second per aircraft (by
    the telemetry's ``time_s``, or the message's ``stamp_ns`` without it), so a lockstep flight
    that runs far faster than real time keeps its track, and at most ``budget_hz`` times per
    second of ``stamp_ns`` over all aircraft (shared evenly), so lockstep training at
    thousands of steps a second does not pay for a view nobody can follow at that speed (500 a
    second: 31 a second for each of 16 aircraft; these fixes were a third of a recorder's CPU
    time at 2000 while 16 aircraft trained at 3000 steps a second). The
    first state of an episode always gets its fix. The scene model goes out once a second of
    ``stamp_ns``; events always. The result depends on the payloads and their order only, so a
    replayed stream derives the same messages.
    """

    hz: float = 10.0
    budget_hz: float = 500.0
    origin: tuple[float, float] | None = None  # latitude, longitude of the map frame's origin
    _aircraft: dict[str, _Aircraft] = field(default_factory=dict)
    _names: dict[tuple[str, int], str] = field(default_factory=dict)  # aircraft_of_state's

    def _fix_due(self, craft: _Aircraft, clock: float, now: int) -> bool:
        last = craft.last_fix_s
        if last is not None and clock >= last:  # (a clock going back is a new episode)
            if clock - last < 1.0 / self.hz - 1e-6:
                return False
            if now - craft.last_fix_ns < len(self._aircraft) * 1e9 / self.budget_hz:
                return False
        craft.last_fix_s, craft.last_fix_ns = clock, now
        return True

    def derive(
        self, key: str, message: Message, wanted: Callable[[str], bool] | None = None
    ) -> list[Derived]:
        """What a bus message on ``key`` derives: a ``States``' aircraft, an ``Event``'s log
        line; nothing for the other messages. With ``wanted``, an aircraft's messages only on
        the topics it accepts (a live server's watched ones): a fix nobody watches costs no
        encoding, and the timing of the fixes stays what it is without it."""
        if isinstance(message, States):
            return self.states(key, message, wanted)
        if isinstance(message, Event):
            return self.event(key, message)
        return []

    def states(
        self, key: str, message: States, wanted: Callable[[str], bool] | None = None
    ) -> list[Derived]:
        """What the ``States`` message on ``key`` derives, aircraft by aircraft."""
        return [d for state in message.states for d in self.state(key, state, wanted)]

    def state(
        self, key: str, state: State, wanted: Callable[[str], bool] | None = None
    ) -> list[Derived]:
        """What one ``State`` of the ``States`` message on ``key`` derives."""
        t = state.telemetry
        name = self._names.get((key, state.instance))
        if name is None:
            name = self._names[key, state.instance] = aircraft_of_state(key, state)
        craft = self._aircraft.get(name)
        if craft is None:
            if "latitude_deg" not in t:
                return []  # not a sim with a position
            craft = self._aircraft[name] = _Aircraft(name, _PALETTE[len(self._aircraft) % 4])
        now = state.stamp_ns
        out: list[Derived] = []
        wants = wanted or _everything
        if craft.last_scene_ns is None or now - craft.last_scene_ns >= 1_000_000_000:
            craft.last_scene_ns = now
            if wants(craft.topic("scene")):
                out.append(self._scene(craft, now))
        clock = t.get("time_s")
        clock = float(clock) if isinstance(clock, int | float) else now / 1e9
        if not self._fix_due(craft, clock, now):
            return out
        location, transform = craft.topic("location"), craft.topic("transform")
        want_location, want_transform = wants(location), wants(transform)
        if not (want_location or want_transform):
            return out
        try:
            lat, lon = float(t["latitude_deg"]), float(t["longitude_deg"])
            alt_m = float(t["altitude_ft"]) * M_PER_FT
            heading = float(t["heading_true_deg"])
            pitch, roll = float(t["pitch_deg"]), float(t["roll_deg"])
        except (KeyError, TypeError, ValueError):
            return out
        if self.origin is None:
            self.origin = (lat, lon)
        stamp = Time.from_ns(now)
        fps = M_PER_FT
        velocity = Vector3(
            x=float(t.get("velocity_east_fps", 0.0)) * fps,
            y=float(t.get("velocity_north_fps", 0.0)) * fps,
            z=-float(t.get("velocity_down_fps", 0.0)) * fps,
        )
        fix = LocationFix(
            timestamp=stamp,
            frame_id=name,
            latitude=lat,
            longitude=lon,
            altitude=alt_m,
            position_covariance=[0.0] * 9,
            position_covariance_type=0,
            heading=math.radians(heading % 360.0),
            velocity=velocity,
            color=craft.color,
            metadata=[
                KeyValuePair(key="episode", value=str(state.episode)),
                KeyValuePair(key="step", value=str(state.step)),
            ],
        )
        lat0, lon0 = self.origin
        north, east = north_east_m(lat0, lon0, lat, lon)
        frame = FrameTransform(
            timestamp=stamp,
            parent_frame_id=MAP_FRAME,
            child_frame_id=name,
            translation=Vector3(x=east, y=north, z=alt_m),
            rotation=orientation(heading, pitch, roll),
        )
        if want_location:
            out.append(Derived(location, LocationFix, _encoder.encode(fix), now))
        if want_transform:
            out.append(Derived(transform, FrameTransform, _encoder.encode(frame), now))
        return out

    def _scene(self, craft: _Aircraft, now: int) -> Derived:
        name, color = craft.name, craft.color
        label = TextPrimitive(
            pose=Pose(position=Vector3(x=0.0, y=0.0, z=2.5), orientation=_IDENTITY),
            billboard=True,
            font_size=14.0,
            scale_invariant=True,
            color=color,
            text=name,
        )
        entity = SceneEntity(
            timestamp=Time.from_ns(now),
            frame_id=name,
            id=name,
            lifetime=Duration(sec=0, nsec=0),  # until replaced
            frame_locked=True,
            metadata=[KeyValuePair(key="model", value="c172 boxes")],
            arrows=[],
            cubes=[_cube(centre, size, color) for centre, size in _MODEL],
            spheres=[],
            cylinders=[],
            lines=[],
            triangles=[],
            texts=[label],
            models=[],
        )
        update = SceneUpdate(deletions=[], entities=[entity])
        return Derived(craft.topic("scene"), SceneUpdate, _encoder.encode(update), now)

    def event(self, key: str, event: Event) -> list[Derived]:
        level, text = describe_event(event)
        log = Log(
            timestamp=Time.from_ns(event.stamp_ns),
            level=level,
            message=text,
            name=aircraft_of(key),
            file=key,
            line=0,
        )
        return [Derived(LOG_TOPIC, Log, _encoder.encode(log), event.stamp_ns)]


def describe_event(event: Event) -> tuple[int, str]:
    """A log level and a line of text for one bus event."""
    detail = event.detail
    if event.kind == "episode_start":
        return LOG_INFO, f"episode {event.episode} start" + (f" ({detail})" if detail else "")
    if event.kind == "episode_end":
        ended = f"episode {event.episode} end after {event.step} steps: {detail or 'unknown'}"
        if detail in CRASHES:
            return LOG_ERROR, f"crash: {ended}"
        return (LOG_INFO if detail in ("time_limit", "") else LOG_WARNING), ended
    if event.kind == "target_change":
        return LOG_INFO, f"target change: {detail}"
    if event.kind in ("pause", "resume"):
        return LOG_INFO, f"{event.kind} at step {event.step}"
    return LOG_INFO, f"{event.kind}: {detail}" if detail else event.kind
