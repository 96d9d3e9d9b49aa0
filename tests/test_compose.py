"""docker/compose.yaml and docker/Dockerfile, checked without a Docker engine.

The compose file is validated against the Compose specification's JSON Schema (the copy that
check-jsonschema vendors), then held to what the schema cannot say: each service runs a
command line that ``skybridge``'s own parser accepts, each is probed through the liveliness
token it declares, dependencies wait for health, the recorder may finish its file, MAVLink is
signed. The end-to-end test starts every service's command as a local process (tests/compose.py
says what it rewrites) and checks the stack works.

The Zenoh configs come from docker/zenoh/, as in Compose; ``SKYBRIDGE_ZENOH_DIR`` points the
end-to-end test at another folder, as it points Compose at one.
"""

from __future__ import annotations

import contextlib
import copy
import importlib.metadata
import importlib.resources
import json
import os
import re
import signal
import socket
import struct
import subprocess
import time
import tomllib
from pathlib import Path

import jsonschema
import pytest
from pymavlink import mavutil
from pymavlink.dialects.v20 import ardupilotmega as mav

from bridge.mavlink import MODE_AUTOPILOT
from bridge.protocol import AgentKeys, AgentStatus, Keys, ServiceKeys, States, decode
from bridge.sims import parse_sim
from recordings.reader import iter_messages, open_recording
from skybridge.cli import build_parser
from skybridge.service import MODE_VARIABLE
from tests.bus import free_endpoint, wait_until
from tests.compose import (
    REPO,
    LocalStack,
    duration_s,
    interpolate,
    load_compose,
    start_waves,
)
from tests.foxglove_ws import foxglove_client, free_port, read_client

DOCKERFILE = REPO / "docker" / "Dockerfile"
MAKEFILE = REPO / "Makefile"
ROUTER = "router"
SERVICE_KINDS = {"record": "recorder", "mavlink": "mavlink", "xpc": "xpc", "foxglove": "foxglove"}
# `skybridge record` finishes its file 0.2 s after SIGTERM (194 000 messages, 58 MB):
# the recorder's grace period leaves a wide margin.
RECORDER_GRACE_S = 30.0
COMPOSE_DEFAULT_GRACE_S = 10.0
KEY = bytes(range(32))
FLIGHT_S = 3.0  # the end-to-end test's flight, from the agent's first healthy probe


def compose_schema() -> dict:
    vendored = importlib.resources.files("check_jsonschema.builtin_schemas.vendor")
    return json.loads(vendored.joinpath("compose-spec.json").read_text())


def schema_errors(model: dict) -> list[str]:
    schema = compose_schema()
    validator = jsonschema.validators.validator_for(schema)
    checker = validator(schema, format_checker=validator.FORMAT_CHECKER)
    return [f"{list(e.absolute_path)}: {e.message}" for e in checker.iter_errors(model)]


@pytest.fixture(scope="module")
def model() -> dict:
    """The compose model with every setting at its default."""
    return load_compose(env={})


def clients(model: dict) -> dict[str, dict]:
    return {name: s for name, s in model["services"].items() if name != ROUTER}


def parse(argv: list[str]):
    """``skybridge ARGV`` parsed by the real parser; a rejected line fails the test."""
    assert argv[0] == "skybridge", argv
    try:
        return build_parser(argv[1]).parse_args(argv[1:])
    except SystemExit as exc:
        pytest.fail(f"skybridge rejects {argv} (exit {exc.code}, its reason on stderr)")


def bus_commands(args) -> list:
    """The parsed bus command lines: for ``agent service``, both of its modes'."""
    if args.command == "agent" and args.agent_command == "service":
        return [args.fly, args.train]
    return [args]


def declared_token(args) -> str:
    """The liveliness token the command holds while it runs."""
    if args.command == "bridge":
        return Keys(parse_sim(args.sim)[0].name, args.name, args.prefix).base
    if args.command == "agent":  # both modes hold the same token
        (agent,) = {(mode.name, mode.prefix) for mode in bus_commands(args)}
        return AgentKeys(*agent).base
    return ServiceKeys(SERVICE_KINDS[args.command], args.name, args.prefix).token


# -- the file ----------------------------------------------------------------------------------


def test_compose_file_is_valid_against_the_compose_specification(model):
    assert schema_errors(model) == []
    raw = load_compose(env={"SKYBRIDGE_C172_COUNT": "16", "SKYBRIDGE_AGENT_MODE": "train"})
    assert schema_errors(raw) == []
    assert "16" in raw["services"]["bridge"]["command"]


@pytest.mark.parametrize(
    ("break_it", "complaint"),
    [
        (lambda m: m["services"]["bridge"].update(comand=["skybridge"]), "'comand' was unexpected"),
        (
            lambda m: m["services"]["agent"]["depends_on"]["bridge"].update(condition="healthy"),
            "['services', 'agent', 'depends_on']",
        ),
        (
            lambda m: m["services"]["router"]["healthcheck"].update(retries=[3]),
            "['services', 'router', 'healthcheck', 'retries']",
        ),
    ],
)
def test_the_validator_catches_a_broken_file(model, break_it, complaint):
    broken = copy.deepcopy(model)
    break_it(broken)
    errors = schema_errors(broken)
    assert errors
    assert any(complaint in error for error in errors), errors


def test_interpolation_follows_compose():
    env = {"SET": "x", "EMPTY": ""}
    assert interpolate("${SET:-d} ${UNSET:-d} ${EMPTY:-d} ${EMPTY-d} $SET $$SET", env) == (
        "x d d  x $SET"
    )
    with pytest.raises(ValueError, match="UNSET is required: give it"):
        interpolate("${UNSET:?give it}", env)
    with pytest.raises(ValueError, match="invalid interpolation"):
        interpolate("cost: 5$", env)


def test_every_service_but_the_router_runs_a_skybridge_command_line(model):
    for name, service in clients(model).items():
        args = parse(service["command"])
        for command in bus_commands(args):
            assert str(command.zenoh_config).startswith("/etc/skybridge/zenoh/"), name
            assert command.connect == ["tcp/router:7447"], name


def test_the_agent_flies_or_trains_as_its_environment_variable_says(model):
    agent = model["services"]["agent"]
    assert agent["environment"] == {MODE_VARIABLE: "fly"}
    args = parse(agent["command"])
    assert args.fly.handler.__module__ == "skybridge.fly"
    assert args.train.handler.__module__ == "skybridge.train"
    assert args.train.remote
    assert load_compose(env={MODE_VARIABLE: "train"})["services"]["agent"]["environment"] == {
        MODE_VARIABLE: "train"
    }


def test_every_healthcheck_probes_the_token_its_service_declares(model):
    for name, service in clients(model).items():
        kind, *probe = service["healthcheck"]["test"]
        assert kind == "CMD", name
        health = parse(probe)
        assert health.command == "health", name
        args = parse(service["command"])
        assert health.token == declared_token(args), name
        for command in bus_commands(args):  # the same identity, through the same router
            assert (health.zenoh_config, health.connect) == (command.zenoh_config, command.connect)
        timeout = duration_s(service["healthcheck"]["timeout"])
        assert health.timeout < timeout, name
    router_probe = model["services"][ROUTER]["healthcheck"]["test"]
    assert router_probe[0] == "CMD-SHELL"
    assert "http://127.0.0.1:8000/@/local/router" in router_probe[1]
    assert "127.0.0.1:8000" in model["services"][ROUTER]["command"]  # where the REST API is


def test_every_dependency_waits_for_a_healthy_service(model):
    for name, service in clients(model).items():
        assert ROUTER in service["depends_on"], name
        for dependency, condition in service["depends_on"].items():
            assert condition == {"condition": "service_healthy"}, (name, dependency)
            assert dependency in model["services"], (name, dependency)
    assert start_waves(model["services"])[0] == [ROUTER]


def test_the_recorder_may_finish_its_file_and_signals_reach_every_process(model):
    services = model["services"]
    assert duration_s(services["recorder"]["stop_grace_period"]) >= RECORDER_GRACE_S
    assert all(s["init"] for s in services.values())  # SIGTERM reaches the process


def test_each_service_runs_as_its_own_zenoh_identity_with_its_file_mounted(model):
    identities = {}
    for name, service in clients(model).items():
        (identity,) = {str(c.zenoh_config) for c in bus_commands(parse(service["command"]))}
        mounted = {secret["target"] for secret in service["secrets"]}
        assert identity in mounted, name
        identities[name] = Path(identity).stem
    # The adapters have identities of their own, with only the rights their protocols need
    # (docs/security.md); only the agent steps and resets; the recorder reads.
    assert identities == {
        "bridge": "bridge-c172",
        "bridge-drone": "bridge-drone",
        "bridge-swarm": "bridge-swarm",
        "agent": "agent",
        "recorder": "recorder",
        "mavlink": "mavlink",
        "xpc": "xpc",
        "foxglove": "foxglove",
    }


def test_mavlink_is_signed_and_the_adapters_ports_are_published(model):
    services = model["services"]
    mavlink = parse(services["mavlink"]["command"])
    key_mounts = [s for s in services["mavlink"]["secrets"] if s["source"] == "mavlink-signing-key"]
    assert [str(mavlink.signing_key)] == [s["target"] for s in key_mounts]
    assert mavlink.out == "udpin:0.0.0.0:14550"
    assert services["mavlink"]["ports"] == ["14550:14550/udp"]
    xpc = parse(services["xpc"]["command"])
    assert (xpc.host, xpc.port) == ("0.0.0.0", 49009)
    assert services["xpc"]["ports"] == ["127.0.0.1:49009:49009/udp"]  # no authentication
    foxglove = parse(services["foxglove"]["command"])
    assert (foxglove.host, foxglove.port) == ("0.0.0.0", 8765)
    assert services["foxglove"]["ports"] == ["127.0.0.1:8765:8765/tcp"]  # no authentication
    assert services[ROUTER]["ports"] == ["127.0.0.1:7447:7447/tcp"]


def test_the_router_image_is_the_zenohd_of_the_python_release(model):
    router = model["services"][ROUTER]
    assert router["image"] == f"eclipse/zenoh:{importlib.metadata.version('eclipse-zenoh')}"
    mounts = {v["target"]: v for v in router["volumes"]}
    assert mounts["/etc/skybridge/zenoh"]["read_only"] is True
    assert router["command"][:2] == ["-c", "/etc/skybridge/zenoh/router.json5"]


def test_the_dockerfile_installs_the_cpu_torch_pin_and_runs_as_a_user():
    pin = re.search(r"pip install --quiet (torch==\S+)", MAKEFILE.read_text())[1]
    lines = [line.strip() for line in DOCKERFILE.read_text().splitlines()]
    instructions = [line for line in lines if line and not line.startswith("#")]
    assert instructions[0].startswith("FROM python:3.11-slim")
    torch_line = next(i for i, line in enumerate(instructions) if "torch" in line)
    assert instructions[torch_line].split() == [
        "RUN",
        "pip",
        "install",
        "--index-url",
        "https://download.pytorch.org/whl/cpu",
        pin,
    ]
    project_line = next(
        i for i, line in enumerate(instructions) if "pip install --no-deps ." in line
    )
    assert torch_line < project_line
    users = [i for i, line in enumerate(instructions) if line.startswith("USER ")]
    assert users
    assert users[-1] > project_line
    assert instructions[users[-1]].split()[1] not in ("root", "0")
    assert "ENTRYPOINT []" in instructions
    ignored = (REPO / ".dockerignore").read_text().split()
    assert {".venv", "runs", ".git", "docker/zenoh", "docker/secrets"} <= set(ignored)
    # Every package the project installs is in the image (the application's too).
    found = tomllib.loads((REPO / "pyproject.toml").read_text())["tool"]["setuptools"]
    packages = {pattern.rstrip("*") for pattern in found["packages"]["find"]["include"]}
    copied = {line.split()[1] for line in instructions[:project_line] if line.startswith("COPY")}
    assert packages <= copied


# -- the stack, as local processes --------------------------------------------------------------


def free_udp_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as probe:
        probe.bind(("127.0.0.1", 0))
        return probe.getsockname()[1]


def accepts(endpoint: str) -> bool:
    """Whether a TCP endpoint ``tcp/HOST:PORT`` accepts a connection."""
    host, port = endpoint.removeprefix("tcp/").rsplit(":", 1)
    with socket.socket() as probe:
        return probe.connect_ex((host, int(port))) == 0


class Processes:
    """The stack's processes, each logging into its own file."""

    def __init__(self, stack: LocalStack, logs: Path) -> None:
        self.stack, self.logs = stack, logs
        self.running: dict[str, subprocess.Popen] = {}

    def start(self, name: str) -> None:
        log = (self.logs / f"{name}.log").open("w")
        self.running[name] = subprocess.Popen(
            self.stack.command(name),
            cwd=self.stack.cwd(name, self.logs),
            env=self.stack.environment(name),
            stdout=log,
            stderr=subprocess.STDOUT,
        )
        log.close()

    def log(self, name: str) -> str:
        return (self.logs / f"{name}.log").read_text()[-3000:]

    def check_alive(self) -> None:
        for name, process in self.running.items():
            assert process.poll() is None, f"{name} exited {process.returncode}:\n{self.log(name)}"

    def wait_healthy(self, names: list[str], timeout: float = 60.0) -> None:
        """Run each service's healthcheck command until it passes, all at once."""
        pending, deadline = set(names), time.monotonic() + timeout
        while pending and time.monotonic() < deadline:
            self.check_alive()
            probes = {
                name: subprocess.Popen(
                    self.stack.healthcheck(name),
                    stdout=subprocess.DEVNULL,
                    stderr=subprocess.DEVNULL,
                )
                for name in sorted(pending)
            }
            pending -= {n for n, probe in probes.items() if probe.wait(timeout=30) == 0}
        assert not pending, f"not healthy within {timeout} s: {sorted(pending)}"

    def stop(self, name: str, grace_s: float) -> float:
        """SIGTERM, as ``docker compose stop``: the seconds it took to exit, with status 0."""
        process, started = self.running.pop(name), time.monotonic()
        process.send_signal(signal.SIGTERM)
        try:
            returncode = process.wait(timeout=grace_s)
        except subprocess.TimeoutExpired:
            process.kill()
            process.wait()
            pytest.fail(f"{name} still ran {grace_s} s after SIGTERM:\n{self.log(name)}")
        assert returncode == 0, f"{name} exited {returncode}:\n{self.log(name)}"
        return time.monotonic() - started

    def kill_all(self) -> None:
        for process in self.running.values():
            process.kill()
            process.wait()


def signed_heartbeat_from_vehicle(port: int, timeout: float = 20.0):
    """A ground station on loopback, signing with KEY, as QGroundControl set up with it: it
    sends its heartbeat to the adapter's port, and returns the first valid signed HEARTBEAT
    of a vehicle flown by a policy (custom mode AUTOPILOT)."""
    gcs = mavutil.mavlink_connection(
        f"udpout:127.0.0.1:{port}", source_system=255, source_component=190, dialect="ardupilotmega"
    )
    try:
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            if gcs.mav.signing.secret_key is None and gcs.WIRE_PROTOCOL_VERSION == "2.0":
                gcs.setup_signing(KEY, sign_outgoing=True)  # pymavlink has switched to v2
            gcs.mav.heartbeat_send(mav.MAV_TYPE_GCS, mav.MAV_AUTOPILOT_INVALID, 0, 0, 0)
            msg = gcs.recv_match(type="HEARTBEAT", blocking=True, timeout=0.5)
            if msg is not None and msg.get_signed() and msg.custom_mode == MODE_AUTOPILOT:
                return msg
        raise AssertionError(f"no signed HEARTBEAT of a flown vehicle within {timeout} s")
    finally:
        gcs.close()


def xpc_position(port: int, timeout: float = 10.0) -> tuple[float, float, float]:
    """An XPC GETP of aircraft 0: the 34-byte POSI reply's latitude, longitude and altitude."""
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as client:
        client.bind(("127.0.0.1", 0))
        client.settimeout(1.0)
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            client.sendto(struct.pack("<4sxB", b"GETP", 0), ("127.0.0.1", port))
            with contextlib.suppress(TimeoutError):
                reply = client.recvfrom(65535)[0]
                header, _gear_handle, lat, lon, alt_m, *_ = struct.unpack("<4sxBfffffff", reply)
                assert header == b"POSI"
                return lat, lon, alt_m
    raise AssertionError(f"no GETP reply within {timeout} s")


def test_every_compose_service_runs_locally_end_to_end(tmp_path):
    key_file, runs = tmp_path / "mavlink-signing.key", tmp_path / "runs"
    key_file.write_text(KEY.hex())
    runs.mkdir()
    env = {"SKYBRIDGE_MAVLINK_KEY": str(key_file), "SKYBRIDGE_RUNS": str(runs)}
    if "SKYBRIDGE_ZENOH_DIR" in os.environ:
        env["SKYBRIDGE_ZENOH_DIR"] = os.environ["SKYBRIDGE_ZENOH_DIR"]
    model = load_compose(env)
    mavlink_port, xpc_port, foxglove_port = free_udp_port(), free_udp_port(), free_port()
    ports = {14550: mavlink_port, 49009: xpc_port, 8765: foxglove_port}
    stack = LocalStack(model, free_endpoint(), ports)
    for name in model["services"]:
        for target, source in stack.mounts(name).items():
            assert source.exists(), f"{name}: {source}, mounted at {target}, is missing"
    waves = start_waves(model["services"])
    processes = Processes(stack, tmp_path)
    try:
        processes.start(ROUTER)
        assert wait_until(lambda: accepts(stack.router_endpoint), 30.0)
        for wave in waves[1:]:
            for name in wave:
                processes.start(name)
            processes.wait_healthy(wave)
        flying_since = time.monotonic()  # the agent is healthy: it flies c172/0 in real time

        heartbeat = signed_heartbeat_from_vehicle(mavlink_port)
        assert heartbeat.get_signed()
        assert heartbeat._header.incompat_flags & mav.MAVLINK_IFLAG_SIGNED
        lat, lon, alt_m = xpc_position(xpc_port)
        assert -90 < lat < 90
        assert -180 < lon < 180
        assert 100 < alt_m < 6000
        # Foxglove, live: c172/0's track and the autopilot's status.
        location, status = "foxglove/c172/c172/0/location", "skybridge/agent/agent/status"
        url = f"ws://127.0.0.1:{foxglove_port}"
        _, messages = read_client(foxglove_client(url, 3, 20, location, status))
        assert {m["topic"] for m in messages} == {location, status}
        time.sleep(max(0.0, flying_since + FLIGHT_S - time.monotonic()))
        processes.check_alive()

        stopped_in = {}
        for wave in reversed(waves):
            for name in wave:
                grace = model["services"][name].get("stop_grace_period", "10s")
                stopped_in[name] = processes.stop(name, duration_s(grace))
    finally:
        processes.kill_all()

    (recording,) = runs.glob("record-*.mcap")
    states, statuses = [], []
    with open_recording(recording) as reader:  # finished: footer, summary and index
        for _, channel, message in iter_messages(reader):
            if channel.topic == "skybridge/c172/c172/state":
                states += [s for s in decode(message.data, States).states if s.instance == 0]
            elif channel.topic == "skybridge/agent/agent/status":
                statuses.append(decode(message.data, AgentStatus))
    assert len(states) > FLIGHT_S * 10 / 2  # 10 Hz in real time, with a margin
    assert states[-1].step > states[0].step  # the agent flies c172/0
    assert any(s.mode == "autopilot" for s in statuses)
    assert statuses[-1].mode == "stopped"  # the agent stopped before the recorder
    assert stopped_in["recorder"] < RECORDER_GRACE_S
