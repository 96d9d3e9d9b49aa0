"""The bench scripts run (in short form); their figures are read by people, not asserted."""

import json
import subprocess
import sys
from pathlib import Path

from tests.bus import free_endpoint

ROOT = Path(__file__).resolve().parents[1]


def bench(script: str, *args: str) -> str:
    result = subprocess.run(
        [sys.executable, str(ROOT / "bench" / script), *args],
        capture_output=True,
        text=True,
        timeout=300,
        check=False,
    )
    assert result.returncode == 0, result.stderr
    return result.stdout


def test_env_throughput_bench_compares_identical_work():
    out = bench("env_throughput.py", "--rounds", "1", "--steps", "1200")
    assert "ratio env / bare" in out
    assert "final states equal  : yes" in out


def test_baseline_bench_runs_both_controllers():
    out = bench("baseline.py", "--episodes", "1")
    assert "pid (c172p)" in out
    assert "c172x autopilot (c172x)" in out


def test_bridge_throughput_bench_runs_local_and_bridged():
    out = bench(
        "bridge_throughput.py",
        "--sizes",
        "2",
        "--rounds",
        "1",
        "--seconds",
        "0.2",
        "--router",
        free_endpoint(),
    )
    assert "one bridge process" in out
    assert "two bridge processes" in out


def test_swarm_bench_trains_evaluates_and_measures_throughput(tmp_path):
    out = bench("swarm.py", "--experiments", "exp1", "--steps", "5000", "--runs",
                str(tmp_path / "run"), "--throughput-steps", "1000", "--batches", "4")  # fmt: skip
    assert "exp1" in out
    assert "SwarmWorlds (numpy batch)" in out
    assert (tmp_path / "run-exp1" / "policy.pt").is_file()


def test_drone_bench_trains_evaluates_and_times_the_env(tmp_path):
    out = bench(
        "drone.py",
        "--algos",
        "ppo",
        "--steps-scale",
        "0.005",
        "--episodes",
        "20",
        "--seconds",
        "0.2",
        "--out",
        str(tmp_path),
    )
    assert "landing success, 20 seeded episodes" in out
    assert "single, gymnasium.make" in out
    assert (tmp_path / "bench.json").is_file()


def test_scaleout_bench_trains_on_one_two_and_three_bridges():
    port = free_endpoint().rsplit(":", 1)[1]
    out = bench("scaleout.py", "--envs", "6", "--rounds", "1", "--updates", "1", "--port", port)
    assert "x one bridge" in out
    assert [line.split()[0] for line in out.splitlines()[-3:]] == ["1", "2", "3"]


def test_soak_bench_steps_every_client_and_samples_every_process():
    # A few seconds are no verdict on memory growth (the full soak's 3 minutes are): the short
    # form checks that every process is sampled, every client steps and nothing fails.
    out = bench("soak.py", "--duration", "12", "--warmup", "6", "--bridges", "2", "--count",
                "2", "--max-growth", "1.0", "--router", free_endpoint())  # fmt: skip
    assert "errors: none" in out
    for name in ("bridge soak-0", "bridge soak-1", "client soak-0", "client soak-1"):
        assert name in out
    assert "largest RSS growth after warm-up (peak / warm)" in out


def test_seed_sweep_bench_trains_checks_and_writes_its_figures(tmp_path):
    out = bench(
        "seed_sweep.py", "--seeds", "1", "--learners", "ours-a2c", "--a2c-budget", "2048",
        "--check-every", "2048", "--workers", "1", "--out", str(tmp_path),
    )  # fmt: skip
    assert "ours-a2c" in out
    assert (tmp_path / "curves.png").stat().st_size > 0
    report = json.loads((tmp_path / "sweep.json").read_text())
    (run,) = report["runs"]
    assert run["checks"][0][0] == 2048  # one criterion check at the budget
    assert report["summaries"][0]["seeds"] == 1


def test_malformed_memory_bench_samples_the_bridge_it_attacks():
    out = bench(
        "malformed_memory.py", "--rounds", "1", "--per-round", "300", "--big-every", "100",
        "--big-mb", "2", "--router", free_endpoint(),
    )  # fmt: skip
    assert "round 1" in out
    assert "Python heap" in out
