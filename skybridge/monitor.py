"""``skybridge monitor``: a terminal ground station for MAVLink vehicles (``skybridge mavlink``,
or any SITL vehicle).

It listens on ``--connect`` (``udpin:0.0.0.0:14550`` by default, where ``skybridge mavlink``
sends), answers as a GCS (system 255, component 190, a heartbeat every second), reads each
vehicle's targets through the parameter protocol and shows one row per vehicle: mode and armed
state, attitude, position, airspeed, climb, targets, the mission (the item flown of how many,
the distance to the guidance's point and the cross-track error, from MISSION_CURRENT and
NAV_CONTROLLER_OUTPUT) and link quality (heartbeats heard and the share of messages lost, from
the gaps in MAVLink sequence numbers).

``--once`` waits until every vehicle heard has reported everything, prints one table (or with
``--json`` one JSON object ``{"vehicles": [...]}``) and exits: 0, or 1 when no vehicle was
heard within ``--timeout`` seconds.
"""

from __future__ import annotations

import argparse
import json
import math
import threading
import time
from dataclasses import dataclass, field
from typing import Any

from rich.console import Console
from rich.live import Live
from rich.table import Table

from bridge.mavlink import MODE_NAMES, PARAMETERS
from bridge.mavlink.dialect import DIALECT, mav, mavutil
from bridge.options import stop_on_signals
from sim.units import M_PER_FT, MPS_PER_KT
from skybridge.console import error

DEFAULT_CONNECT = "udpin:0.0.0.0:14550"
GCS_SYSTEM, GCS_COMPONENT = 255, mav.MAV_COMP_ID_MISSIONPLANNER
PARAM_REFRESH_S = 2.0
_NEEDED = (
    "HEARTBEAT",
    "ATTITUDE",
    "GLOBAL_POSITION_INT",
    "VFR_HUD",
    "MISSION_CURRENT",
    "NAV_CONTROLLER_OUTPUT",
)


@dataclass
class Track:
    """One vehicle as the ground station has heard it."""

    sysid: int
    messages: dict[str, Any] = field(default_factory=dict)  # the latest of each type
    params: dict[str, float] = field(default_factory=dict)
    heartbeats: int = 0
    received: int = 0
    lost: int = 0
    last_seq: int | None = None
    last_heartbeat: float = 0.0
    params_asked: float = -math.inf

    def hear(self, msg: Any, now: float) -> None:
        seq = msg.get_seq()
        if self.last_seq is not None:
            self.lost += (seq - self.last_seq - 1) % 256
        self.last_seq, self.received = seq, self.received + 1
        kind = msg.get_type()
        self.messages[kind] = msg
        if kind == "HEARTBEAT":
            self.heartbeats += 1
            self.last_heartbeat = now
        elif kind == "PARAM_VALUE":
            self.params[msg.param_id] = msg.param_value

    @property
    def complete(self) -> bool:
        names = {name for name, _, _ in PARAMETERS}
        return all(kind in self.messages for kind in _NEEDED) and names <= set(self.params)

    def record(self, now: float) -> dict[str, Any]:
        """Everything shown for this vehicle, as plain JSON values (None where unheard)."""
        m = self.messages
        heartbeat, attitude = m.get("HEARTBEAT"), m.get("ATTITUDE")
        position, hud = m.get("GLOBAL_POSITION_INT"), m.get("VFR_HUD")
        current, nav = m.get("MISSION_CURRENT"), m.get("NAV_CONTROLLER_OUTPUT")
        total = self.received + self.lost
        return {
            "sysid": self.sysid,
            "mode": None
            if heartbeat is None
            else MODE_NAMES.get(heartbeat.custom_mode, str(heartbeat.custom_mode)),
            "armed": None
            if heartbeat is None
            else bool(heartbeat.base_mode & mav.MAV_MODE_FLAG_SAFETY_ARMED),
            "roll_deg": _deg(attitude, "roll"),
            "pitch_deg": _deg(attitude, "pitch"),
            "heading_deg": None if position is None else position.hdg / 100,
            "latitude_deg": None if position is None else position.lat / 1e7,
            "longitude_deg": None if position is None else position.lon / 1e7,
            "altitude_ft": None if position is None else position.alt / 1000 / M_PER_FT,
            "airspeed_kts": None if hud is None else hud.airspeed / MPS_PER_KT,
            "climb_fpm": None if hud is None else hud.climb / M_PER_FT * 60,
            "throttle_pct": None if hud is None else hud.throttle,
            "target_heading_deg": self.params.get("TGT_HDG_DEG"),
            "target_altitude_ft": self.params.get("TGT_ALT_FT"),
            "autopilot_engaged": None
            if "AP_ENGAGED" not in self.params
            else self.params["AP_ENGAGED"] > 0.5,
            "mission": {
                "current": None if current is None else current.seq,
                "items": None if current is None else current.total,
                "distance_m": None if nav is None else nav.wp_dist,
                "crosstrack_m": None if nav is None else nav.xtrack_error,
            },
            "link": {
                "heartbeats": self.heartbeats,
                "messages": self.received,
                "loss_pct": 0.0 if total == 0 else 100.0 * self.lost / total,
                "last_heartbeat_s": None
                if not self.heartbeats
                else round(now - self.last_heartbeat, 3),
            },
        }


def _deg(msg: Any, name: str) -> float | None:
    return None if msg is None else math.degrees(getattr(msg, name))


class GroundStation:
    """Listens on ``connect``, tracks every vehicle and asks each for its parameters."""

    def __init__(self, connect: str = DEFAULT_CONNECT) -> None:
        try:
            self.conn = mavutil.mavlink_connection(
                connect,
                source_system=GCS_SYSTEM,
                source_component=GCS_COMPONENT,
                dialect=DIALECT,
            )
        except Exception as exc:  # pymavlink raises whatever its transport raises
            raise ValueError(f"cannot open MAVLink connection {connect!r}: {exc}") from None
        self.tracks: dict[int, Track] = {}
        self._last_heartbeat = -math.inf

    def close(self) -> None:
        self.conn.close()

    def poll(self, seconds: float) -> None:
        """Receive for ``seconds``, answering as a GCS."""
        end = time.monotonic() + seconds
        while (left := end - time.monotonic()) > 0:
            now = time.monotonic()
            if now - self._last_heartbeat >= 1.0 and self.tracks:
                self._last_heartbeat = now
                self.conn.mav.heartbeat_send(
                    mav.MAV_TYPE_GCS, mav.MAV_AUTOPILOT_INVALID, 0, 0, mav.MAV_STATE_ACTIVE
                )
            for track in self.tracks.values():
                if now - track.params_asked >= PARAM_REFRESH_S:
                    track.params_asked = now
                    self.conn.mav.param_request_list_send(track.sysid, 1)
            try:
                msg = self.conn.recv_match(blocking=True, timeout=min(left, 0.1))
            except mav.MAVError:
                continue
            if msg is None or msg.get_type() == "BAD_DATA" or msg.get_srcComponent() != 1:
                continue
            sysid = msg.get_srcSystem()
            if sysid not in self.tracks and msg.get_type() != "HEARTBEAT":
                continue
            self.tracks.setdefault(sysid, Track(sysid)).hear(msg, time.monotonic())

    def records(self) -> list[dict[str, Any]]:
        now = time.monotonic()
        return [self.tracks[sysid].record(now) for sysid in sorted(self.tracks)]


def _fmt(value: Any, spec: str = ".0f") -> str:
    if value is None:
        return "-"
    return format(value, spec) if isinstance(value, float) else str(value)


def table(records: list[dict[str, Any]]) -> Table:
    """The rich table of the vehicles."""
    grid = Table(title="skybridge monitor", expand=False)
    for column in (
        "sys", "mode", "armed", "roll", "pitch", "hdg", "lat", "lon", "alt ft", "kt",
        "fpm", "thr %", "tgt hdg", "tgt alt", "wp", "wp m", "xtrk m", "hb", "loss %",
    ):  # fmt: skip
        grid.add_column(column, justify="right")
    for r in records:
        link, mission = r["link"], r["mission"]
        item = "-" if mission["current"] is None else f"{mission['current']}/{mission['items']}"
        grid.add_row(
            str(r["sysid"]),
            _fmt(r["mode"]),
            {None: "-", True: "yes", False: "no"}[r["armed"]],
            _fmt(r["roll_deg"], ".1f"),
            _fmt(r["pitch_deg"], ".1f"),
            _fmt(r["heading_deg"]),
            _fmt(r["latitude_deg"], ".5f"),
            _fmt(r["longitude_deg"], ".5f"),
            _fmt(r["altitude_ft"]),
            _fmt(r["airspeed_kts"]),
            _fmt(r["climb_fpm"]),
            _fmt(r["throttle_pct"]),
            _fmt(r["target_heading_deg"]),
            _fmt(r["target_altitude_ft"]),
            item,
            _fmt(mission["distance_m"]),
            _fmt(mission["crosstrack_m"]),
            str(link["heartbeats"]),
            _fmt(link["loss_pct"], ".1f"),
        )
    return grid


def register(subparsers: argparse._SubParsersAction) -> None:
    parser = subparsers.add_parser(
        "monitor",
        help="a terminal ground station: a live table of the MAVLink vehicles heard",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    parser.add_argument(
        "--connect",
        default=DEFAULT_CONNECT,
        help=f"MAVLink connection, as pymavlink writes it (default {DEFAULT_CONNECT})",
    )
    parser.add_argument(
        "--once", action="store_true", help="print the vehicles once everything is heard, exit"
    )
    parser.add_argument("--json", action="store_true", help="with --once: print JSON")
    parser.add_argument(
        "--timeout",
        type=float,
        default=10.0,
        metavar="S",
        help="with --once: give up after S seconds (default 10)",
    )
    parser.set_defaults(handler=run)


def run(args: argparse.Namespace) -> int:
    console = Console(stderr=True)
    if not args.timeout > 0:
        return error(console, "--timeout must be > 0")
    try:
        station = GroundStation(args.connect)
    except ValueError as exc:
        return error(console, exc)
    try:
        if args.once:
            return _once(station, args, console)
        stop = threading.Event()
        restore = stop_on_signals(stop)
        try:
            with Live(table([]), console=Console(), refresh_per_second=4) as live:
                while not stop.is_set():
                    station.poll(0.25)
                    live.update(table(station.records()))
        finally:
            restore()
        return 0
    finally:
        station.close()


def _once(station: GroundStation, args: argparse.Namespace, console: Console) -> int:
    deadline = time.monotonic() + args.timeout
    first_heard = None
    while time.monotonic() < deadline:
        station.poll(0.1)
        if station.tracks and first_heard is None:
            first_heard = time.monotonic()
        # Listen at least 1.5 heartbeat periods, so that every vehicle on the link is heard.
        settled = first_heard is not None and time.monotonic() - first_heard > 1.5
        if settled and all(track.complete for track in station.tracks.values()):
            break
    if not station.tracks:
        console.print(
            f"[red]error:[/red] no MAVLink vehicle heard on {args.connect} in {args.timeout:g} s"
        )
        return 1
    records = station.records()
    if args.json:
        print(json.dumps({"vehicles": records}, indent=2))
    else:
        Console().print(table(records))
    return 0
