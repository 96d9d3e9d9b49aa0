import json
import subprocess
import sys
from pathlib import Path

import pytest

from recordings.reader import iter_messages, open_recording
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


def test_demo_flies_the_mission_through_the_bus_records_and_plots(tmp_path):
    router = free_endpoint()
    result = run(
        "demo", "--duration", "200", "--episodes", "0", "--out", str(tmp_path), "--json",
        "--router", router,
    )  # fmt: skip
    assert result.returncode == 0, result.stderr
    summary = json.loads(result.stdout)
    assert summary["route"] == f"through the bus (embedded router {router})"
    assert summary["outcome"] == "time_limit"
    assert summary["duration_s"] == pytest.approx(200.0)
    plot = Path(summary["plot"])
    assert plot == tmp_path / "flight.png"
    assert plot.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert json.loads((tmp_path / "summary.json").read_text())["return"] == summary["return"]
    # The mission's targets went agent key -> autopilot -> bridge, whose events were recorded.
    with open_recording(tmp_path / "flight.mcap") as reader:
        events = [
            json.loads(message.data)
            for _, _, message in iter_messages(reader, ["skybridge/c172/embedded/0/event"])
        ]
    changes = [event["detail"] for event in events if event["kind"] == "target_change"]
    assert changes == [
        "heading_deg=254 altitude_ft=6000",
        "heading_deg=254 altitude_ft=6300",
        "heading_deg=164 altitude_ft=6000",
    ]


def test_demo_prints_the_eval_table_and_writes_under_runs_by_default(tmp_path):
    result = run("demo", "--duration", "5", "--episodes", "1", "--router", free_endpoint(),
                 cwd=tmp_path)  # fmt: skip
    assert result.returncode == 0, result.stderr
    assert "in_band_pct" in result.stdout
    for figure in ("crashes", "alt RMS ft", "mean |Δu|"):
        assert figure in result.stdout
    assert list(tmp_path.glob("runs/demo-*/flight.png"))


@pytest.mark.parametrize(
    ("args", "message"),
    [(["--duration", "-5"], "--duration must be > 0"), (["--policy", "nope.pt"], "no such file")],
)
def test_demo_rejects_bad_input_clearly(tmp_path, args, message):
    result = run("demo", "--out", str(tmp_path), *args)
    assert result.returncode == 2
    assert message in result.stdout + result.stderr
    assert "Traceback" not in result.stdout + result.stderr
