"""The learned autopilot beside the PID baseline on one mission, through the same guidance.

Each controller flies the mission as ``skybridge agent fly`` does: :class:`skybridge.fly.Autopilot`
with :mod:`agent.navigation` turning the mission into heading and altitude targets, on a
lockstep bridge in this process (router, bridge and autopilot are loopback peers), from the
same seeded starts. The controllers: the shipped policy (``agent/policies/c172.pt``) and the
PID baseline (:class:`sim.baseline.PIDAutopilot`, the inner loops the policy is a residual on).

The mission, laid out from each start along its heading (ahead, right; km), as the MAVLink test
flies it: 1 a waypoint at (3, 0); 2 at (4.5, 1.5), 200 ft up; 3 a 60 s loiter of 900 m radius
around (5, 4); 4 a waypoint at (2.5, 4.5); 5 at (0, 3), back down 200 ft; 6 return to launch.
Waypoints have a 250 m acceptance radius. Reported per controller over the seeds: waypoints
reached, the distance from each when it was reached and the altitude error there, the
cross-track RMS and maximum on the two straight legs (2 and 5) after the first 30 s of each (the
turn onto it), and the time to the return home. A JSON of every figure and a PNG of the first
seed's ground tracks go to ``--out``.

    python bench/missions.py [--seeds 5] [--out runs/bench-missions] [--router EP]
"""

from __future__ import annotations

import argparse
import contextlib
import json
import math
from dataclasses import asdict, dataclass, field
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import numpy as np
from rich.console import Console
from rich.table import Table

from agent.policy import SHIPPED_C172_POLICY, load_policy
from bridge.protocol import AgentNavigate, MissionItem
from bridge.server import Bridge
from bridge.session import open_session
from bridge.sims import SIMS
from sim.baseline import PIDAutopilot
from sim.units import lat_lon_ahead, north_east_m
from skybridge.fly import NAVIGATION_FIELDS, Autopilot

BRIDGE = "missions"
RADIUS_M = 250.0
CLIMB_FT = 200.0
MAX_S = 900.0  # of sim time: a flight that has not started home by then failed
TURN_ON_S = 30.0  # the first seconds of a straight leg: the turn onto it, not tracking
STRAIGHT_LEGS = (1, 4)  # the items (0-based) whose legs are straight: MAVLink's 2 and 5
TRACK_FIELDS = ["latitude_deg", "longitude_deg", "altitude_ft"]


def mission(start: dict[str, float]) -> list[MissionItem]:
    """The mission of the module docstring, from ``start`` (a telemetry record)."""
    lat0, lon0, course = start["latitude_deg"], start["longitude_deg"], start["heading_true_deg"]
    level = round(start["altitude_ft"] / 100.0) * 100.0

    def at(ahead_km: float, right_km: float) -> tuple[float, float]:
        return lat_lon_ahead(lat0, lon0, course, 1000.0 * ahead_km, 1000.0 * right_km)

    def waypoint(ahead_km: float, right_km: float, altitude_ft: float) -> MissionItem:
        return MissionItem("waypoint", *at(ahead_km, right_km), altitude_ft, radius_m=RADIUS_M)

    high = level + CLIMB_FT
    return [
        waypoint(3.0, 0.0, level),
        waypoint(4.5, 1.5, high),
        MissionItem("loiter_time", *at(5.0, 4.0), high, radius_m=900.0, time_s=60.0),
        waypoint(2.5, 4.5, high),
        waypoint(0.0, 3.0, level),
        MissionItem("return_to_launch"),
    ]


@dataclass
class Flight:
    """One controller's flight of the mission from one seed."""

    controller: str
    seed: int
    outcome: str = "time_limit"  # "home" once the mission is flown, or why the flight ended
    reached: list[int] = field(default_factory=list)  # items, in the order reached
    capture_m: dict[int, float] = field(default_factory=dict)  # waypoint -> distance then
    altitude_error_ft: dict[int, float] = field(default_factory=dict)  # waypoint -> error then
    crosstrack_m: list[float] = field(default_factory=list)  # on the straight legs, tracking
    time_home_s: float | None = None
    track: list[tuple[float, float, float]] = field(default_factory=list)  # lat, lon, alt ft
    points: list[tuple[float, float, float]] = field(default_factory=list)  # lat, lon, radius m
    waypoints: list[int] = field(default_factory=list)  # the mission's waypoint items


def fly(session, controller: str, policy, seed: int) -> Flight:
    """``policy`` flies the mission from seed ``seed``'s start."""
    autopilot = Autopilot(session, policy, BRIDGE, name=f"bench-{controller}")
    flight = Flight(controller, seed)
    try:
        autopilot.env.reset(seed=seed)  # the start the flight will have: the mission's origin
        items = mission(autopilot.env.telemetry(NAVIGATION_FIELDS))
        flight.points = [
            (i.latitude_deg, i.longitude_deg, i.radius_m) for i in items if i.radius_m is not None
        ]
        flight.waypoints = [k for k, item in enumerate(items) if item.command == "waypoint"]
        autopilot.commands.put(AgentNavigate(mode="auto", mission=items))
        hz = autopilot.env.bridge_info.agent_hz
        leg_started = {"item": -1, "step": 0}

        def on_step(obs, action, reward, terminated, truncated, info) -> None:
            navigator, step = autopilot.navigator, autopilot.step
            before = flight.track[-1] if flight.track else None
            now = autopilot.env.telemetry(TRACK_FIELDS)
            flight.track.append((now["latitude_deg"], now["longitude_deg"], now["altitude_ft"]))
            if navigator.last_reached is not None and len(flight.reached) < navigator.reached:
                index = navigator.last_reached  # found by the update before this step
                flight.reached.append(index)
                item = items[index]
                if item.command == "waypoint" and before is not None:
                    flight.capture_m[index] = math.hypot(
                        *north_east_m(item.latitude_deg, item.longitude_deg, *before[:2])
                    )
                    flight.altitude_error_ft[index] = before[2] - item.altitude_ft
            if navigator.current != leg_started["item"]:
                leg_started.update(item=navigator.current, step=step)
            tracking = step - leg_started["step"] > TURN_ON_S * hz
            guidance = autopilot.guidance
            if navigator.current in STRAIGHT_LEGS and tracking and guidance is not None:
                flight.crosstrack_m.append(guidance.crosstrack_m)
            if terminated or truncated:
                flight.outcome = info.get("outcome", "terminated" if terminated else "truncated")
                autopilot.stop.set()
            elif navigator.mode == "rtl":
                flight.outcome, flight.time_home_s = "home", step / hz
                autopilot.stop.set()

        autopilot.fly_lockstep(round(MAX_S * hz), seed, 0.0, on_step, {"episode_s": MAX_S + 60})
    finally:
        autopilot.close()
    return flight


def summary(flights: list[Flight]) -> dict[str, float | int]:
    capture = [d for f in flights for d in f.capture_m.values()]
    altitude = [e for f in flights for e in f.altitude_error_ft.values()]
    crosstrack = np.concatenate([np.asarray(f.crosstrack_m) for f in flights] or [np.zeros(0)])
    per_flight_rms = [float(np.sqrt(np.mean(np.square(f.crosstrack_m)))) for f in flights]
    homes = [f.time_home_s for f in flights if f.time_home_s is not None]
    return {
        "flights": len(flights),
        "flown_home": sum(f.outcome == "home" for f in flights),
        "waypoints_inside_radius": sum(
            f.capture_m.get(i, math.inf) <= RADIUS_M + 10.0 for f in flights for i in f.waypoints
        ),
        "waypoints": sum(len(f.waypoints) for f in flights),
        "capture_median_m": float(np.median(capture)) if capture else math.nan,
        "capture_max_m": float(np.max(capture)) if capture else math.nan,
        "altitude_error_rms_ft": float(np.sqrt(np.mean(np.square(altitude))))
        if altitude
        else math.nan,
        "altitude_error_max_ft": float(np.max(np.abs(altitude))) if altitude else math.nan,
        "crosstrack_rms_m": float(np.sqrt(np.mean(np.square(crosstrack)))),
        "crosstrack_rms_per_flight_median_m": float(np.median(per_flight_rms)),
        "crosstrack_max_m": float(np.max(np.abs(crosstrack))),
        "time_home_median_s": float(np.median(homes)) if homes else math.nan,
    }


def plot(flights: list[Flight], path: Path) -> Path:
    """Ground tracks (north / east m from the start) of the first seed's flights, with the
    waypoints' acceptance circles."""
    fig, ax = plt.subplots(figsize=(7, 7))
    origin = flights[0].track[0][:2]
    for flight in flights:
        offsets = np.array([north_east_m(*origin, lat, lon) for lat, lon, _ in flight.track])
        ax.plot(offsets[:, 1], offsets[:, 0], label=flight.controller)
    for lat, lon, radius in flights[0].points:
        north, east = north_east_m(*origin, lat, lon)
        ax.add_patch(plt.Circle((east, north), radius, fill=False, linestyle=":", color="grey"))
    ax.set_aspect("equal")
    ax.set_xlabel("east of the start (m)")
    ax.set_ylabel("north of the start (m)")
    ax.set_title(f"the mission from seed {flights[0].seed}, through the same guidance")
    ax.legend()
    fig.savefig(path, dpi=110, bbox_inches="tight")
    plt.close(fig)
    return path


def _cell(value: float | int) -> str:
    return f"{value:.1f}" if isinstance(value, float) else str(value)


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--seeds", type=int, default=5, help="seeded starts (default 5)")
    parser.add_argument("--out", type=Path, default=Path("runs/bench-missions"))
    parser.add_argument("--router", default="tcp/127.0.0.1:17523", help="where the router listens")
    args = parser.parse_args()
    if args.seeds < 1:
        parser.error("--seeds must be >= 1")
    controllers = {"policy": load_policy(SHIPPED_C172_POLICY), "pid": PIDAutopilot()}
    console = Console()
    flights: dict[str, list[Flight]] = {name: [] for name in controllers}
    with contextlib.ExitStack() as stack:
        router = open_session("router", connect=[], listen=[args.router])
        stack.callback(router.close)
        session = open_session(connect=[args.router])
        stack.callback(session.close)
        bridge = Bridge(session, SIMS["c172"], "hold", 1, BRIDGE, "skybridge")
        bridge.start()
        stack.callback(bridge.close)
        for seed in range(args.seeds):
            for name, policy in controllers.items():
                flight = fly(session, name, policy, seed)
                flights[name].append(flight)
                console.print(
                    f"seed {seed} {name}: {flight.outcome}, reached {flight.reached}, "
                    f"home after {flight.time_home_s} s"
                )
    results = {name: summary(fs) for name, fs in flights.items()}
    table = Table(title=f"the mission over {args.seeds} seeded starts, through the same guidance")
    table.add_column("figure")
    for name in results:
        table.add_column(name, justify="right")
    for key in results["policy"]:
        table.add_row(key, *(_cell(results[name][key]) for name in results))
    console.print(table)
    args.out.mkdir(parents=True, exist_ok=True)
    report = {
        "seeds": args.seeds,
        "summary": results,
        "flights": {
            name: [asdict(f) | {"track": None} for f in fs] for name, fs in flights.items()
        },
    }
    (args.out / "missions.json").write_text(json.dumps(report, indent=2))
    picture = plot([fs[0] for fs in flights.values()], args.out / "tracks.png")
    console.print(f"wrote {args.out / 'missions.json'} and {picture}")


if __name__ == "__main__":
    main()
