"""The agent service end to end over real Zenoh sessions: fly, train (local, remote, SIGTERM
and resume) and eval."""

from __future__ import annotations

import contextlib
import json
import queue
import re
import shlex
import subprocess
import sys
import threading
from pathlib import Path

import pytest
import torch

from agent.agent_sims import AGENT_SIMS
from agent.evaluation import SCENARIOS, PolicySpec, evaluate
from agent.governor import GovernedPolicy
from agent.policy import POLICY_FORMAT, SHIPPED_C172_POLICY, load_policy
from agent.residual import ResidualPolicy
from agent.save_util import load_file
from agent.trainer import CHECKPOINT_FORMAT
from bridge.client import RemoteEnv
from bridge.protocol import AgentKeys, AgentStatus, AgentTarget, TrainingMetrics, decode, encode
from bridge.session import open_session
from recordings.reader import iter_messages, open_recording
from sim.tasks import wrap_degrees
from skybridge.cli import main
from skybridge.fly import Autopilot
from skybridge.service import MODE_VARIABLE
from tests.bus import free_endpoint, sigterm_once_written, wait_until
from tests.events import tensorboard_scalars


def skybridge(*args: str) -> list[str]:
    return [sys.executable, "-m", "skybridge", *args]


def test_fly_turns_to_a_target_put_on_the_agent_key(router_endpoint, hosted):
    hosted("fly", 1, variant="hold-trimmed")
    with contextlib.ExitStack() as stack:
        session = open_session(connect=[router_endpoint])
        stack.callback(session.close)
        autopilot = Autopilot(session, load_policy(SHIPPED_C172_POLICY), "fly", name="ap-test")
        statuses: queue.SimpleQueue[AgentStatus] = queue.SimpleQueue()
        status_sub = session.declare_subscriber(
            autopilot.keys.status,
            lambda s: statuses.put(decode(s.payload.to_bytes(), AgentStatus)),
        )
        stack.callback(status_sub.undeclare)
        stack.callback(autopilot.stop.set)
        flying = threading.Thread(target=autopilot.fly_lockstep, args=(None, 0, 0.0))
        flying.start()
        stack.callback(flying.join, 10.0)
        probe = RemoteEnv("c172", "fly", connect=[router_endpoint])
        stack.callback(probe.close)
        target = session.declare_publisher(AgentKeys("ap-test").target)
        stack.callback(target.undeclare)
        assert wait_until(lambda: target.matching_status.matching)
        assert wait_until(lambda: autopilot.step > 20)
        target.put(encode(AgentTarget(heading_deg=224.0, altitude_ft=6100.0)))

        def on_new_heading() -> bool:
            record = probe.telemetry(["heading_true_deg", "target_heading_deg"])
            return record["target_heading_deg"] == 224.0 and (
                abs(wrap_degrees(record["heading_true_deg"] - 224.0)) < 10.0
            )

        assert wait_until(on_new_heading, timeout=60.0, interval=0.05)
        target.put(b'{"heading_deg": 999}')  # out of range: dropped and counted
        assert wait_until(lambda: autopilot.rejected_targets == 1)
        autopilot.stop.set()
        flying.join(timeout=10.0)
        autopilot.close()  # publishes a last status, "stopped"
        seen: list[AgentStatus] = []
        assert wait_until(
            lambda: (seen.extend(drain(statuses)) or seen) and seen[-1].mode == "stopped"
        )
        retargeted = [s for s in seen if s.target_heading_deg == 224.0]
        assert retargeted  # published as soon as the target was applied
        assert all(s.target_altitude_ft == 6100.0 for s in retargeted)
        assert {s.mode for s in seen} == {"autopilot", "stopped"}


def drain(items: queue.SimpleQueue) -> list:
    drained = []
    while not items.empty():
        drained.append(items.get())
    return drained


TRAIN_FAST = [
    "--num-envs",
    "2",
    "--set",
    "n_steps=16",
    "--set",
    "minibatch_size=16",
    "--set",
    "epochs=1",
    "--sim",
    "c172:hold",
]


def test_train_checkpoints_on_sigterm_and_resumes_the_step_count(tmp_path, router_endpoint):
    run_dir = tmp_path / "run"
    command = skybridge(
        "agent",
        "train",
        "--steps",
        "10000000",
        "--run-dir",
        str(run_dir),
        "--checkpoint-every",
        "2",
        "--quiet",
        "--connect",
        router_endpoint,
        *TRAIN_FAST,
    )
    checkpoint = run_dir / "checkpoint.pt"
    returncode, output = sigterm_once_written(command, checkpoint)
    assert returncode == 0, output
    assert "stopped by a signal" in output
    stopped = load_file(checkpoint, CHECKPOINT_FORMAT)
    assert stopped["global_step"] > 0
    assert stopped["global_step"] == stopped["updates"] * 32
    assert (run_dir / "policy.pt").is_file()
    assert (run_dir / "curves.png").stat().st_size > 1000
    budget = stopped["global_step"] + 64
    resumed = subprocess.run(
        skybridge(
            "agent",
            "train",
            "--resume",
            "--steps",
            str(budget),
            "--run-dir",
            str(run_dir),
            "--quiet",
            "--connect",
            router_endpoint,
            "--sim",
            "c172:hold",
        ),
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert resumed.returncode == 0, resumed.stderr
    assert f"from step {stopped['global_step']:,}" in resumed.stderr
    final = load_file(checkpoint, CHECKPOINT_FORMAT)
    assert final["global_step"] == budget
    assert final["history"][: len(stopped["history"])] == stopped["history"]


def test_train_keeps_its_best_evaluated_policy_and_evaluating_changes_no_training_bit(
    tmp_path, router_endpoint
):
    def train(name: str, *extra: str) -> Path:
        argv = ["agent", "train", "--sim", "c172", "--algo", "a2c", "--steps", "96", "--seed", "3"]
        argv += ["--num-envs", "2", "--run-dir", str(tmp_path / name), "--quiet", *extra]
        assert main([*argv, "--connect", router_endpoint]) == 0
        return tmp_path / name

    plain = train("plain")
    evaluated = train("evaluated", "--eval-every", "32", "--eval-episodes", "1")
    evaluations = json.loads((evaluated / "evaluations.json").read_text())
    assert [e["global_step"] for e in evaluations] == [32, 64, 96]  # 16 steps an update

    def score(e: dict) -> tuple[int, float]:
        return -e["crashes"], e["in_band_pct"]

    for k, e in enumerate(evaluations):  # the best: strictly better than every one before it
        assert e["best"] == all(score(e) > score(before) for before in evaluations[:k])
    best = [e for e in evaluations if e["best"]][-1]
    # best.pt is that evaluation's policy: flown again, the same figures.
    figures = evaluate(
        PolicySpec("file", str(evaluated / "best.pt")),
        SCENARIOS["S1"],
        [0],
        workers=1,
        loader=load_policy,
    ).figures
    assert (figures.crashes, figures.in_band_pct) == (best["crashes"], best["in_band_pct"])
    assert isinstance(load_policy(evaluated / "best.pt"), GovernedPolicy)  # as policy.pt flies
    before, after = (load_file(run / "policy.pt", POLICY_FORMAT) for run in (plain, evaluated))
    for key, tensor in before["actor"].items():
        assert torch.equal(tensor, after["actor"][key]), key
    # A resumed run goes on from its evaluations: a new best must beat the first part's.
    train("evaluated", "--resume", "--steps", "128", "--eval-every", "32", "--eval-episodes", "1")
    resumed = json.loads((evaluated / "evaluations.json").read_text())
    assert resumed[:3] == evaluations
    assert resumed[3]["global_step"] == 128
    assert resumed[3]["best"] == all(score(resumed[3]) > score(e) for e in evaluations)


def test_train_writes_every_figure_as_tensorboard_scalars_and_a_resume_rewrites_none_twice(
    tmp_path, router_endpoint
):
    run_dir = tmp_path / "run"

    def train(steps: int, *extra: str) -> None:
        argv = ["agent", "train", "--sim", "c172", "--algo", "a2c", "--steps", str(steps)]
        argv += ["--num-envs", "2", "--run-dir", str(run_dir), "--quiet", "--connect"]
        assert main([*argv, router_endpoint, *extra]) == 0

    train(640)  # episodes of 600 steps: the first end in the second half
    halfway = run_dir / "halfway.pt"
    halfway.write_bytes((run_dir / "checkpoint.pt").read_bytes())
    train(1280, "--resume")
    # As if the process died after step 1280 and its last checkpoint was at step 640.
    (run_dir / "checkpoint.pt").write_bytes(halfway.read_bytes())
    train(1280, "--resume")
    history = json.loads((run_dir / "history.json").read_text())
    scalars = tensorboard_scalars(run_dir)
    steps = [record["global_step"] for record in history]
    assert steps[-1] == 1280
    figures = {
        "rollout/mean_return": "mean_return",
        "rollout/mean_length": "mean_length",
        "rollout/in_band_pct": "in_band_pct",
        "rollout/failures": "failures",
        "train/learning_rate": "learning_rate",
        "train/action_std": "action_std",
        "time/steps_per_s": "steps_per_s",
    }
    figures |= {f"train/{name}": name for name in history[-1]["losses"]}
    assert {"train/policy_loss", "train/value_loss", "train/entropy"} <= figures.keys()
    for tag, key in figures.items():
        logged = [(r["global_step"], r.get(key, r["losses"].get(key))) for r in history]
        expected = [(step, value) for step, value in logged if value is not None]
        assert [step for step, _ in scalars[tag]] == [step for step, _ in expected], tag
        assert [v for _, v in scalars[tag]] == pytest.approx([v for _, v in expected], rel=1e-6)
    assert len(scalars["rollout/mean_return"]) > 0
    assert all(0.02 < std < 1.0 for _, std in scalars["train/action_std"])


def test_train_refuses_evaluations_for_a_sim_without_s1(tmp_path, capsys):
    argv = ["agent", "train", "--sim", "drone", "--eval-every", "100", "--run-dir", str(tmp_path)]
    assert main(argv) == 2
    assert "--eval-every flies S1" in capsys.readouterr().err


def test_train_over_the_bus_publishes_metrics(tmp_path, router_endpoint, hosted):
    hosted("trainee", 2, episode_s=2.0)
    session = open_session(connect=[router_endpoint])
    metrics: queue.SimpleQueue[TrainingMetrics] = queue.SimpleQueue()
    subscriber = session.declare_subscriber(
        AgentKeys("remote-trainer").metrics,
        lambda s: metrics.put(decode(s.payload.to_bytes(), TrainingMetrics)),
    )
    result = subprocess.run(
        skybridge(
            "agent",
            "train",
            "--remote",
            "--steps",
            "160",
            "--run-dir",
            str(tmp_path),
            "--name",
            "remote-trainer",
            "--quiet",
            "--connect",
            router_endpoint,
            *TRAIN_FAST,
        ),
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert result.returncode == 0, result.stderr
    assert "over the bus" in result.stderr
    received = drain(metrics)
    assert [m.global_step for m in received] == [32, 64, 96, 128, 160]
    assert all(m.algo == "ppo" and m.agent == "remote-trainer" for m in received)
    assert any(m.episodes > 0 for m in received)  # 2 s episodes end within the run
    subscriber.undeclare()
    session.close()
    # The policy flies behind the governor it was trained with.
    policy = load_policy(tmp_path / "policy.pt")
    assert isinstance(policy, GovernedPolicy)
    assert policy.governor.config == AGENT_SIMS["c172"].governor


def test_a_residual_policy_trains_over_the_bus_on_the_c172_bridges(
    tmp_path, router_endpoint, hosted
):
    hosted("residual-trainee", 2, episode_s=2.0)
    result = subprocess.run(
        skybridge(
            "agent", "train", "--remote", "--steps", "64", "--run-dir", str(tmp_path), "--quiet",
            "--connect", router_endpoint, *TRAIN_FAST, "--sim", "c172-residual",
        ),
        capture_output=True,
        text=True,
        timeout=120,
    )  # fmt: skip
    assert result.returncode == 0, result.stderr
    assert "on c172-residual over the bus" in result.stderr
    policy = load_policy(tmp_path / "policy.pt")
    assert isinstance(policy, ResidualPolicy)
    assert policy.config == AGENT_SIMS["c172-residual"].residual
    assert policy.metadata["global_step"] == 64


def test_service_runs_the_mode_its_environment_variable_names(
    tmp_path, router_endpoint, monkeypatch, capsys
):
    run = ["--steps", "32", "--run-dir", str(tmp_path), "--quiet", "--connect", router_endpoint]
    train = shlex.join([*run, *TRAIN_FAST])
    service = ["agent", "service", "--fly=--policy missing.pt", f"--train={train}"]
    monkeypatch.setenv(MODE_VARIABLE, "train")
    assert main(service) == 0
    assert load_file(tmp_path / "checkpoint.pt", CHECKPOINT_FORMAT)["global_step"] == 32
    monkeypatch.setenv(MODE_VARIABLE, "fly")
    assert main(service) == 2  # agent fly ran, and refused its policy file
    assert "missing.pt: no such file" in capsys.readouterr().err


def test_service_refuses_an_unknown_mode_and_bad_arguments_of_either_mode(monkeypatch, capsys):
    monkeypatch.delenv(MODE_VARIABLE, raising=False)
    assert main(["agent", "service", "--fly=--policy p.pt"]) == 2
    assert f"set {MODE_VARIABLE} to one of fly, train (got None)" in capsys.readouterr().err
    monkeypatch.setenv(MODE_VARIABLE, "train")
    assert main(["agent", "service", "--fly=--policy p.pt"]) == 2
    assert "no --train arguments" in capsys.readouterr().err
    with pytest.raises(SystemExit):  # the mode not chosen is checked too, by its own parser
        main(["agent", "service", "--fly=--policy p.pt", "--train=--algo dqn"])
    assert "skybridge agent train: error: argument --algo" in capsys.readouterr().err


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (["train", "--resume"], "--resume needs --run-dir"),
        (["train", "--set", "learning_rat=1"], "unknown ppo settings"),
        (["train", "--set", "oops"], "KEY=JSON"),
        (["train", "--sim", "zeppelin"], "unknown sim"),
        (["train", "--eval-every", "0"], "--eval-every and --eval-episodes must be >= 1"),
        (["train", "--eval-episodes", "-1"], "--eval-every and --eval-episodes must be >= 1"),
        (["eval", "--policy", "missing.pt"], "no such file"),
        (["fly", "--policy", "missing.pt"], "no such file"),
    ],
)
def test_agent_commands_reject_bad_input_with_a_clear_error(tmp_path, args, message):
    result = subprocess.run(
        skybridge("agent", *args), capture_output=True, text=True, timeout=60, cwd=tmp_path
    )
    assert result.returncode == 2
    assert message in result.stderr
    assert "Traceback" not in result.stderr


def test_eval_json_has_every_figure_for_policy_and_baseline():
    result = subprocess.run(
        skybridge(
            "agent",
            "eval",
            "--policy",
            str(SHIPPED_C172_POLICY),
            "--episodes",
            "2",
            "--scenarios",
            "S1",
            "--workers",
            "1",
            "--json",
        ),
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert result.returncode == 0, result.stderr
    report = json.loads(result.stdout)
    assert report["seeds"] == [0, 1]
    policies = report["scenarios"]["S1"]["policies"]
    assert set(policies) == {load_policy(SHIPPED_C172_POLICY).name, "pid"}
    figures = {
        "crashes",
        "in_band_pct",
        "heading_5deg_pct",
        "altitude_rms_ft",
        "heading_rms_deg",
        "settled_pct",
        "settle_median_s",
        "settle_p90_s",
        "altitude_overshoot_ft",
        "heading_overshoot_deg",
        "max_bank_max_deg",
        "smoothness",
    }
    for result_of_policy in policies.values():
        assert figures <= set(result_of_policy["figures"])
        assert len(result_of_policy["episodes"]) == 2
    assert "S1 no crashes" in report["acceptance"][load_policy(SHIPPED_C172_POLICY).name]


def test_the_documented_policy_command_runs_in_short_form(tmp_path):
    out = tmp_path / "c172.pt"
    result = subprocess.run(
        ["make", "--no-print-directory", "-o", ".venv/.installed", "policy",
         f"POLICY_RUN={tmp_path / 'run'}", f"POLICY_OUT={out}", "POLICY_STEPS=2048"],
        cwd=Path(__file__).parents[1], capture_output=True, text=True, timeout=300,
    )  # fmt: skip
    assert result.returncode == 0, result.stdout + result.stderr
    policy = load_policy(out)
    assert policy.metadata["global_step"] == 2048
    assert policy.name == "c172-residual-ppo"
    # The policy flies on the PID it was trained with.
    assert isinstance(policy, ResidualPolicy)
    assert policy.config == AGENT_SIMS["c172-residual"].residual


def test_eval_record_flies_every_episode_through_the_bus_into_one_mcap(tmp_path):
    recording = tmp_path / "eval.mcap"
    result = subprocess.run(
        skybridge(
            "agent", "eval", "--policy", str(SHIPPED_C172_POLICY), "--episodes", "2",
            "--scenarios", "S1", "--workers", "1", "--json", "--record", str(recording),
            "--router", free_endpoint(),
        ),
        capture_output=True,
        text=True,
        timeout=300,
    )  # fmt: skip
    assert result.returncode == 0, result.stderr
    report = json.loads(result.stdout)
    with open_recording(recording) as reader:
        messages = [(channel.topic, json.loads(message.data)) for _, channel, message in
                    iter_messages(reader)]  # fmt: skip
    ends: dict[str, int] = {}
    for topic, message in messages:
        if topic.endswith("/event") and message["kind"] == "episode_end":
            bridge = topic.split("/")[2]
            ends[bridge] = ends.get(bridge, 0) + 1
    # Each policy flew its two S1 episodes on a bridge of its own, and each ended on the bus.
    policy = re.sub(r"[^A-Za-z0-9_.-]", "_", load_policy(SHIPPED_C172_POLICY).name)
    assert ends == {"eval-S1-pid-0": 2, f"eval-S1-{policy}-0": 2}
    assert set(report["scenarios"]["S1"]["policies"]) == {
        load_policy(SHIPPED_C172_POLICY).name,
        "pid",
    }


def test_train_bridges_starts_its_bridges_trains_the_in_process_bits_and_stops_them(
    tmp_path, router_endpoint
):
    """``--remote --bridges 2``: two bridge processes of the training's sim start, the envs
    spread over them, the policy is the in-process run's to the bit, and no bridge process is
    left after."""
    common = ["--steps", "160", "--quiet", "--seed", "3", *TRAIN_FAST]
    over_bus = subprocess.run(
        skybridge(
            "agent", "train", "--remote", "--bridges", "2", "--name", "crewed",
            "--run-dir", str(tmp_path / "bus"), "--connect", router_endpoint, *common,
        ),
        capture_output=True, text=True, timeout=180,
    )  # fmt: skip
    assert over_bus.returncode == 0, over_bus.stderr
    for k in (0, 1):
        assert f"bridge crewed-bridge-{k}: 1 x c172:hold" in over_bus.stderr
    in_process = subprocess.run(
        skybridge("agent", "train", "--run-dir", str(tmp_path / "local"), *common),
        capture_output=True, text=True, timeout=180,
    )  # fmt: skip
    assert in_process.returncode == 0, in_process.stderr
    bus, local = (
        load_file(tmp_path / run / "policy.pt", POLICY_FORMAT) for run in ("bus", "local")
    )
    assert all(torch.equal(bus["actor"][k], local["actor"][k]) for k in local["actor"])
    left = []  # no bridge process outlives the training
    for entry in Path("/proc").iterdir():
        with contextlib.suppress(OSError):
            if b"crewed-bridge" in (entry / "cmdline").read_bytes():
                left.append(entry.name)
    assert left == []


def test_train_bridges_refuses_without_remote_or_beyond_the_envs(tmp_path, capsys):
    for args, message in (
        (["--bridges", "2"], "--bridges K starts K >= 1 bridges for --remote"),
        (["--remote", "--bridges", "0"], "--bridges K starts K >= 1"),
        (["--remote", "--bridges", "3", "--num-envs", "2"], "more bridges than the 2 envs"),
    ):
        code = main(["agent", "train", "--run-dir", str(tmp_path / "r"), "--steps", "8", *args])
        assert code == 2
        assert message in capsys.readouterr().err
