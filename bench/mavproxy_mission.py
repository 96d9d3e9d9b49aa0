"""MAVProxy itself uploads a mission to the learned autopilot and starts it, as a user would.

The stack as processes, as a user starts it: ``skybridge bridge --realtime`` (one C172 at
``--speed`` times real time, no episode limit), ``skybridge agent fly`` with the shipped
policy, ``skybridge mavlink`` sending to MAVProxy, and MAVProxy (the pip package ``MAVProxy``,
an optional extra: ``pip install -e '.[mavproxy]'``; it pulls OpenCV) driven through its own
command line: ``wp load`` of a QGC WPL 110 file, ``wp list``, ``mode auto``, and at the end
``rtl``. MAVProxy forwards what the vehicle sends to a pymavlink listener in this process,
which watches the flight.

The mission, from the start along its heading (ahead, right; km): home; waypoints at (3, 0),
(4.5, 1.5) 200 ft up, a 30 s loiter of 900 m around (5, 4), (2.5, 4.5), (0, 3) back down;
then return to launch. Printed: MAVProxy's own lines about the mission and the mode, each
MISSION_ITEM_REACHED in order with the distance from its waypoint at the last position
sample before it, and the RTL. Exit status 0 when every item was reached in order and the
aircraft went home.

    make mavproxy-mission    # installs the extra, then runs this
    python bench/mavproxy_mission.py [--speed 10] [--mavproxy PATH] [--router EP]
"""

from __future__ import annotations

import argparse
import contextlib
import math
import shutil
import socket
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

from hosts import start_bridge

from agent.policy import SHIPPED_C172_POLICY
from bridge.mavlink import mav, mavutil
from bridge.mavlink.fleet import MODE_AUTO, MODE_AUTOPILOT, MODE_RTL
from bridge.session import open_session
from sim.units import lat_lon_ahead, north_east_m

RADIUS_M = 250.0
WAYPOINT, LOITER_TIME, RTL = 16, 19, 20  # MAV_CMD_NAV_*
GLOBAL, RELATIVE = 0, 3  # MAV_FRAME_GLOBAL, MAV_FRAME_GLOBAL_RELATIVE_ALT


def free_udp_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as probe:
        probe.bind(("127.0.0.1", 0))
        return probe.getsockname()[1]


def mission_file(path: Path, start, home) -> tuple[Path, dict[int, tuple[float, float]]]:
    """The mission of the module docstring as MAVProxy's ``wp save`` writes it (QGC WPL
    110), and the waypoints' positions by item number."""
    lat0, lon0, course = start.lat / 1e7, start.lon / 1e7, start.hdg / 100

    def at(ahead_km: float, right_km: float) -> tuple[float, float]:
        return lat_lon_ahead(lat0, lon0, course, 1000.0 * ahead_km, 1000.0 * right_km)

    above = start.relative_alt / 1000.0  # metres above home
    climb = above + 60.0
    waypoints = {1: at(3, 0), 2: at(4.5, 1.5), 4: at(2.5, 4.5), 5: at(0, 3)}
    rows = [
        (GLOBAL, WAYPOINT, 0, 0, home.latitude / 1e7, home.longitude / 1e7, home.altitude / 1e3),
        (RELATIVE, WAYPOINT, 0, RADIUS_M, *waypoints[1], above),
        (RELATIVE, WAYPOINT, 0, RADIUS_M, *waypoints[2], climb),
        (RELATIVE, LOITER_TIME, 30, 0, *at(5, 4), climb),
        (RELATIVE, WAYPOINT, 0, RADIUS_M, *waypoints[4], climb),
        (RELATIVE, WAYPOINT, 0, RADIUS_M, *waypoints[5], above),
        (RELATIVE, RTL, 0, 0, 0.0, 0.0, 0.0),
    ]
    lines = ["QGC WPL 110"]
    for seq, (frame, command, p1, p2, lat, lon, alt) in enumerate(rows):
        p3 = 900 if command == LOITER_TIME else 0  # the loiter's radius
        current = 1 if seq == 0 else 0
        fields = (seq, current, frame, command, p1, p2, p3, 0, f"{lat:.7f}", f"{lon:.7f}", alt, 1)
        lines.append("\t".join(str(f) for f in fields))
    path.write_text("\n".join(lines) + "\n")
    return path, waypoints


class MavproxyShell:
    """MAVProxy with its command line on a pipe; its output lines are kept."""

    def __init__(self, command: list[str], cwd: Path) -> None:
        self.process = subprocess.Popen(
            command,
            cwd=cwd,
            stdin=subprocess.PIPE,
            stdout=subprocess.PIPE,
            stderr=subprocess.STDOUT,
            text=True,
        )
        self.lines: list[str] = []
        self._reader = threading.Thread(target=self._read, daemon=True)
        self._reader.start()

    def _read(self) -> None:
        for line in self.process.stdout:
            self.lines.append(line.rstrip())

    def send(self, line: str) -> None:
        self.process.stdin.write(line + "\n")
        self.process.stdin.flush()

    def wait_for(self, text: str, timeout: float) -> str | None:
        deadline = time.monotonic() + timeout
        seen = 0
        while time.monotonic() < deadline:
            for line in self.lines[seen:]:
                if text in line:
                    return line
            seen = len(self.lines)
            time.sleep(0.05)
        return None

    def close(self) -> None:
        with contextlib.suppress(BrokenPipeError, OSError):
            self.send("exit")
        try:
            self.process.wait(timeout=5)
        except subprocess.TimeoutExpired:
            self.process.kill()
            self.process.wait()


def skybridge(*args: str) -> list[str]:
    return [sys.executable, "-m", "skybridge", *args]


def main() -> int:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--speed", type=float, default=10.0, help="times real time (default 10)")
    beside = Path(sys.executable).parent / "mavproxy.py"  # the extra, in this environment
    parser.add_argument(
        "--mavproxy",
        default=str(beside) if beside.exists() else shutil.which("mavproxy.py"),
        help="MAVProxy's mavproxy.py (default: this Python's, else the one on PATH)",
    )
    parser.add_argument("--router", default="tcp/127.0.0.1:17525", help="where the router listens")
    args = parser.parse_args()
    if args.mavproxy is None or not Path(args.mavproxy).exists():
        parser.error("MAVProxy not found: pip install -e '.[mavproxy]', or give --mavproxy PATH")
    if not 1.0 <= args.speed <= 50.0:
        parser.error("--speed must be 1..50")
    vehicle_port, listen_port = free_udp_port(), free_udp_port()
    with contextlib.ExitStack() as stack:
        router = open_session("router", connect=[], listen=[args.router])
        stack.callback(router.close)
        processes = [
            start_bridge(args.router, "mav", 1, "--realtime", str(args.speed)),
            subprocess.Popen(
                skybridge(
                    "agent", "fly", "--policy", str(SHIPPED_C172_POLICY), "--bridge", "mav",
                    "--connect", args.router,
                ),
                stdout=subprocess.DEVNULL,
                stderr=subprocess.DEVNULL,
            ),
            subprocess.Popen(
                skybridge(
                    "mavlink", "--out", f"udpout:127.0.0.1:{vehicle_port}",
                    "--connect", args.router,
                ),
                stdout=subprocess.DEVNULL,
                stderr=subprocess.DEVNULL,
            ),
        ]  # fmt: skip
        for process in processes:
            stack.callback(process.wait, 10)
            stack.callback(process.terminate)
        folder = Path(stack.enter_context(tempfile.TemporaryDirectory()))
        listener = mavutil.mavlink_connection(f"udpin:127.0.0.1:{listen_port}", source_system=254)
        stack.callback(listener.close)
        mavproxy = MavproxyShell(
            [
                args.mavproxy, f"--master=udpin:127.0.0.1:{vehicle_port}",
                f"--out=udpout:127.0.0.1:{listen_port}", "--no-state", "--streamrate=-1",
            ],
            folder,
        )  # fmt: skip
        stack.callback(mavproxy.close)
        return fly(mavproxy, listener, folder, args.speed)


def fly(mavproxy: MavproxyShell, listener, folder: Path, speed: float) -> int:
    if _wait_mode(listener, MODE_AUTOPILOT, 60.0) is None:
        print("no vehicle flown by the autopilot heard through MAVProxy in 60 s; MAVProxy said:")
        print("\n".join(f"  | {line}" for line in mavproxy.lines))
        return 1
    start = listener.recv_match(type="GLOBAL_POSITION_INT", blocking=True, timeout=10.0)
    position = mav.MAVLINK_MSG_ID_GLOBAL_POSITION_INT  # at 50 Hz: 0.2 s of flight at 10x
    listener.mav.command_long_send(
        1, 1, mav.MAV_CMD_SET_MESSAGE_INTERVAL, 0, position, 2e4, 0, 0, 0, 0, 0
    )
    listener.mav.command_long_send(1, 1, mav.MAV_CMD_REQUEST_MESSAGE, 0, 242, 0, 0, 0, 0, 0, 0)
    home = listener.recv_match(type="HOME_POSITION", blocking=True, timeout=10.0)
    path, waypoints = mission_file(folder / "mission.txt", start, home)
    print(f"vehicle heard through MAVProxy; mission of {len(waypoints)} waypoints in {path.name}")
    mavproxy.send(f"wp load {path.name}")
    line = mavproxy.wait_for("Sent all", 20.0) or mavproxy.wait_for("Loaded", 1.0)
    print(f"MAVProxy wp load: {line}")
    mavproxy.send("wp list")
    listed = mavproxy.wait_for("Saved", 20.0) or mavproxy.wait_for("Requesting", 1.0)
    print(f"MAVProxy wp list: {listed}")
    mavproxy.send("mode auto")
    heartbeat = _wait_mode(listener, MODE_AUTO, 10.0)
    print(f"MAVProxy mode auto: {'AUTO' if heartbeat else 'no AUTO heartbeat'}")
    reached, at_reach, last = [], {}, start
    deadline = time.monotonic() + 1500.0 / speed
    while time.monotonic() < deadline and len(reached) < 5:
        msg = listener.recv_match(
            type=["GLOBAL_POSITION_INT", "MISSION_ITEM_REACHED"], blocking=True, timeout=1.0
        )
        if msg is None:
            continue
        if msg.get_type() == "GLOBAL_POSITION_INT":
            last = msg
            continue
        reached.append(msg.seq)
        if msg.seq in waypoints:
            north, east = north_east_m(*waypoints[msg.seq], last.lat / 1e7, last.lon / 1e7)
            at_reach[msg.seq] = math.hypot(north, east)
        where = (
            f"{at_reach[msg.seq]:.0f} m from it at the last position sample"
            if msg.seq in at_reach
            else "the loiter, its time flown"
        )
        print(f"MISSION_ITEM_REACHED {msg.seq}: {where}")
    went_home = _wait_mode(listener, MODE_RTL, 10.0) is not None
    mavproxy.send("rtl")  # MAVProxy's own rtl: answered (already RTL)
    ok = (
        reached == [1, 2, 3, 4, 5]
        and went_home
        and all(d <= RADIUS_M + 30 for d in at_reach.values())
    )
    print(f"reached {reached}, RTL after the mission: {went_home}; MAVProxy said:")
    for line in mavproxy.lines:  # less its countdowns of the distance and height to go
        if not (line.isdigit() or line.startswith("height ")):
            print(f"  | {line}")
    print("met" if ok else "NOT met")
    return 0 if ok else 1


def _wait_mode(listener, mode: int, timeout: float):
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        msg = listener.recv_match(type="HEARTBEAT", blocking=True, timeout=1.0)
        if msg is not None and msg.get_srcSystem() == 1 and msg.custom_mode == mode:
            return msg
    return None


if __name__ == "__main__":
    sys.exit(main())
