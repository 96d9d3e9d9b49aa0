"""Guidance: a mission's legs and loiters, a goto and the return home, turned into the heading
and altitude targets a policy flies.

The policy holds a heading and an altitude (the seed task's targets); :class:`Navigator` gives
it new ones every step, as ArduPlane's navigation gives its attitude loops a demand. The
lateral law is L1 guidance (Park, Deyst and How, "A new nonlinear guidance logic for
trajectory tracking", AIAA GNC 2004; ArduPlane's ``AP_L1_Control``): the aircraft steers for
the point of its path a distance ``L1 = damping * period * V / pi`` ahead. Because the policy
flies a heading rather than a lateral acceleration, the command is the course towards that
point: on a straight leg the leg's course less ``asin(crosstrack / L1)``, on a circle the
tangent's course plus ``asin(radial error / L1)``, each correction capped at
``max_intercept_deg`` (ArduPlane caps its ``Nu1`` at 45 deg), and the course becomes a heading
by taking off the wind's drift (the angle between the ground track and the heading).

A waypoint is reached on crossing the line through it square to its leg (ArduPlane's "passed
waypoint"), or, anticipating the turn onto the next leg, inside ``min(radius, L1)`` scaled by the
turn's angle over 90 deg (ArduPlane's turn distance); the next leg starts from it. Loiters count
their turns and time from the moment the aircraft is on the circle, and are left for a
waypoint when the aircraft heads for it (ArduPlane's loiter exit): a leg then starts on course
rather than with a turn wider than the leg is long. At the end of the mission
the navigator returns home (ArduPlane's "mission complete, RTL"). Altitude targets change at
the start of each leg to its waypoint's altitude; the policy's reference governor releases the
change at its climb or descent rate.

Nothing here touches the bus: :mod:`skybridge.fly` feeds it positions and forwards its targets.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

from bridge.protocol import AgentNavigate, MissionItem, NavigationMode, check_mission
from sim.tasks import is_finite_number, wrap_degrees
from sim.units import M_PER_FT, north_east_m


@dataclass(frozen=True)
class GuidanceConfig:
    """L1's period and damping (ArduPlane's ``NAVL1_PERIOD`` / ``_DAMPING`` defaults are 17-20
    s and 0.75), the cap on the intercept, and the default radii. A C172 turning at a standard
    rate (3 deg/s) at 105 kt flies a circle of about 1 km: loiters default to that."""

    l1_period_s: float = 30.0
    l1_damping: float = 0.75
    max_intercept_deg: float = 45.0
    loiter_exit_deg: float = 10.0  # a loiter is left for a waypoint heading this close to it
    waypoint_radius_m: float = 200.0
    loiter_radius_m: float = 1000.0
    min_speed_mps: float = 20.0  # the floor of L1's speed, so that L1 never shrinks to 0

    def __post_init__(self) -> None:
        for field in dataclasses.fields(self):
            value = getattr(self, field.name)
            if not is_finite_number(value) or value <= 0:
                raise ValueError(f"GuidanceConfig.{field.name} must be a number > 0, got {value!r}")

    def l1_m(self, speed_mps: float) -> float:
        speed = max(speed_mps, self.min_speed_mps)
        return self.l1_damping * self.l1_period_s * speed / math.pi


@dataclass(frozen=True)
class Position:
    """Where the aircraft is and how it moves, from its telemetry (``from_telemetry``)."""

    latitude_deg: float
    longitude_deg: float
    altitude_ft: float
    heading_deg: float
    velocity_north_mps: float
    velocity_east_mps: float
    time_s: float

    FIELDS = (
        "latitude_deg",
        "longitude_deg",
        "altitude_ft",
        "heading_true_deg",
        "velocity_north_fps",
        "velocity_east_fps",
        "time_s",
    )

    @classmethod
    def from_telemetry(cls, telemetry: Mapping[str, Any]) -> Position:
        """``KeyError`` for a missing field, ``ValueError`` for one that is not finite."""
        values = [float(telemetry[name]) for name in cls.FIELDS]
        if not all(math.isfinite(v) for v in values):
            raise ValueError("a position field is not finite")
        lat, lon, alt, heading, vn, ve, t = values
        return cls(lat, lon, alt, heading, vn * M_PER_FT, ve * M_PER_FT, t)

    @property
    def speed_mps(self) -> float:
        return math.hypot(self.velocity_north_mps, self.velocity_east_mps)

    @property
    def drift_deg(self) -> float:
        """The ground track less the heading (0 when too slow to have a track)."""
        if self.speed_mps < 1.0:
            return 0.0
        track = math.degrees(math.atan2(self.velocity_east_mps, self.velocity_north_mps))
        return wrap_degrees(track - self.heading_deg)


@dataclass(frozen=True)
class Guidance:
    """What the policy flies now, and how far off its path the aircraft is."""

    heading_deg: float
    altitude_ft: float | None  # None: the altitude target stays as it is
    distance_m: float  # to the waypoint, or to the circle's centre
    crosstrack_m: float  # right of the leg, or outside the circle, positive


@dataclass
class _Circle:
    """A loiter: where, how, and how much of it is flown."""

    latitude_deg: float
    longitude_deg: float
    radius_m: float
    clockwise: bool
    on_circle: bool = False
    swept_deg: float = 0.0
    flown_s: float = 0.0
    last_bearing: float | None = None
    last_time: float | None = None


class Navigator:
    """Turns the mission (:meth:`set_mission`) or a mode (:meth:`navigate`) into
    :class:`Guidance` at each :meth:`update`; ``home`` is (latitude, longitude, feet AMSL).

    ``reached`` counts the items reached since the mission was set; ``last_reached`` is the
    last one. In ``hold`` and ``manual`` :meth:`update` returns ``None``: the targets are
    someone else's.
    """

    def __init__(
        self, home: tuple[float, float, float], config: GuidanceConfig | None = None
    ) -> None:
        self.home = home
        self.config = config or GuidanceConfig()
        self.mode: NavigationMode = "hold"
        self.mission: list[MissionItem] = []
        self.current = -1
        self.reached = 0
        self.last_reached: int | None = None
        self._jumps: dict[int, int] = {}
        self._leg_start: tuple[float, float] | None = None
        self._point: tuple[float, float] | None = None  # where a goto or the return flies to
        self._circle: _Circle | None = None
        self._altitude: float | None = None
        self._point_radius = 0.0  # the circle flown once there
        self._restart = False  # a new mission came in auto: begin it at the next update

    # -- what it is told ------------------------------------------------------------------------

    def set_mission(self, items: Sequence[MissionItem]) -> None:
        """Take a new mission, flown from item 0 (at once, in ``auto``); ``ValueError`` with
        the reason, changing nothing, if it cannot be flown."""
        reason = check_mission(items)
        if reason is not None:
            raise ValueError(reason)
        self.mission = list(items)
        self.reached, self.last_reached, self._jumps = 0, None, {}
        self.current = 0 if self.mission else -1
        self._restart = self.mode == "auto"
        if self.mode == "auto" and not self.mission:
            self.mode = "hold"

    def command(self, command: AgentNavigate, position: Position) -> None:
        """Take ``command``'s mission, then its mode; ``ValueError`` with the reason, changing
        nothing, if either cannot be flown."""
        if command.mission is not None:
            reason = check_mission(command.mission)
            if reason is None and command.mode is not None:
                reason = self._refusal(command, command.mission)
            if reason is not None:
                raise ValueError(reason)
            self.set_mission(command.mission)
        if command.mode is not None:
            self.navigate(command, position)
        elif command.current is not None:  # the item auto flies next
            if not 0 <= command.current < len(self.mission):
                raise ValueError(f"no mission item {command.current}")
            self.current = command.current
            if self.mode == "auto":
                self._begin(command.current, position, None)

    def _refusal(self, command: AgentNavigate, mission: Sequence[MissionItem]) -> str | None:
        """Why ``command``'s mode cannot be flown with ``mission``, or ``None``."""
        if command.mode == "auto":
            if not mission:
                return "no mission to fly: upload one first"
            start = self._start(command, mission is self.mission)
            if not 0 <= start < len(mission):
                return f"mission item {start} is not one of 0..{len(mission) - 1}"
        if command.mode == "guided" and (
            command.latitude_deg is None or command.longitude_deg is None
        ):
            return "guided needs a latitude and a longitude"
        return None

    def _start(self, command: AgentNavigate, resume: bool) -> int:
        """The item ``auto`` starts from: the one asked for, else the one it was flying
        (``resume``), else the first."""
        if command.current is not None:
            return command.current
        return self.current if resume and self.current >= 0 else 0

    def navigate(self, command: AgentNavigate, position: Position) -> None:
        """Change to ``command.mode``; ``ValueError`` with the reason, changing nothing, if it
        cannot."""
        reason = self._refusal(command, self.mission)
        if reason is not None:
            raise ValueError(reason)
        mode, start = command.mode, self._start(command, True)
        self._restart = False
        self.mode, self._circle, self._point = mode, None, None
        if command.altitude_ft is not None:
            self._altitude = command.altitude_ft
        if mode == "auto":
            self._begin(start, position, None)
        elif mode == "guided":
            radius = command.radius_m or self.config.loiter_radius_m
            self._head_for((command.latitude_deg, command.longitude_deg), position, radius)
        elif mode == "loiter":
            radius = command.radius_m or self.config.loiter_radius_m
            self._circle = _Circle(position.latitude_deg, position.longitude_deg, radius, True)
        elif mode == "rtl":
            self._return_home(position)

    def _head_for(self, point: tuple[float, float], position: Position, radius_m: float) -> None:
        """Fly straight from here to ``point``, then circle it at ``radius_m``."""
        self._point, self._point_radius, self._circle = point, radius_m, None
        self._leg_start = (position.latitude_deg, position.longitude_deg)

    def _return_home(self, position: Position) -> None:
        self.mode = "rtl"
        self._head_for(self.home[:2], position, self.config.loiter_radius_m)

    def hold_altitude(self, altitude_ft: float) -> None:
        """Fly ``altitude_ft`` from now on, until an item or mode gives another."""
        self._altitude = altitude_ft

    # -- flying ---------------------------------------------------------------------------------

    def update(self, position: Position) -> Guidance | None:
        """The targets for now; advances the mission past what the aircraft has reached."""
        if self.mode in ("hold", "manual"):
            return None
        if self.mode == "auto":
            return self._fly_mission(position)
        if self._circle is not None:
            return self._loiter(position)
        guidance = self._leg(position, self._point, self.config.loiter_radius_m)
        if guidance is None:  # arrived (guided or rtl): circle the point
            self._circle = _Circle(*self._point, self._point_radius, True)
            return self._loiter(position)
        return guidance

    def _fly_mission(self, position: Position, can_reach: bool = True) -> Guidance:
        """The current item's guidance; with ``can_reach``, the item may be reached and the
        next one begun."""
        if self._restart:
            self._restart = False
            self._begin(0, position, None)
            return self.update(position)
        item = self.mission[self.current]
        if item.command == "return_to_launch":
            self._return_home(position)
            return self.update(position)
        point = (item.latitude_deg, item.longitude_deg)
        if item.command == "waypoint":
            radius = item.radius_m or self.config.waypoint_radius_m
            acceptance = self._acceptance_m(radius, point, position)
            guidance = self._leg(position, point, acceptance, can_reach)
            if guidance is not None:
                return guidance
            self._reach(self.current)
            self._begin(self.current + 1, position, point)
            return self._after_reach(position)
        if self._circle is None:  # a loiter: fly to its circle, then around it
            radius = item.radius_m or self.config.loiter_radius_m
            self._circle = _Circle(*point, radius, item.clockwise)
        guidance = self._loiter(position)
        circle = self._circle
        done = (item.command == "loiter_turns" and circle.swept_deg >= 360.0 * item.turns) or (
            item.command == "loiter_time" and circle.flown_s >= item.time_s
        )
        if done and can_reach and self._heads_for_next(position):
            self._reach(self.current)
            self._circle = None
            self._begin(self.current + 1, position, None)
            return self._after_reach(position)
        return guidance

    def _after_reach(self, position: Position) -> Guidance:
        """The guidance just after an item is reached: the next item's, which this update does
        not reach (one item an update, as ArduPlane advances one a loop), so that a mission
        whose items all lie where the aircraft is, a DO_JUMP loop among them, cannot spin."""
        if self.mode == "auto":
            return self._fly_mission(position, can_reach=False)
        return self.update(position)  # the mission ended: home

    def _acceptance_m(
        self, radius_m: float, point: tuple[float, float], position: Position
    ) -> float:
        """Turn anticipation, as ArduPlane's ``AP_L1_Control::turn_distance``: the waypoint is
        reached ``min(radius, L1)`` before it ahead of a turn of 90 deg or more onto the next
        leg, in proportion for a shallower one (a waypoint flown straight through is reached on
        passing its line). A next item that is not a waypoint counts as a full turn."""
        distance = min(radius_m, self.config.l1_m(position.speed_mps))
        after = self._next_waypoint()
        if after is None:
            return distance
        course_in = _bearing(*north_east_m(*self._leg_start, *point))
        course_out = _bearing(*north_east_m(*point, after.latitude_deg, after.longitude_deg))
        return distance * min(1.0, abs(wrap_degrees(course_out - course_in)) / 90.0)

    def _heads_for_next(self, position: Position) -> bool:
        """Whether the ground track points within ``loiter_exit_deg`` of the next waypoint
        (True when the next item is no waypoint)."""
        after = self._next_waypoint()
        if after is None:
            return True
        here = (position.latitude_deg, position.longitude_deg)
        bearing = _bearing(*north_east_m(*here, after.latitude_deg, after.longitude_deg))
        track = position.heading_deg + position.drift_deg
        return abs(wrap_degrees(bearing - track)) <= self.config.loiter_exit_deg

    def _next_waypoint(self) -> MissionItem | None:
        """The item flown after the current one, if it is a waypoint (through the DO items,
        spending none of the jumps' repeats)."""
        following, _ = self._walk(self.current + 1, dict(self._jumps))
        if following < len(self.mission) and self.mission[following].command == "waypoint":
            return self.mission[following]
        return None

    def _reach(self, index: int) -> None:
        self.reached += 1
        self.last_reached = index

    def _walk(self, index: int, jumps: dict[int, int]) -> tuple[int, float | None]:
        """From item ``index`` through the DO items to the next item that flies (the mission's
        length after the last): its index and the altitude the DO items on the way set.
        ``jumps`` (item -> repeats left) is spent on the way; a loop of DO items ends, too."""
        altitude = None
        for _ in range(len(self.mission) * 2 + 1):
            if index >= len(self.mission):
                break
            item = self.mission[index]
            if item.command == "jump":
                left = jumps.setdefault(index, item.repeat)
                jumps[index] = left - 1 if left > 0 else left
                index = index + 1 if left == 0 else item.jump_to
            elif item.command == "change_altitude":
                altitude, index = item.altitude_ft, index + 1
            else:
                return index, altitude
        return len(self.mission), altitude

    def _begin(self, index: int, position: Position, leg_start: tuple[float, float] | None) -> None:
        """Start the mission's item ``index``: its DO items take effect on the way, and after
        the last item the aircraft returns home."""
        index, altitude = self._walk(index, self._jumps)
        if altitude is not None:
            self._altitude = altitude
        if index >= len(self.mission):
            self.current = -1
            self._return_home(position)
            return
        item = self.mission[index]
        self.current, self._circle = index, None
        self._leg_start = leg_start or (position.latitude_deg, position.longitude_deg)
        if item.altitude_ft is not None:
            self._altitude = item.altitude_ft

    # -- the guidance laws ----------------------------------------------------------------------

    def _leg(
        self,
        position: Position,
        point: tuple[float, float],
        radius_m: float,
        can_reach: bool = True,
    ) -> Guidance | None:
        """L1 along the leg from its start to ``point``; with ``can_reach``, ``None`` once the
        point is reached: within ``radius_m`` of it, or past the line through it square to the
        leg."""
        north, east = north_east_m(*point, position.latitude_deg, position.longitude_deg)
        distance = math.hypot(north, east)  # the aircraft, from the point
        start_n, start_e = north_east_m(*point, *self._leg_start)
        length = math.hypot(start_n, start_e)
        if length < 1.0:  # no leg: fly straight at the point
            course, crosstrack, along_to_go = _bearing(-north, -east), 0.0, distance
        else:
            u_n, u_e = -start_n / length, -start_e / length  # the leg's direction
            along_to_go = -(north * u_n + east * u_e)
            crosstrack = -north * u_e + east * u_n
            l1 = self.config.l1_m(position.speed_mps)
            correction = math.degrees(math.asin(max(-1.0, min(1.0, crosstrack / l1))))
            cap = self.config.max_intercept_deg
            course = _bearing(u_n, u_e) - max(-cap, min(cap, correction))
            if distance < l1:  # the L1 point would lie past the waypoint: aim at it
                course = _bearing(-north, -east)
        if can_reach and (distance <= radius_m or along_to_go <= 0.0):
            return None
        return Guidance(self._heading(course, position), self._altitude, distance, crosstrack)

    def _loiter(self, position: Position) -> Guidance:
        circle = self._circle
        north, east = north_east_m(
            circle.latitude_deg, circle.longitude_deg, position.latitude_deg, position.longitude_deg
        )
        distance = math.hypot(north, east)
        radial = distance - circle.radius_m
        bearing = _bearing(north, east)  # of the aircraft, from the centre
        l1 = self.config.l1_m(position.speed_mps)
        cap = self.config.max_intercept_deg
        correction = max(-cap, min(cap, math.degrees(math.asin(max(-1.0, min(1.0, radial / l1))))))
        direction = 1.0 if circle.clockwise else -1.0
        course = bearing + direction * (90.0 + correction)
        if abs(radial) <= max(0.1 * circle.radius_m, 50.0):
            circle.on_circle = True
        if circle.on_circle and circle.last_bearing is not None:
            circle.swept_deg += max(0.0, direction * wrap_degrees(bearing - circle.last_bearing))
            circle.flown_s += max(0.0, position.time_s - circle.last_time)
        if circle.on_circle:
            circle.last_bearing, circle.last_time = bearing, position.time_s
        return Guidance(self._heading(course, position), self._altitude, distance, radial)

    @staticmethod
    def _heading(course_deg: float, position: Position) -> float:
        return (course_deg - position.drift_deg) % 360.0


def _bearing(north: float, east: float) -> float:
    return math.degrees(math.atan2(east, north)) % 360.0
