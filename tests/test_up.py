"""``skybridge up`` as a real process on free loopback ports: a pymavlink ground station and an
XPC client talk to its adapters while the shipped policy flies the mission; it stops by itself
after ``--duration`` or in order on SIGINT, and the MCAP is finished either way."""

from __future__ import annotations

import contextlib
import json
import re
import signal
import socket
import struct
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path

import pytest

from bridge.embedded import embedded_router
from bridge.mavlink import MODE_AUTOPILOT, mav, mavutil
from recordings.inspect import inspect_recording
from recordings.reader import iter_messages, open_recording
from sim.units import M_PER_FT
from skybridge.cli import main
from tests.bus import free_endpoint, stop
from tests.foxglove_ws import foxglove_client, free_port, read_client

SKYBRIDGE = Path(sys.executable).with_name("skybridge")
STOP_ORDER = ("autopilot", "xpc", "mavlink", "recorder", "bridge", "router")
STATE_KEY = "skybridge/c172/embedded/state"  # one States per step, of the one aircraft
EVENT_KEY = "skybridge/c172/embedded/0/event"
STATUS_KEY = "skybridge/agent/mission/status"
LOCATION_TOPIC = "foxglove/c172/embedded/0/location"
GETP = b"GETP\x00\x00"  # aircraft 0's position
LAYOUT = Path(__file__).parents[1] / "docs" / "foxglove-layout.json"


def free_udp_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as probe:
        probe.bind(("127.0.0.1", 0))
        return probe.getsockname()[1]


class Clients:
    """A MAVLink ground station and an XPC client on loopback, polled while ``up`` runs."""

    def __init__(self) -> None:
        self.mavlink_port, self.xpc_port = free_udp_port(), free_udp_port()
        self.gcs = mavutil.mavlink_connection(
            f"udpin:127.0.0.1:{self.mavlink_port}", source_system=255, source_component=190
        )
        self.xpc = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.xpc.bind(("127.0.0.1", 0))
        self.xpc.setblocking(False)
        self.received: dict[str, list] = {}
        self.posi: list[bytes] = []
        self._next_heartbeat = 0.0

    def arguments(self) -> list[str]:
        return [
            "--router", free_endpoint(),
            "--mavlink-out", f"udpout:127.0.0.1:{self.mavlink_port}",
            "--xpc-port", str(self.xpc_port),
        ]  # fmt: skip

    def poll(self) -> None:
        """Read what came, send a GCS heartbeat once a second and a GETP each time."""
        while (msg := self.gcs.recv_match(blocking=False)) is not None:
            self.received.setdefault(msg.get_type(), []).append(msg)
        if time.monotonic() >= self._next_heartbeat and "HEARTBEAT" in self.received:
            # A GCS heartbeat: udpin replies to the adapter's address, learnt from its messages.
            self.gcs.mav.heartbeat_send(mav.MAV_TYPE_GCS, mav.MAV_AUTOPILOT_INVALID, 0, 0, 0)
            self._next_heartbeat = time.monotonic() + 1.0
        with contextlib.suppress(BlockingIOError, ConnectionRefusedError):
            while True:
                self.posi.append(self.xpc.recv(1024))
        with contextlib.suppress(OSError):
            self.xpc.sendto(GETP, ("127.0.0.1", self.xpc_port))

    def close(self) -> None:
        self.gcs.close()
        self.xpc.close()


@contextlib.contextmanager
def skybridge_up(cwd: Path, *args: str) -> Iterator[tuple[subprocess.Popen, Clients]]:
    clients = Clients()
    process = subprocess.Popen(
        [str(SKYBRIDGE), "up", *clients.arguments(), *args],
        cwd=cwd,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    try:
        yield process, clients
    finally:
        stop(process)
        clients.close()


def stop_lines(output: str) -> list[str]:
    return re.findall(r"^stopped (\w+):", output, flags=re.MULTILINE)


def check_ground_station_and_xpc(clients: Clients) -> None:
    heartbeats = [m for m in clients.received["HEARTBEAT"] if m.get_srcSystem() == 1]
    assert heartbeats
    assert heartbeats[-1].type == mav.MAV_TYPE_FIXED_WING
    position = clients.received["GLOBAL_POSITION_INT"][-1]
    assert 5000 < position.alt / 1000 / M_PER_FT < 7000  # mm above sea level, around 6000 ft
    reply = clients.posi[-1]  # the first may come before the autopilot's first reset
    assert len(reply) == 34
    assert reply[:4] == b"POSI"
    altitude_m = struct.unpack_from("<fff", reply, 6)[2]
    assert 5000 < altitude_m / M_PER_FT < 7000
    # The XPC client sees the autopilot fly (it moves the lockstep aircraft, not the adapter).
    positions = {struct.unpack_from("<ff", r, 6) for r in clients.posi}
    assert len(positions) > 10


def flight_paths(layout: dict) -> list[str]:
    """The topics and message paths of a layout's flight tab (the first)."""
    found: list[str] = []

    def walk(node: object) -> None:
        if isinstance(node, dict):
            found.extend(
                node[key] for key in ("value", "followTopic", "topicToRender") if key in node
            )
            for child in node.values():
                walk(child)
        elif isinstance(node, list):
            for child in node:
                walk(child)

    walk(layout["content"]["tabs"][0])
    return found


def recorded(path: Path, topic: str) -> list[dict]:
    with open_recording(path) as reader:
        return [json.loads(m.data) for _, _, m in iter_messages(reader, [topic])]


def test_up_runs_the_stack_flies_the_mission_and_stops_by_itself(tmp_path):
    # 170 simulated seconds (every waypoint) at 40x: at least 4.25 s of wall clock to talk in.
    port = free_port()
    foxglove = None  # Foxglove's client, once the MAVLink adapter (started after it) is heard
    flight = ("--duration", "170", "--speed", "40", "--foxglove", "--foxglove-port", str(port))
    with skybridge_up(tmp_path, *flight) as (process, clients):
        deadline = time.monotonic() + 60
        while process.poll() is None and time.monotonic() < deadline:
            clients.poll()
            if foxglove is None and "HEARTBEAT" in clients.received:
                url = f"ws://127.0.0.1:{port}"
                foxglove = foxglove_client(url, 5, 30, STATE_KEY, LOCATION_TOPIC, STATUS_KEY)
            time.sleep(0.05)
        output, errors = process.communicate(timeout=10)
    assert process.returncode == 0, errors
    check_ground_station_and_xpc(clients)
    # The live Foxglove server served the flight: the aircraft, its track and the autopilot.
    channels, messages = read_client(foxglove)
    assert {m["topic"] for m in messages} == {STATE_KEY, LOCATION_TOPIC, STATUS_KEY}
    # docs/foxglove-layout.json names only what the stack serves: its flight tab's topics are
    # advertised, and the telemetry it plots is in the aircraft's state.
    telemetry = json.loads(next(m["text"] for m in messages if m["topic"] == STATE_KEY))
    fields = telemetry["states"][0]["telemetry"]
    for path in flight_paths(json.loads(LAYOUT.read_text())):
        topic, _, field = path.partition(".")
        assert topic in channels, path
        if field:
            assert field.rsplit(".", 1)[-1] in fields, path

    assert "stopping everything in order (end of flight)" in output
    stop_order = ("autopilot", "xpc", "mavlink", "foxglove", "recorder", "bridge", "router")
    assert stop_lines(output) == list(stop_order)
    table = output[
        output.index("skybridge up: c172-residual-ppo flies the mission, 40x real time") :
    ]
    for service in stop_order:
        assert re.search(rf"^│ {service} +│ stopped", table, flags=re.MULTILINE), service
    (run,) = tmp_path.glob("runs/up-*")  # the default output folder
    printed = " ".join(output.split())  # rich wraps long lines
    for line in (f"recording: runs/{run.name}/flight.mcap", f"plot: runs/{run.name}/flight.png"):
        assert line in printed
    assert f"summary: runs/{run.name}/summary.json" in printed
    assert (run / "flight.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"

    summary = json.loads((run / "summary.json").read_text())
    assert (summary["outcome"], summary["duration_s"], summary["steps"]) == (
        "time_limit",
        170,
        1700,
    )
    assert (summary["targets_put"], summary["stopped_by"]) == (3, "end of flight")
    assert "ground stations seen: 1" in summary["services"]["mavlink"]
    handled = int(summary["services"]["xpc"].split()[0])
    assert handled >= len(clients.posi) >= 1

    mcap = run / "flight.mcap"
    found = inspect_recording(mcap)  # finished: it has its summary and statistics
    counts = {t.topic: t.messages for t in found.topics}
    assert counts[STATE_KEY] == 1701  # the reset and every step
    assert [(e.seed, e.steps, e.outcome) for e in found.episodes] == [("0", 1700, "time_limit")]
    # The mission's targets went agent key -> autopilot -> bridge, whose events were recorded.
    assert counts["skybridge/agent/mission/target"] == 3
    changes = [e["detail"] for e in recorded(mcap, EVENT_KEY) if e["kind"] == "target_change"]
    assert changes == [
        "heading_deg=254 altitude_ft=6000",
        "heading_deg=254 altitude_ft=6300",
        "heading_deg=164 altitude_ft=6000",
    ]


def test_sigint_stops_everything_in_order_and_finishes_the_recording(tmp_path):
    out = tmp_path / "out"
    with skybridge_up(tmp_path, "--speed", "20", "--out", str(out)) as (process, clients):
        deadline = time.monotonic() + 30
        flying = False  # the autopilot's status reached the adapter: its HEARTBEAT says so
        while not flying and process.poll() is None and time.monotonic() < deadline:
            clients.poll()
            flying = any(
                m.custom_mode == MODE_AUTOPILOT for m in clients.received.get("HEARTBEAT", [])
            )
            time.sleep(0.05)
        assert flying, process.stderr.read() if process.poll() is not None else "not flying"
        time.sleep(1.0)
        process.send_signal(signal.SIGINT)
        output, errors = process.communicate(timeout=20)
    assert process.returncode == 0, errors
    assert "stopping everything in order (signal)" in output
    assert stop_lines(output) == list(STOP_ORDER)
    summary = json.loads((out / "summary.json").read_text())
    assert (summary["outcome"], summary["stopped_by"]) == ("stopped", "signal")
    steps = summary["steps"]
    assert steps > 50  # over 5 simulated seconds flown before the stop

    # A finished file with every step up to the stop, then the autopilot's "stopped" status:
    # the agent stopped before the recorder did.
    mcap = out / "flight.mcap"
    found = inspect_recording(mcap)
    assert [(e.episode, e.outcome) for e in found.episodes] == [(1, "unfinished")]
    states = [state for message in recorded(mcap, STATE_KEY) for state in message["states"]]
    assert [s["step"] for s in states] == list(range(steps + 1))
    statuses = recorded(mcap, STATUS_KEY)
    assert statuses[-1]["mode"] == "stopped"
    assert all(s["mode"] == "autopilot" for s in statuses[:-1])


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (["--duration", "0"], "--duration must be > 0"),
        (["--speed", "-1"], "--speed must be >= 0"),
        (["--xpc-port", "70000"], "--xpc-port must be 0..65535"),
        (["--policy", "nope.pt"], "no such file"),
    ],
)
def test_up_rejects_bad_input_before_starting_anything(tmp_path, capsys, args, message):
    assert main(["up", "--out", str(tmp_path), *args]) == 2
    assert message in capsys.readouterr().err
    assert not list(tmp_path.iterdir())  # nothing started, nothing written


@pytest.mark.parametrize("adapter", ["xpc", "mavlink"])
def test_a_taken_port_is_a_clear_error_and_what_started_stops(tmp_path, capsys, adapter):
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as taken:
        taken.bind(("127.0.0.1", 0))
        port = taken.getsockname()[1]
        option = (
            ["--xpc-port", str(port)]
            if adapter == "xpc"
            else ["--mavlink-out", f"udpin:127.0.0.1:{port}"]
        )
        code = main(["up", "--out", str(tmp_path), "--router", free_endpoint(), *option])
    printed = capsys.readouterr()
    assert code == 2
    assert f"error: {adapter}: cannot" in " ".join(printed.err.split())
    assert f"127.0.0.1:{port}" in printed.err
    assert "Traceback" not in printed.out + printed.err
    before = ("mavlink", "recorder", "bridge", "router") if adapter == "xpc" else STOP_ORDER[3:]
    assert stop_lines(printed.out) == list(before)  # what started before it, stopped in order
    inspect_recording(tmp_path / "flight.mcap")  # finished, though nothing flew


def test_a_malformed_router_endpoint_is_the_routers_error_not_a_join(tmp_path, capsys):
    assert main(["up", "--out", str(tmp_path), "--router", "garbage"]) == 2
    err = " ".join(capsys.readouterr().err.split())
    assert "error: router: cannot open a Zenoh router session" in err
    assert "Endpoints must be of the form <protocol>/<address>[?<metadata>]: garbage" in err
    assert ".rs:" not in err  # no Rust source locations, no parser debug output
    assert "Json5Err" not in err


def test_embedded_router_hosts_a_free_endpoint_and_joins_a_taken_or_remote_one(router_endpoint):
    free = free_endpoint()
    with embedded_router(free) as hosted:
        assert hosted is not None  # nothing listened there: it hosts the router
        with embedded_router(free) as joined:
            assert joined is None  # now taken: it joins
    with embedded_router(router_endpoint) as joined:
        assert joined is None
    with embedded_router("tcp/192.0.2.1:7447") as joined:  # TEST-NET-1: never this machine's
        assert joined is None
    with pytest.raises(ValueError, match="Endpoints must be of the form"), embedded_router("x"):
        pass
