import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
SKYBRIDGE = Path(sys.executable).with_name("skybridge")


def run(*args: str, cwd: Path = ROOT) -> subprocess.CompletedProcess:
    return subprocess.run(
        [str(SKYBRIDGE), *args], cwd=cwd, capture_output=True, text=True, timeout=120, check=False
    )


def test_help_lists_the_commands():
    result = run("--help")
    assert result.returncode == 0
    for command in ("up", "bridge", "router"):
        assert command in result.stdout
