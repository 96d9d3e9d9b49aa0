"""docker/compose.yaml read as Docker Compose reads it, and its services as local processes.

:func:`load_compose` parses the YAML (ruamel.yaml, which check-jsonschema brings: YAML 1.2 and
merge keys, as Compose) and interpolates ``${VAR}``, ``${VAR:-default}``, ``${VAR-default}``,
``${VAR:?error}``, ``${VAR?error}``, ``$VAR`` and ``$$`` in every value from a given
environment; any other use of ``$`` is an error, as in Compose.

:class:`LocalStack` turns a service's command (and its healthcheck) into a local command line
with three rewrites and no other change: the router's address ``tcp/router:7447`` becomes a
loopback endpoint, a container path becomes the host path mounted there (bind volumes,
secrets, and ``/app``, the image's copy of this repository), and a published container port
becomes a free loopback port (``0.0.0.0`` becomes ``127.0.0.1``). The router service (the
zenohd image) becomes ``skybridge router`` with the same config file, listening on the
loopback endpoint.
"""

from __future__ import annotations

import os
import re
import sys
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from ruamel.yaml import YAML

REPO = Path(__file__).parents[1]
COMPOSE_FILE = REPO / "docker" / "compose.yaml"
IMAGE_WORKDIR = "/app"  # docker/Dockerfile's WORKDIR, where the image holds this repository
ROUTER_ADDRESS = "tcp/router:7447"  # the router as the other containers reach it
ROUTER_COMMAND = ["-c", "/etc/skybridge/zenoh/router.json5", "--rest-http-port", "127.0.0.1:8000"]

_VARIABLE = re.compile(
    r"\$(?:(?P<escaped>\$)"
    r"|\{(?P<braced>[A-Za-z_][A-Za-z0-9_]*)(?:(?P<op>:?[-?])(?P<arg>[^}]*))?\}"
    r"|(?P<named>[A-Za-z_][A-Za-z0-9_]*)"
    r"|(?P<invalid>))"
)
_DURATION = re.compile(r"(\d+(?:\.\d+)?)(us|ms|s|m|h)")
_UNITS = {"us": 1e-6, "ms": 1e-3, "s": 1.0, "m": 60.0, "h": 3600.0}


def interpolate(text: str, env: dict[str, str]) -> str:
    """``text`` with its variables substituted from ``env``, as Compose does."""

    def substitute(match: re.Match) -> str:
        if match["escaped"]:
            return "$"
        if match["invalid"] is not None:
            raise ValueError(f"invalid interpolation in {text!r}")
        name = match["braced"] or match["named"]
        value, op = env.get(name), match["op"] or ""
        missing = value is None or (op.startswith(":") and value == "")
        if op.endswith("-"):
            return match["arg"] if missing else value
        if op.endswith("?") and missing:
            raise ValueError(f"{name} is required: {match['arg']}")
        return value or ""

    return _VARIABLE.sub(substitute, text)


def _interpolate_all(node: Any, env: dict[str, str]) -> Any:
    if isinstance(node, str):
        return interpolate(node, env)
    if isinstance(node, dict):
        return {key: _interpolate_all(value, env) for key, value in node.items()}
    if isinstance(node, list):
        return [_interpolate_all(value, env) for value in node]
    return node


def load_compose(env: dict[str, str], path: Path = COMPOSE_FILE) -> dict[str, Any]:
    """The compose model: parsed, merge keys resolved, every value interpolated from ``env``."""
    return _interpolate_all(YAML(typ="safe").load(path.read_text()), env)


def duration_s(text: str) -> float:
    """A Compose duration such as ``30s`` or ``1m30s``, in seconds."""
    parts = _DURATION.findall(text)
    if not parts or "".join(number + unit for number, unit in parts) != text:
        raise ValueError(f"not a Compose duration: {text!r}")
    return sum(float(number) * _UNITS[unit] for number, unit in parts)


def start_waves(services: dict[str, Any]) -> list[list[str]]:
    """Services grouped as Compose starts them: each group once the ones before are healthy."""
    started: list[str] = []
    waves = []
    while len(started) < len(services):
        wave = sorted(
            name
            for name, service in services.items()
            if name not in started and set(service.get("depends_on", {})) <= set(started)
        )
        if not wave:
            raise ValueError(f"depends_on has a cycle among {sorted(set(services) - set(started))}")
        waves.append(wave)
        started += wave
    return waves


def published_ports(service: dict[str, Any]) -> list[int]:
    """The container ports a service publishes (``[IP:]HOST:CONTAINER[/PROTOCOL]``)."""
    return [int(str(port).split("/")[0].rsplit(":", 1)[1]) for port in service.get("ports", [])]


@dataclass
class LocalStack:
    """The services of ``model`` as local processes around a router on ``router_endpoint``;
    ``host_ports`` maps each published container port to the loopback port that stands in."""

    model: dict[str, Any]
    router_endpoint: str
    host_ports: dict[int, int]
    compose_dir: Path = COMPOSE_FILE.parent

    def mounts(self, name: str) -> dict[str, Path]:
        """Container path -> host path, for service ``name``."""
        service = self.model["services"][name]
        mounts = {IMAGE_WORKDIR: REPO} if "build" in service else {}
        for volume in service.get("volumes", []):
            if volume["type"] != "bind":
                raise ValueError(f"{name}: only bind volumes run locally, got {volume}")
            mounts[volume["target"]] = self.compose_dir / volume["source"]
        files = {name: secret["file"] for name, secret in self.model.get("secrets", {}).items()}
        for secret in service.get("secrets", []):
            mounts[secret["target"]] = self.compose_dir / files[secret["source"]]
        return {target: source.resolve() for target, source in mounts.items()}

    def rewrite(self, name: str, token: str) -> str:
        """One argument of service ``name``'s command line, as the local process gets it."""
        for container, host in self.host_ports.items():  # first: the others add numbers
            token = re.sub(rf"(?<!\d){container}(?!\d)", str(host), token)
        token = token.replace(ROUTER_ADDRESS, self.router_endpoint).replace("0.0.0.0", "127.0.0.1")
        for target, source in sorted(self.mounts(name).items(), key=lambda m: -len(m[0])):
            token = re.sub(rf"(?<![^\s=]){re.escape(target)}(?=/|\s|$)", str(source), token)
        return token

    def local(self, name: str, argv: list[str]) -> list[str]:
        """A ``skybridge ...`` argv of service ``name`` as a local command line."""
        if argv[0] != "skybridge":
            raise ValueError(f"{name}: not a skybridge command line: {argv}")
        return [sys.executable, "-m", "skybridge", *(self.rewrite(name, arg) for arg in argv[1:])]

    def command(self, name: str) -> list[str]:
        service = self.model["services"][name]
        if "build" not in service:  # the zenohd image: the same config, in skybridge router
            if service["command"] != ROUTER_COMMAND:
                raise ValueError(f"{name}: expected the router command {ROUTER_COMMAND}")
            config = self.rewrite(name, ROUTER_COMMAND[1])
            argv = ["skybridge", "router", "--zenoh-config", config]
            return self.local(name, [*argv, "--listen", self.router_endpoint])
        return self.local(name, service["command"])

    def healthcheck(self, name: str) -> list[str]:
        kind, *argv = self.model["services"][name]["healthcheck"]["test"]
        if kind != "CMD":
            raise ValueError(f"{name}: a {kind} healthcheck does not run locally")
        return self.local(name, argv)

    def cwd(self, name: str, default: Path) -> Path:
        """The host folder mounted at the service's ``working_dir``, or ``default``."""
        working_dir = self.model["services"][name].get("working_dir")
        return default if working_dir is None else Path(self.rewrite(name, working_dir))

    def environment(self, name: str) -> dict[str, str]:
        return {**os.environ, **self.model["services"][name].get("environment", {})}
