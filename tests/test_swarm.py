"""The swarm sim: MPE's contact force and integration order against hand-computed cases, each
experiment's observation and reward on hand-built states, the PettingZoo API, seeding, GIFs."""

from __future__ import annotations

import math

import numpy as np
import pytest
from pettingzoo.test import parallel_api_test
from PIL import Image

from sim import swarm
from sim.animation import save_gif
from sim.swarm import EXPERIMENTS, SwarmWorlds, contact_forces, integrate, make_config


@pytest.mark.parametrize("name", list(EXPERIMENTS))
def test_every_experiment_passes_the_pettingzoo_parallel_api_test(name):
    parallel_api_test(swarm.parallel_env(name), num_cycles=120)


@pytest.mark.parametrize("actions", ["discrete", "continuous"])
def test_the_other_action_kinds_pass_the_api_test_too(actions):
    parallel_api_test(swarm.parallel_env("exp10", actions=actions), num_cycles=120)


def test_contact_force_is_the_softplus_penetration_times_500_along_the_line_of_centres():
    touching = np.array([[0.1, 0.0], [0.0, 0.0]])  # centres 0.1 apart: radii 0.05 just touch
    force = contact_forces(touching)
    expected = 500 * math.log(2) * 1e-3  # k * log(1 + exp(0)) = 1e-3 ln 2
    np.testing.assert_allclose(force, [[expected, 0.0], [-expected, 0.0]], rtol=1e-12)
    overlapping = np.array([[0.0, 0.06], [0.0, 0.0]])  # 0.04 of penetration
    penetration = 1e-3 * math.log1p(math.exp(0.04 / 1e-3))
    np.testing.assert_allclose(contact_forces(overlapping)[0], [0.0, 500 * penetration])
    apart = np.array([[0.5, 0.0], [0.0, 0.0]])
    assert np.abs(contact_forces(apart)).max() < 1e-100
    coincident = contact_forces(np.zeros((2, 2)))
    np.testing.assert_array_equal(coincident, np.zeros((2, 2)))


def test_contact_forces_of_three_particles_sum_pairwise():
    positions = np.array([[0.0, 0.0], [0.09, 0.0], [0.0, 0.095]])
    pair = contact_forces
    expected_0 = pair(positions[[0, 1]])[0] + pair(positions[[0, 2]])[0]
    np.testing.assert_allclose(contact_forces(positions)[0], expected_0)
    np.testing.assert_allclose(contact_forces(positions).sum(0), 0.0, atol=1e-12)


def test_integration_damps_then_adds_the_force_then_moves_with_the_new_velocity():
    p, v = integrate(np.array([1.0, 2.0]), np.array([0.4, 0.0]), np.array([2.0, -1.0]), 1.0)
    # v = 0.4 * (1 - 0.25) + 2 * 0.1 = 0.5 ; v_y = -0.1 ; p += v * 0.1 (semi-implicit Euler)
    np.testing.assert_allclose(v, [0.5, -0.1])
    np.testing.assert_allclose(p, [1.05, 1.99])
    p, v = integrate(np.zeros(2), np.zeros(2), np.array([30.0, 40.0]), 1.0)
    np.testing.assert_allclose(v, [0.6, 0.8])  # 3 x 4 /s, capped to the max speed 1.0
    np.testing.assert_allclose(p, [0.06, 0.08])


def test_a_world_step_applies_action_and_contact_forces_to_the_followers_only():
    worlds = SwarmWorlds(make_config("exp6"), 1)
    worlds.reset([0])
    worlds.positions[0, 1:] = [[0.1, 0.0], [0.0, 0.0]]
    worlds.velocities[0, 1:] = 0.0
    leader_angle = worlds.leader_angle[0]
    action = np.array([[[0.0, 1.0, 0.0, 0.0, 0.0], [0.0, 0.0, 0.0, 0.0, 1.0]]])  # right, down
    worlds.step(swarm.action_to_force(action))
    push = 500 * math.log(2) * 1e-3
    np.testing.assert_allclose(worlds.velocities[0, 1], [(5.0 + push) * 0.1, 0.0])
    np.testing.assert_allclose(worlds.velocities[0, 2], [-push * 0.1, -0.5])
    np.testing.assert_allclose(worlds.positions[0, 2], [-push * 0.01, -0.05])
    angle = leader_angle + swarm.LEADER_OMEGA * 0.1
    np.testing.assert_allclose(
        worlds.positions[0, 0], 0.6 * np.array([np.cos(angle), np.sin(angle)])
    )


def test_action_kinds_map_onto_the_same_force():
    soft = swarm.action_to_force(np.array([0.1, 0.6, 0.2, 0.0, 0.1]))
    np.testing.assert_allclose(soft, [2.0, -0.5])
    np.testing.assert_allclose(swarm.action_to_force(3, "discrete"), [0.0, 5.0])
    np.testing.assert_allclose(
        swarm.action_to_force(np.array([0.2, -1.0]), "continuous"), [1.0, -5.0]
    )


def world_at(name: str, t: int = 0, activation: list[int] | None = None) -> SwarmWorlds:
    """One world of ``name`` with the leader at the origin moving +x at 0.3, agent_1 at
    (0.3, 0.4) moving +y at 0.5, further followers far away, landmark 0 at (0.3, 1.0)."""
    worlds = SwarmWorlds(make_config(name), 1)
    worlds.reset([0])
    worlds.positions[0] = [
        [0.0, 0.0],
        [0.3, 0.4],
        *[[5.0 + i, 5.0] for i in range(worlds.config.followers - 1)],
    ]
    worlds.velocities[0] = [[0.3, 0.0], [0.0, 0.5], *[[0.0, 0.0]] * (worlds.config.followers - 1)]
    if worlds.config.landmarks:
        worlds.landmarks[0, 0] = [0.3, 1.0]
        worlds.activation[0] = activation or [90] * worlds.config.landmarks
    worlds.t = t
    return worlds


def test_log_rewards_towards_the_current_lagged_or_active_goal_position():
    assert world_at("exp1").rewards()[0, 0] == pytest.approx(-math.log(0.5))
    assert world_at("exp2").rewards()[0, 0] == pytest.approx(-math.log(0.5))
    # exp4: 4 steps behind the leader, (-0.12, 0): d = hypot(0.42, 0.4)
    assert world_at("exp4").rewards()[0, 0] == pytest.approx(-math.log(math.hypot(0.42, 0.4)))
    # exp3 with its landmark active (switched on at step 5, now step 10): d = 0.6
    assert world_at("exp3", t=10, activation=[5]).rewards()[0, 0] == pytest.approx(-math.log(0.6))
    # ... and off again after its 25 steps
    assert world_at("exp3", t=30, activation=[5]).rewards()[0, 0] == pytest.approx(-math.log(0.5))


def test_alignment_rewards_mix_distance_and_the_positive_cosine():
    worlds = world_at("exp6")
    # perpendicular velocities: cosine 0
    assert worlds.rewards()[0, 0] == pytest.approx(0.7 * -math.log(0.5))
    worlds.velocities[0, 1] = [0.3, 0.3]  # cos 45 deg
    expected = 0.7 * -math.log(0.5) + 0.3 * math.cos(math.pi / 4)
    assert worlds.rewards()[0, 0] == pytest.approx(expected)
    worlds.velocities[0, 1] = [-0.3, 0.0]  # opposite: cosine -1 counts as 0
    assert worlds.rewards()[0, 0] == pytest.approx(0.7 * -math.log(0.5))
    # agent_2 follows agent_1 (chain), which is 4.7+ away: log distance only (agent_2 at rest)
    d = math.hypot(5.0 - 0.3, 5.0 - 0.4)
    assert worlds.rewards()[0, 1] == pytest.approx(0.7 * -math.log(d))


def test_bounded_rewards_of_exp9_and_exp10_use_the_predicted_target_and_the_shared_goal():
    for name in ("exp9", "exp10"):
        worlds = world_at(name)
        # predicted leader position (0.03, 0): d = hypot(0.27, 0.4); cosine 0
        expected = 0.7 * math.exp(-math.hypot(0.27, 0.4))
        assert worlds.rewards()[0, 0] == pytest.approx(expected)
        worlds.t, worlds.activation[0] = 12, [5, 80, 90]  # landmark 0 alone active
        assert worlds.rewards()[0, 0] == pytest.approx(math.exp(-0.6))
        assert (worlds.rewards() <= 1.0).all()
        assert (worlds.rewards() >= 0.0).all()


def test_the_shared_goal_is_the_last_activated_of_the_active_landmarks():
    worlds = world_at("exp8", t=14, activation=[10, 12, 3])
    worlds.landmarks[0] = [[0.0, 1.0], [1.0, 0.0], [-1.0, 0.0]]
    goals, active = worlds.goals()
    np.testing.assert_array_equal(goals[0], [[1.0, 0.0]] * 3)  # switched on at 12, the latest
    assert active.all()
    worlds.t = 40  # all windows over
    goals, active = worlds.goals()
    assert not active.any()
    np.testing.assert_array_equal(worlds.observations()[0][0, 6:9], [0.0, 0.0, 0.0])


def test_the_log_reward_stays_finite_at_zero_distance():
    assert swarm.log_reward(np.array(0.0)) == pytest.approx(-math.log(1e-3))
    for name in ("exp1", "exp3", "exp5", "exp6", "exp8"):
        worlds = world_at(name, t=10, activation=[5, 5, 5][: make_config(name).landmarks] or None)
        worlds.positions[0, 1] = worlds.positions[0, 0]
        if worlds.config.landmarks:
            worlds.landmarks[0] = worlds.positions[0, 1]
        worlds.velocities[0, 1] = worlds.velocities[0, 0] = 0.0
        rewards = worlds.rewards()
        assert np.isfinite(rewards).all()
        assert rewards[0, 0] == pytest.approx(-math.log(1e-3))


def test_observations_follow_each_experiment_by_hand():
    np.testing.assert_allclose(world_at("exp1").observations()[0][0], [-0.3, -0.4])
    # predicted offset (0.03 - 0.3, -0.4), own velocity
    np.testing.assert_allclose(
        world_at("exp2").observations()[0][0], [-0.27, -0.4, 0.0, 0.5], atol=1e-7
    )
    exp4 = world_at("exp4").observations()[0][0]  # inactive own goal: offset still seen
    np.testing.assert_allclose(exp4, [0.0, 0.5, -0.3, -0.4, 0.0, 0.6, 0.0], atol=1e-7)
    exp5 = world_at("exp5").observations()[0][0]
    np.testing.assert_allclose(exp5, [0.0, 0.5, -0.3, -0.4, 0.3, 0.0, 0.0, 0.6, 0.0], atol=1e-7)
    exp9 = world_at("exp9", t=6, activation=[5, 80, 90]).observations()
    # the leader's velocity is a quarter turn clockwise of agent_1's: -pi/2; |0.3| - |0.5|
    np.testing.assert_allclose(
        exp9[0][0], [-0.3, -0.4, -math.pi / 2, -0.2, 0.0, 0.6, 1.0], atol=1e-6
    )
    exp10 = world_at("exp10").observations()
    assert [o.shape[1] for o in exp10] == [17, 13, 13]
    # agent_1 sees agents 2 and 3 (not the leader, its target); agent_2 sees agent 3 only
    np.testing.assert_allclose(exp10[0][0, 9:13], [4.7, 4.6, 5.7, 4.6], atol=1e-6)
    np.testing.assert_allclose(exp10[1][0, 9:11], [1.0, 0.0], atol=1e-6)


def test_an_episode_is_a_function_of_its_seed_alone_or_in_a_batch():
    batch = SwarmWorlds(make_config("exp9"), 3)
    batch_obs = batch.reset([7, 8, 9])
    env = swarm.parallel_env("exp9")
    obs, _ = env.reset(seed=8)
    for i, agent in enumerate(env.possible_agents):
        np.testing.assert_array_equal(obs[agent], batch_obs[i][1])
    action = {agent: np.array([0.0, 1.0, 0.0, 0.5, 0.0], np.float32) for agent in env.agents}
    for _ in range(30):
        obs, rewards, *_ = env.step(action)
        batch_obs, batch_rewards, _ = batch.step(
            swarm.action_to_force(np.stack([np.stack(list(action.values()))] * 3))
        )
    for i, agent in enumerate(env.possible_agents):
        np.testing.assert_allclose(obs[agent], batch_obs[i][1])
        assert rewards[agent] == pytest.approx(batch_rewards[1, i])


def test_bad_input_raises_and_leaves_the_world_untouched():
    with pytest.raises(ValueError, match="unknown swarm experiment"):
        swarm.parallel_env("exp11")
    with pytest.raises(ValueError, match="unknown swarm options"):
        swarm.parallel_env("exp9", leader_speed=2)
    with pytest.raises(ValueError, match="actions must be"):
        swarm.parallel_env("exp9", actions="joystick")
    env = swarm.parallel_env("exp9")
    env.reset(seed=0)
    before = env.state()
    good = {agent: np.full(5, 0.2, np.float32) for agent in env.agents}
    for bad, message in (
        ({**good, "agent_1": np.array([np.nan, 0, 0, 0, 0], np.float32)}, "finite action"),
        ({**good, "agent_1": np.zeros(3, np.float32)}, "of shape"),
        ({**good, "agent_9": np.zeros(5, np.float32)}, "unknown agents"),
        ({"agent_1": good["agent_1"]}, "missing agents"),
    ):
        with pytest.raises(ValueError, match=message):
            env.step(bad)
    np.testing.assert_array_equal(env.state(), before)
    with pytest.raises(ValueError, match="finite"):
        env.world.step(np.full((1, 3, 2), np.inf))
    np.testing.assert_array_equal(env.state(), before)


def test_an_episode_animates_as_a_gif(tmp_path):
    env = swarm.parallel_env("exp9", render_mode="rgb_array")
    frames = swarm.record_episode(env, None, seed=1)
    assert len(frames) == 101
    assert env.render().shape == (320, 320, 3)
    path = save_gif(frames, tmp_path / "exp9.gif", fps=10)
    with Image.open(path) as gif:
        assert gif.n_frames > 50  # identical frames may merge, moving ones do not
    assert not np.array_equal(frames[0], frames[-1])
