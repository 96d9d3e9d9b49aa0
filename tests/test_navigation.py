"""The guidance alone (:mod:`agent.navigation`), flown by a point-mass aircraft that turns at a
4.5 deg/s towards the heading it is given and climbs at 500 ft/min towards its altitude:
sequencing, turn anticipation, loiters, jumps, the return home from anywhere, and refusals.
The policy flying the same guidance in JSBSim is tested over MAVLink
(``tests/test_mavlink_missions.py``)."""

from __future__ import annotations

import math

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from agent.navigation import GuidanceConfig, Navigator, Position
from bridge.protocol import AgentNavigate, MissionItem
from sim.tasks import wrap_degrees
from sim.units import lat_lon_ahead, lat_lon_at, north_east_m

HOME = (37.6, -122.4, 0.0)  # lat, lon, ft AMSL
SPEED_MPS = 55.0  # about 107 kt
TURN_DEG_S = 4.5  # a 24 deg bank at this speed: circles down to 700 m
CLIMB_FPS = 500.0 / 60.0
DT = 0.2
ALTITUDE_FT = 6000.0


class PointMass:
    """An aircraft that flies the navigator's heading and altitude, drifting with ``wind``
    (north, east m/s)."""

    def __init__(self, north: float, east: float, heading: float, wind=(0.0, 0.0)) -> None:
        self.north, self.east, self.heading, self.wind = north, east, heading, wind
        self.altitude, self.time = ALTITUDE_FT, 0.0

    @property
    def velocity(self) -> tuple[float, float]:
        h = math.radians(self.heading)
        return SPEED_MPS * math.cos(h) + self.wind[0], SPEED_MPS * math.sin(h) + self.wind[1]

    def position(self) -> Position:
        lat, lon = lat_lon_at(HOME[0], HOME[1], self.north, self.east)
        vn, ve = self.velocity
        return Position(lat, lon, self.altitude, self.heading, vn, ve, self.time)

    def fly(self, navigator: Navigator) -> None:
        guidance = navigator.update(self.position())
        if guidance is not None:
            turn = wrap_degrees(guidance.heading_deg - self.heading)
            self.heading = (
                self.heading + max(-1, min(1, turn)) * min(abs(turn), TURN_DEG_S * DT)
            ) % 360
            if guidance.altitude_ft is not None:
                gap = guidance.altitude_ft - self.altitude
                self.altitude += max(-CLIMB_FPS * DT, min(CLIMB_FPS * DT, gap))
        vn, ve = self.velocity
        self.north, self.east, self.time = self.north + vn * DT, self.east + ve * DT, self.time + DT

    def distance_to(self, lat: float, lon: float) -> float:
        here = self.position()
        return math.hypot(*north_east_m(lat, lon, here.latitude_deg, here.longitude_deg))


def point(north: float, east: float) -> tuple[float, float]:
    return lat_lon_at(HOME[0], HOME[1], north, east)


def waypoint(north: float, east: float, radius: float | None = None, **fields) -> MissionItem:
    lat, lon = point(north, east)
    return MissionItem("waypoint", lat, lon, radius_m=radius, **fields)


def fly_mission(items, aircraft: PointMass, seconds: float, **navigate):
    """Fly ``items`` in auto for ``seconds``; the navigator and, for each item reached, its
    index and the aircraft's distance from it then."""
    navigator = Navigator(HOME)
    navigator.command(AgentNavigate(mode="auto", mission=items, **navigate), aircraft.position())
    reached: list[tuple[int, float]] = []
    for _ in range(round(seconds / DT)):
        before, where = navigator.reached, PointMass(aircraft.north, aircraft.east, 0.0)
        aircraft.fly(navigator)
        if navigator.reached != before:  # at the update that found it reached
            item = items[navigator.last_reached]
            distance = (
                where.distance_to(item.latitude_deg, item.longitude_deg)
                if item.latitude_deg is not None
                else math.nan
            )
            reached.append((navigator.last_reached, distance))
    return navigator, reached


def fly_for(aircraft: PointMass, navigator: Navigator, seconds: float) -> None:
    for _ in range(round(seconds / DT)):
        aircraft.fly(navigator)


def circles_home(aircraft: PointMass, navigator: Navigator, seconds: float) -> tuple[float, float]:
    """Fly on for ``seconds``; the least and greatest distance from home over them."""
    distances = []
    for _ in range(round(seconds / DT)):
        aircraft.fly(navigator)
        distances.append(aircraft.distance_to(*HOME[:2]))
    return min(distances), max(distances)


def test_a_mission_is_flown_in_order_each_waypoint_inside_its_radius_then_home():
    items = [
        waypoint(4000, 0, 250, altitude_ft=6200.0),
        waypoint(4000, 4000, 250),
        MissionItem("loiter_time", *point(0, 6000), radius_m=800.0, time_s=60.0),
        waypoint(-3000, 3000, 250, altitude_ft=5800.0),
        MissionItem("loiter_turns", *point(-3000, -2000), radius_m=700.0, turns=2.0),
    ]
    aircraft = PointMass(0.0, 0.0, 0.0)
    navigator, reached = fly_mission(items, aircraft, 1800.0)
    assert [index for index, _ in reached] == [0, 1, 2, 3, 4]
    for index, distance in reached:
        if items[index].command == "waypoint":
            assert distance <= items[index].radius_m, index
        else:  # a loiter ends on its circle
            assert abs(distance - items[index].radius_m) < 0.15 * items[index].radius_m
    assert navigator.mode == "rtl"  # the mission's end: home
    assert aircraft.altitude == pytest.approx(5800.0, abs=1.0)
    low, high = circles_home(aircraft, navigator, 600.0)
    assert low > 800.0  # the default 1 km circle
    assert high < 1200.0


def test_a_loiter_counts_its_turns_from_the_moment_it_is_on_the_circle():
    turns = MissionItem("loiter_turns", *point(3000, 0), radius_m=800.0, turns=3.0)
    aircraft = PointMass(0.0, 0.0, 0.0)
    navigator = Navigator(HOME)
    navigator.command(AgentNavigate(mode="auto", mission=[turns]), aircraft.position())
    seconds = 0.0
    while navigator.reached == 0 and seconds < 1200.0:
        aircraft.fly(navigator)
        seconds += DT
    # Three circles of 800 m at 55 m/s, after about 40 s to reach the circle.
    circling_s = 3 * 2 * math.pi * 800.0 / SPEED_MPS
    assert circling_s < seconds < circling_s + 90.0


def test_a_loiter_is_left_heading_for_the_next_waypoint_which_is_reached_inside_its_radius():
    """A waypoint 1.5 km from the circle's centre: leaving the loiter anywhere on the circle
    would put it inside the aircraft's turn (ArduPlane's loiter exit)."""
    loiter = MissionItem("loiter_time", *point(3000, 0), radius_m=800.0, time_s=20.0)
    items = [loiter, waypoint(3000, 1500, 150)]
    aircraft = PointMass(0.0, 0.0, 0.0)
    navigator = Navigator(HOME)
    navigator.command(AgentNavigate(mode="auto", mission=items), aircraft.position())
    while navigator.reached == 0:
        aircraft.fly(navigator)
    here = aircraft.position()
    track = math.degrees(math.atan2(here.velocity_east_mps, here.velocity_north_mps))
    target = items[1]
    north, east = north_east_m(
        here.latitude_deg, here.longitude_deg, target.latitude_deg, target.longitude_deg
    )
    bearing = math.degrees(math.atan2(east, north))
    assert abs(wrap_degrees(bearing - track)) <= 11.0  # loiter_exit_deg, and a step
    _, reached = fly_mission(items, PointMass(0.0, 0.0, 0.0), 400.0)
    assert [index for index, _ in reached] == [0, 1]
    assert reached[1][1] <= 150.0


@pytest.mark.parametrize("turn_deg", [0.0, 30.0, 60.0, 90.0, 135.0])
def test_turn_anticipation_reaches_a_waypoint_as_far_ahead_as_the_turn_after_it_needs(turn_deg):
    """ArduPlane's turn distance: min(radius, L1) before a turn of 90 deg or more, in
    proportion below it, so a waypoint flown straight through is reached on its line."""
    turn = math.radians(turn_deg)
    after = waypoint(4000 + 4000 * math.cos(turn), 4000 * math.sin(turn))
    aircraft = PointMass(0.0, 0.0, 0.0)
    _, reached = fly_mission([waypoint(4000, 0, 300), after], aircraft, 200.0)
    expected = min(300.0, GuidanceConfig().l1_m(SPEED_MPS)) * min(1.0, turn_deg / 90.0)
    assert reached[0][0] == 0
    assert reached[0][1] == pytest.approx(expected, abs=SPEED_MPS * DT)  # within a step


@settings(max_examples=25, deadline=None)
@given(
    bearing=st.floats(0.0, 360.0),
    distance=st.floats(0.0, 20_000.0),
    heading=st.floats(0.0, 360.0),
    wind_from=st.floats(0.0, 360.0),
    wind_mps=st.floats(0.0, 12.0),  # up to about 23 kt
)
def test_rtl_from_anywhere_ends_circling_home(bearing, distance, heading, wind_from, wind_mps):
    b, w = math.radians(bearing), math.radians(wind_from)
    wind = (-wind_mps * math.cos(w), -wind_mps * math.sin(w))
    aircraft = PointMass(distance * math.cos(b), distance * math.sin(b), heading, wind)
    navigator = Navigator(HOME)
    navigator.command(AgentNavigate(mode="rtl"), aircraft.position())
    fly_for(aircraft, navigator, distance / (SPEED_MPS - wind_mps) + 300.0)
    low, high = circles_home(aircraft, navigator, 300.0)  # the five minutes after that
    assert navigator.mode == "rtl"
    # The 1 km circle, with the wind's swing: the turn rate is capped, so a tailwind widens it.
    assert low > 600.0, high
    assert high < 1500.0, low


def test_guided_flies_to_the_point_and_circles_it_at_the_radius_asked():
    aircraft = PointMass(0.0, 0.0, 90.0)
    navigator = Navigator(HOME)
    goto = point(-5000.0, 0.0)
    command = AgentNavigate(
        mode="guided", latitude_deg=goto[0], longitude_deg=goto[1], radius_m=1200.0
    )
    navigator.command(command, aircraft.position())
    fly_for(aircraft, navigator, 400.0)
    distances = []
    for _ in range(round(300.0 / DT)):
        aircraft.fly(navigator)
        distances.append(aircraft.distance_to(*goto))
    assert min(distances) > 1050.0
    assert max(distances) < 1350.0


def test_a_jump_repeats_its_items_then_goes_on():
    items = [
        waypoint(3000, 0),
        waypoint(3000, 3000),
        MissionItem("jump", jump_to=0, repeat=1),
        MissionItem("change_altitude", altitude_ft=6500.0),
        waypoint(0, 3000),
    ]
    aircraft = PointMass(0.0, 0.0, 0.0)
    navigator, reached = fly_mission(items, aircraft, 1500.0)
    assert [index for index, _ in reached] == [0, 1, 0, 1, 4]
    assert navigator.mode == "rtl"
    assert aircraft.altitude == pytest.approx(6500.0, abs=1.0)


def test_a_crosswind_is_flown_out_of_the_track():
    """The drift correction: 12 m/s (23 kt) square to the leg, cross-track under 30 m once on
    it."""
    items = [waypoint(20_000, 0, 200)]
    aircraft = PointMass(0.0, 0.0, 0.0, wind=(0.0, 12.0))
    navigator = Navigator(HOME)
    navigator.command(AgentNavigate(mode="auto", mission=items), aircraft.position())
    crosstrack = []
    for step in range(round(300.0 / DT)):
        aircraft.fly(navigator)
        if step * DT > 60.0:
            crosstrack.append(abs(aircraft.east))
    assert max(crosstrack) < 30.0


@pytest.mark.parametrize(
    ("command", "reason"),
    [
        (AgentNavigate(mode="auto", mission=[]), "no mission"),
        (AgentNavigate(mode="guided", latitude_deg=37.0), "latitude and a longitude"),
        (AgentNavigate(mission=[MissionItem("waypoint")]), "needs latitude_deg"),
        (AgentNavigate(mission=[MissionItem("jump", jump_to=3, repeat=1)]), "beyond"),
        (
            AgentNavigate(mission=[MissionItem("change_altitude", altitude_ft=5000.0)]),
            "no navigation",
        ),
        (AgentNavigate(mode="auto", mission=[waypoint(1000, 0)], current=4), "not one of"),
        (AgentNavigate(current=2), "no mission item 2"),
    ],
)
def test_a_command_that_cannot_be_flown_is_refused_and_changes_nothing(command, reason):
    aircraft = PointMass(0.0, 0.0, 0.0)
    navigator = Navigator(HOME)
    flying = [waypoint(5000, 0)]
    navigator.command(AgentNavigate(mode="loiter", mission=flying), aircraft.position())
    fly_for(aircraft, navigator, 2.0)
    before = (
        navigator.mode,
        navigator.mission,
        navigator.current,
        navigator.update(aircraft.position()),
    )
    with pytest.raises(ValueError, match=reason):
        navigator.command(command, aircraft.position())
    after = (
        navigator.mode,
        navigator.mission,
        navigator.current,
        navigator.update(aircraft.position()),
    )
    assert after == before


def test_config_refuses_values_that_are_not_positive_numbers():
    with pytest.raises(ValueError, match="l1_period_s"):
        GuidanceConfig(l1_period_s=0.0)
    with pytest.raises(ValueError, match="loiter_radius_m"):
        GuidanceConfig(loiter_radius_m=math.nan)


@pytest.mark.parametrize(
    ("course", "expected"),
    [(0.0, (1000.0, 500.0)), (90.0, (-500.0, 1000.0)), (180.0, (-1000.0, -500.0))],
)
def test_a_point_ahead_and_right_of_a_course_is_where_the_missions_lay_it(course, expected):
    north, east = north_east_m(*HOME[:2], *lat_lon_ahead(*HOME[:2], course, 1000.0, 500.0))
    assert (north, east) == pytest.approx(expected, abs=0.01)


def test_a_mission_reached_where_the_aircraft_is_advances_one_item_an_update():
    """Two waypoints inside their radii where the aircraft is and a DO_JUMP between them for
    ever: each update reaches one item (ArduPlane's one a loop), where it used to recurse
    until Python's stack ran out."""
    items = [waypoint(0, 0, 500), waypoint(10, 0, 500), MissionItem("jump", jump_to=0, repeat=-1)]
    aircraft = PointMass(0.0, 0.0, 0.0)
    navigator = Navigator(HOME)
    navigator.command(AgentNavigate(mode="auto", mission=items), aircraft.position())
    reached = []
    for _ in range(6):
        before = navigator.reached
        assert navigator.update(aircraft.position()) is not None
        assert navigator.reached == before + 1
        reached.append(navigator.last_reached)
    assert reached == [0, 1, 0, 1, 0, 1]
    assert navigator.mode == "auto"
