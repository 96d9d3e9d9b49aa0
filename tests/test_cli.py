import json
import subprocess
import sys
from pathlib import Path

import pytest

from tests.bus import free_endpoint

ROOT = Path(__file__).resolve().parents[1]
SKYBRIDGE = Path(sys.executable).with_name("skybridge")


def run(*args: str, cwd: Path = ROOT) -> subprocess.CompletedProcess:
    return subprocess.run(
        [str(SKYBRIDGE), *args], cwd=cwd, capture_output=True, text=True, timeout=120, check=False
    )


def test_help_lists_the_commands():
    result = run("--help")
    assert result.returncode == 0
    for command in ("demo", "bridge", "router"):
        assert command in result.stdout


def test_demo_flies_through_the_bus_reports_and_plots(tmp_path):
    router = free_endpoint()
    result = run(
        "demo",
        "--duration",
        "30",
        "--seed",
        "4",
        "--out",
        str(tmp_path),
        "--json",
        "--router",
        router,
    )
    assert result.returncode == 0, result.stderr
    summary = json.loads(result.stdout)
    assert summary["route"] == f"through the bus (embedded router {router})"
    assert summary["outcome"] == "time_limit"
    assert summary["duration_s"] == pytest.approx(30.0)
    plot = Path(summary["plot"])
    assert plot == tmp_path / "flight.png"
    assert plot.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert json.loads((tmp_path / "summary.json").read_text())["return"] == summary["return"]

    local = run(
        "demo",
        "--duration",
        "30",
        "--seed",
        "4",
        "--out",
        str(tmp_path / "local"),
        "--json",
        "--local",
    )
    in_process = json.loads(local.stdout)
    assert in_process["route"] == "in-process"
    for key in ("return", "altitude_rms_ft", "heading_rms_deg", "in_band_pct"):
        assert in_process[key] == summary[key]  # the bus changes nothing, to the last bit


def test_demo_prints_a_table_and_writes_under_runs_by_default(tmp_path):
    result = run("demo", "--duration", "5", "--router", free_endpoint(), cwd=tmp_path)
    assert result.returncode == 0, result.stderr
    assert "in_band_pct" in result.stdout
    assert list(tmp_path.glob("runs/demo-*/flight.png"))


@pytest.mark.parametrize(
    ("args", "message"),
    [(["--duration", "-5"], "episode_s"), (["--task", "barrel-roll"], "invalid choice")],
)
def test_demo_rejects_bad_input_clearly(tmp_path, args, message):
    result = run("demo", "--out", str(tmp_path), *args)
    assert result.returncode == 2
    assert message in result.stdout + result.stderr
    assert "Traceback" not in result.stdout + result.stderr
