"""The recorder bench runs (in short form); its figures are read by people, not asserted."""

import re
import subprocess
import sys
from pathlib import Path

from tests.bus import free_endpoint

ROOT = Path(__file__).resolve().parents[1]


def test_recorder_bench_reports_rates_drops_and_the_training_ratio():
    result = subprocess.run(
        [
            sys.executable,
            str(ROOT / "bench" / "recorder.py"),
            *("--rates", "2000", "max", "--seconds", "0.5", "--envs", "2"),
            *("--rounds", "1", "--updates", "1", "--router", free_endpoint()),
        ],
        capture_output=True,
        text=True,
        timeout=300,
        check=False,
    )
    assert result.returncode == 0, result.stderr
    rows = [line.split() for line in result.stdout.splitlines() if line.startswith(" ")]
    rate_rows = [row for row in rows if row[0] in ("2000", "max")]
    assert len(rate_rows) == 2
    for row in rate_rows:
        received, written, dropped = row[2:5]
        assert int(received) == int(written)  # every received message is in the file
        assert int(dropped) == 0
    assert "ratio with / without" in result.stdout
    # every variant trained the same updates from the same start, and ended with the same weights
    assert "every variant's training ended with the same weights" in result.stdout
    assert re.search(r"ratio null / without: \d\.\d{3}", result.stdout), result.stdout
    # --record's recorder (a child process) wrote the round's states, and dropped none
    recorded = re.search(
        r"with --record .* recorded (\d+) messages in all, (\d+) dropped", result.stdout
    )
    assert recorded is not None, result.stdout
    assert int(recorded[1]) > 0
    assert int(recorded[2]) == 0
    # the live Foxglove server's real client received the round's messages
    assert re.search(r"ratio foxglove / without: \d\.\d{3}", result.stdout), result.stdout
    served = re.search(r"(\d+) messages reached the Foxglove client in all", result.stdout)
    assert served is not None, result.stdout
    assert int(served[1]) > 0
