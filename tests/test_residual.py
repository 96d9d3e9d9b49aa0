"""Residual flight on the PID baseline: the training envs, the policy that flies, its file."""

import dataclasses

import gymnasium as gym
import numpy as np
import pytest
import torch

import sim
from agent.agent_sims import C172_OBSERVATION_BOUNDS
from agent.networks import NetworkConfig, make_actor
from agent.normalization import RunningNormalizer
from agent.policy import load_policy, save_policy
from agent.residual import PIDRows, ResidualConfig, ResidualPolicy, ResidualVectorEnv
from sim.baseline import PIDAutopilot
from sim.c172 import C172Env

TASK = {"task": "hold", "episode_s": 1.0}  # 10 steps an episode: the test crosses resets


def test_a_zero_residual_flies_exactly_the_pid_and_restarts_it_at_every_episode():
    envs = ResidualVectorEnv(gym.make_vec(sim.C172_ENV_ID, 2, vectorization_mode="sync", **TASK))
    singles = [C172Env(**TASK) for _ in range(2)]
    pids = [PIDAutopilot() for _ in range(2)]
    try:
        obs, _ = envs.reset(seed=[3, 4])
        expected = [env.reset(seed=seed)[0] for env, seed in zip(singles, (3, 4), strict=True)]
        ended, resets = [False, False], 0
        for step in range(25):
            np.testing.assert_array_equal(obs, np.stack(expected))
            controls = [pid.act(o) for pid, o in zip(pids, expected, strict=True)]
            obs, rewards, terminated, truncated, _ = envs.step(np.zeros((2, 2), np.float32))
            for row in range(2):
                if ended[row]:  # next-step autoreset: this step reset the row
                    pids[row].reset()
                    expected[row], _ = singles[row].reset()
                    reward, resets = 0.0, resets + 1
                else:
                    expected[row], reward, *_ = singles[row].step(controls[row])
                assert rewards[row] == pytest.approx(reward, abs=1e-6), step
            ended = list(terminated | truncated)
        assert resets == 4  # each row flew two episodes and began a third
        assert envs.single_action_space.shape == (2,)
    finally:
        envs.close()
        for env in singles:
            env.close()


def test_the_residual_moves_the_pids_set_points_by_its_scales():
    config = ResidualConfig(bank_deg=8.0, climb_fps=4.0)
    env = C172Env(**TASK)
    try:
        obs, _ = env.reset(seed=2)
    finally:
        env.close()
    residual = np.array([[0.5, -3.0]], np.float32)  # -3 is clipped to -1
    expected = PIDAutopilot().act(obs, bank_offset_deg=4.0, climb_offset_fps=-4.0)
    np.testing.assert_allclose(PIDRows(config)(obs[None], residual), expected[None], atol=1e-6)
    assert not np.allclose(expected, PIDAutopilot().act(obs))


@pytest.mark.parametrize(
    "residual", [np.zeros((1, 4)), np.zeros((2, 2)), np.array([[0.0, float("nan")]])]
)
def test_a_bad_residual_is_refused_and_leaves_the_pids_as_they_were(residual):
    env = C172Env(**TASK)
    try:
        obs, _ = env.reset(seed=2)
    finally:
        env.close()
    rows, pid = PIDRows(ResidualConfig()), PIDAutopilot()
    np.testing.assert_array_equal(rows(obs[None], np.zeros((1, 2))), pid.act(obs)[None])
    with pytest.raises(ValueError, match="residual"):
        rows(obs[None], residual)
    np.testing.assert_array_equal(rows(obs[None], np.zeros((1, 2))), pid.act(obs)[None])


@pytest.mark.parametrize(
    "settings",
    [{"bank_deg": 0.0}, {"climb_fps": float("nan")}, {"climb_fps": -1.0}, {"bank_deg": "5"},
     {"agent_hz": 0.0}],
)  # fmt: skip
def test_bad_residual_settings_are_refused(settings):
    with pytest.raises(ValueError, match="ResidualConfig"):
        ResidualConfig(**settings)


def _residual_policy_file(path, residual_settings, bias: float = 0.0):
    network = NetworkConfig()
    actor = make_actor(11, 2, network)
    with torch.no_grad():
        actor.mean.weight.zero_()
        actor.mean.bias.fill_(bias)
    normalizer = RunningNormalizer((11,), C172_OBSERVATION_BOUNDS)
    low, high = -np.ones(2, np.float32), np.ones(2, np.float32)
    metadata = {"name": "residual-test", "residual": residual_settings}
    return save_policy(path, actor, network, normalizer, low, high, metadata)


def test_a_residual_policy_file_flies_on_the_pid_it_was_trained_with(tmp_path):
    config = ResidualConfig(bank_deg=6.0, climb_fps=2.0)
    policy = load_policy(_residual_policy_file(tmp_path / "r.pt", dataclasses.asdict(config), 0.5))
    assert isinstance(policy, ResidualPolicy)
    assert policy.config == config
    env, pid = C172Env(**TASK), PIDAutopilot()
    try:
        obs, _ = env.reset(seed=1)
        policy.reset()
        for _ in range(12):  # the policy's PID restarts with the episode, as the PID's does
            action = policy.act(obs)
            expected = pid.act(obs, bank_offset_deg=3.0, climb_offset_fps=1.0)
            np.testing.assert_allclose(action, expected, atol=1e-6)
            obs, _, terminated, truncated, _ = env.step(action)
            if terminated or truncated:
                obs, _ = env.reset()
                policy.reset()
                pid.reset()
    finally:
        env.close()
    batch = np.stack([obs, obs])
    policy.reset()
    assert policy.act(batch).shape == (2, 4)


def test_a_policy_file_with_bad_residual_settings_is_refused(tmp_path):
    settings = {**dataclasses.asdict(ResidualConfig()), "gain": 2.0}
    with pytest.raises(ValueError, match="residual settings"):
        load_policy(_residual_policy_file(tmp_path / "r.pt", settings))
