"""Drone agents: the Bernoulli policy files, a short training run, the shipped policies, the
CLI (train, eval, make drone-policies) and training over the bus."""

from __future__ import annotations

import contextlib
import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from agent.agent_sims import AGENT_SIMS
from agent.landing import evaluate_landing
from agent.networks import ActorCritic
from agent.normalization import RunningNormalizer
from agent.onpolicy import RolloutCollector
from agent.policy import BERNOULLI_POLICY_FORMAT, POLICY_LOADERS, load_policy
from agent.save_util import load_file
from agent.trainer import Trainer, make_config
from bridge.client import RemoteVectorEnv
from bridge.server import Bridge
from bridge.session import open_session
from bridge.sims import SIMS
from sim.drone import DroneVectorEnv

ROOT = Path(__file__).parents[1]
SHIPPED = {
    algo: ROOT / "agent" / "policies" / f"drone-{algo}.pt" for algo in AGENT_SIMS["drone"].algos
}


def skybridge(*args: str) -> list[str]:
    return [sys.executable, "-m", "skybridge", *args]


def drone_config(algo: str, **overrides):
    return make_config(algo, **{**AGENT_SIMS["drone"].settings[algo], **overrides})


def test_a_short_ppo_run_improves_the_landing_rate(tmp_path):
    torch.set_num_threads(1)
    config = drone_config("ppo", num_envs=128, n_steps=64)
    trainer = Trainer(DroneVectorEnv(128), "ppo", config, seed=0)
    before = evaluate_landing(load_policy(trainer.save_policy(tmp_path / "0.pt")), 200, 50_000)
    trainer.train(600_000)
    after = evaluate_landing(load_policy(trainer.save_policy(tmp_path / "1.pt")), 200, 50_000)
    assert before.landed_pct < 10.0
    assert after.landed_pct > before.landed_pct + 30.0


def test_a_bernoulli_policy_file_acts_with_thruster_bits(tmp_path):
    config = drone_config("ac", num_envs=4)
    trainer = Trainer(DroneVectorEnv(4), "ac", config, seed=1)
    path = trainer.save_policy(tmp_path / "p.pt", name="bits")
    assert load_file(path, BERNOULLI_POLICY_FORMAT)["format"] in POLICY_LOADERS
    policy = load_policy(path)
    obs, _ = DroneVectorEnv(5).reset(seed=0)
    for deterministic in (True, False):
        bits = policy.act(obs, deterministic=deterministic)
        assert bits.shape == (5, 3)
        assert bits.dtype == np.int64
        assert set(np.unique(bits)) <= {0, 1}
        assert policy.act(obs[0], deterministic=deterministic).shape == (3,)


def test_the_shipped_ppo_policy_lands_at_least_90_percent_of_100_seeds():
    # Seeds 10000.. : no training run resets a drone with them (training seeds its 256 from 0).
    heard: list[tuple[int, int]] = []
    report = evaluate_landing(
        load_policy(SHIPPED["ppo"]), 100, 10_000, on_progress=lambda *p: heard.append(p)
    )
    assert report.landed_pct >= 90.0
    # Progress: the episodes ended so far, rising to all 100, each step that ended some.
    ended = [done for done, total in heard if total == 100]
    assert len(ended) == len(heard) > 1
    assert ended == sorted(set(ended))
    assert ended[-1] == 100


def test_every_shipped_drone_policy_is_a_small_bernoulli_policy_file():
    for algo, path in SHIPPED.items():
        assert path.stat().st_size < 64_000
        policy = load_policy(path)
        assert policy.metadata["algo"] == algo
        assert policy.act(np.zeros(15, np.float32)).tolist() in (
            [a, b, c] for a in (0, 1) for b in (0, 1) for c in (0, 1)
        )


def test_train_and_eval_on_the_command_line(tmp_path):
    # (make drone-policies, below, trains the other three through the same command.)
    run = tmp_path / "ppo"
    result = subprocess.run(
        skybridge(
            "agent", "train", "--sim", "drone", "--algo", "ppo", "--steps", "4096", "--quiet",
            "--num-envs", "32", "--run-dir", str(run),
        ),
        capture_output=True, text=True, timeout=120, cwd=ROOT,
    )  # fmt: skip
    assert result.returncode == 0, result.stderr
    assert load_policy(run / "policy.pt").metadata["global_step"] == 4096
    gif = tmp_path / "episode.gif"
    result = subprocess.run(
        skybridge(
            "agent", "eval", "--sim", "drone", "--policy", str(run / "policy.pt"),
            "--episodes", "50", "--gif", str(gif), "--json",
        ),
        capture_output=True, text=True, timeout=120, cwd=ROOT,
    )  # fmt: skip
    assert result.returncode == 0, result.stderr
    report = json.loads(result.stdout)
    assert report["episodes"] == 50
    total = sum(report[f"{k}_pct"] for k in ("landed", "crashed", "out_of_fuel"))
    assert total + report["out_of_bounds_pct"] + report["time_limit_pct"] == pytest.approx(100.0)
    assert gif.read_bytes()[:6] == b"GIF89a"


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (["train", "--sim", "drone", "--algo", "a2c"], "drone learns with"),
        (["train", "--sim", "c172", "--algo", "gae"], "c172 learns with"),
        (["train", "--sim", "drone:upside-down"], "unknown drone variant"),
        (["eval", "--sim", "drone", "--policy", "agent/policies/c172.pt"], "not a drone policy"),
        (["eval", "--sim", "drone", "--episodes", "0"], "--episodes"),
    ],
)
def test_bad_drone_commands_fail_with_one_line(args, message, tmp_path):
    result = subprocess.run(
        skybridge("agent", *args, "--run-dir", str(tmp_path)) if args[0] == "train"
        else skybridge("agent", *args),
        capture_output=True, text=True, timeout=60, cwd=ROOT,
    )  # fmt: skip
    assert result.returncode == 2
    assert "error:" in result.stderr
    assert message in result.stderr
    assert "Traceback" not in result.stderr


def test_make_drone_policies_in_short_form(tmp_path):
    result = subprocess.run(
        [
            "make", "--no-print-directory", "-o", ".venv/.installed", "drone-policies",
            "DRONE_STEPS=16384", f"DRONE_POLICY_DIR={tmp_path}",
            f"DRONE_RUNS={tmp_path / 'runs'}",
        ],
        capture_output=True, text=True, timeout=120, cwd=ROOT,
    )  # fmt: skip
    assert result.returncode == 0, result.stderr
    for algo in SHIPPED:
        policy = load_policy(tmp_path / f"drone-{algo}.pt")
        assert policy.metadata["algo"] == algo
        assert policy.metadata["seed"] == 0


def test_drones_hosted_on_the_bus_step_as_the_local_batch_and_train(router_endpoint):
    with contextlib.ExitStack() as stack:
        session = open_session(connect=[router_endpoint])
        stack.callback(session.close)
        bridge = Bridge(session, SIMS["drone"], "random", 4, "drones", "skybridge")
        bridge.start()
        stack.callback(bridge.close)
        remote = RemoteVectorEnv("drone", 4, connect=[router_endpoint], bridges=["drones"])
        stack.callback(remote.close)
        local = DroneVectorEnv(4)
        np.testing.assert_array_equal(remote.reset(seed=7)[0], local.reset(seed=7)[0])
        rng = np.random.default_rng(0)
        for _ in range(60):
            actions = rng.integers(0, 2, (4, 3))
            got, want = remote.step(actions.astype(np.float32)), local.step(actions)
            for a, b in zip(got[:4], want[:4], strict=True):
                np.testing.assert_array_equal(a, b)
        with pytest.raises(ValueError, match="bits"):
            remote.step(np.full((4, 3), 0.5))
        config = drone_config("ppo", num_envs=4, n_steps=32, minibatch_size=64)
        trainer = Trainer(remote, "ppo", config, seed=0)
        trainer.train(256)
        assert trainer.global_step == 256
        assert trainer.history[-1]["losses"]["entropy"] > 0


def test_reinforce_trains_only_on_episodes_that_end_inside_the_rollout():
    def collect(complete: bool):
        torch.manual_seed(0)
        config = drone_config("reinforce", num_envs=3, n_steps=40, complete_episodes=complete)
        envs = DroneVectorEnv(3, max_steps=15)
        model = ActorCritic(15, 3, config.network)
        collector = RolloutCollector(envs, model, RunningNormalizer((15,)), config, seed=0)
        return collector.collect()[0]

    everything, complete = collect(False), collect(True)
    assert (complete.valid <= everything.valid).all()
    dropped = everything.valid & ~complete.valid
    for i in range(3):
        steps = np.flatnonzero(dropped[:, i].numpy())
        assert steps.size > 0  # the last episode is still running at step 40
        assert (~complete.valid[steps[0] :, i]).all()  # a suffix: everything after the last end
    kept = complete.valid
    # Monte-Carlo returns (lambda = 1) of finished episodes do not depend on the rollout's end.
    torch.testing.assert_close(complete.advantages[kept], everything.advantages[kept])
