"""The house's layering, read from the code: imports run one way (the application -> agent /
recordings -> bridge -> sim), nothing imports the application, and the commands that only talk
to the bus load neither JSBSim, PettingZoo nor PyTorch."""

from __future__ import annotations

import ast
import subprocess
import sys
from pathlib import Path

import pytest

from skybridge.cli import COMMANDS, build_parser

ROOT = Path(__file__).resolve().parents[1]
# Each package's layer: a module may import its own package and those of lower layers only.
LAYERS: dict[str, int] = {"sim": 0, "bridge": 1, "agent": 2, "recordings": 2, "skybridge": 3}
HEAVY = ("jsbsim", "pettingzoo", "torch")
# The containers' healthcheck, the adapters, the live Foxglove server and the router: bus-only
# processes.
BUS_ONLY = (
    "skybridge.health",
    "skybridge.router",
    "skybridge.mavlink",
    "skybridge.monitor",
    "skybridge.xpc",
    "skybridge.live",
    "recordings.live",
    "bridge.health",
    "bridge.mavlink",
    "bridge.xpc",
    "bridge.options",
)


def imported_packages(path: Path) -> set[str]:
    """The top-level packages a module imports anywhere in it (a function's imports too)."""
    found: set[str] = set()
    for node in ast.walk(ast.parse(path.read_text(), str(path))):
        if isinstance(node, ast.Import):
            found.update(alias.name.split(".")[0] for alias in node.names)
        elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
            found.add(node.module.split(".")[0])
    return found


def upward_imports() -> list[str]:
    """``module -> package`` for every import that is not of the module's own package or of a
    lower layer."""
    wrong = []
    for package, layer in LAYERS.items():
        for path in sorted((ROOT / package).rglob("*.py")):
            for imported in imported_packages(path) & set(LAYERS):
                if imported != package and LAYERS[imported] >= layer:
                    wrong.append(f"{path.relative_to(ROOT)} -> {imported}")
    return wrong


def test_no_import_runs_upward_through_the_layers():
    assert upward_imports() == []


def test_the_layer_check_sees_an_upward_import(tmp_path, monkeypatch):
    """The check itself can fail: a sim module importing the bridge is caught."""
    for package in LAYERS:
        (tmp_path / package).mkdir()
    (tmp_path / "sim" / "bad.py").write_text("def f():\n    from bridge.protocol import encode\n")
    (tmp_path / "agent" / "peer.py").write_text("import recordings.reader\n")
    monkeypatch.setattr(sys.modules[__name__], "ROOT", tmp_path)
    assert upward_imports() == ["sim/bad.py -> bridge", "agent/peer.py -> recordings"]


@pytest.mark.parametrize("module", BUS_ONLY)
def test_a_bus_only_module_loads_neither_jsbsim_pettingzoo_nor_torch(module):
    code = f"import sys, {module}; print(sorted(set(sys.modules) & {set(HEAVY)!r}))"
    result = subprocess.run(
        [sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True, timeout=60
    )
    assert result.returncode == 0, result.stderr
    assert result.stdout.strip() == "[]"


def test_the_agent_commands_do_load_torch():
    """The check above would see a heavy module: the training command does load torch."""
    code = "import sys, skybridge.train; print('torch' in sys.modules)"
    result = subprocess.run(
        [sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True, timeout=60
    )
    assert result.stdout.strip() == "True", result.stderr


@pytest.mark.parametrize("command", sorted(COMMANDS))
def test_each_command_of_the_table_registers_itself_alone(command):
    parser = build_parser(command)
    (subparsers,) = [a for a in parser._actions if a.dest == "command"]
    assert list(subparsers.choices) == [command]
