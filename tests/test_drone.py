"""The delivery drone (sim.drone) against hand-computed frames, its rules and its Gymnasium API."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

import sim
from sim.animation import save_gif
from sim.drone import (
    FAILURE_REWARD,
    LANDING_REWARD,
    STEP_COST,
    DroneEnv,
    DroneVectorEnv,
    render_frame,
)

MAIN, LEFT, RIGHT, NONE = (1, 0, 0), (0, 1, 0), (0, 0, 1), (0, 0, 0)


def placed(**state: float) -> DroneEnv:
    """A drone reset with seed 0, then moved to ``state`` (sim units), its potential updated."""
    env = DroneEnv()
    env.reset(seed=0)
    batch = env.batch
    for name, value in state.items():
        setattr(batch, name, float(value))
    rad = np.radians(batch.angle)
    batch.sin, batch.cos = np.sin(rad), np.cos(rad)
    batch.potential = batch._potential(*batch.bottom_centre(), batch.speed())
    return env


def test_one_frame_of_each_thruster_matches_the_seed_physics():
    env = placed(x=400, y=300, px=100, py=500)
    obs, *_ = env.step(MAIN)
    b = env.batch
    # vy = (-0.6 thrust + 0.3 gravity) * 0.99 drag; fuel 1000 - 2.
    assert b.vy == pytest.approx(-0.297)
    assert b.y == pytest.approx(300 - 0.297)
    assert b.vx == 0.0
    assert b.fuel == 998
    assert obs[3] == pytest.approx(-0.0297)
    assert obs[6] == pytest.approx(0.998)

    env = placed(x=400, y=300, px=100, py=500, angle=30)
    env.step(MAIN)
    # Thrust along the body's up axis: (0.6 sin 30, -0.6 cos 30), then drag.
    assert env.batch.vx == pytest.approx(0.6 * 0.5 * 0.99)
    assert env.batch.vy == pytest.approx((-0.6 * np.cos(np.radians(30)) + 0.3) * 0.99)

    env = placed(x=400, y=300, px=100, py=500)
    env.step(LEFT)
    # omega -0.3 deg/frame, added to the angle, then angular drag 0.95; side thrust costs 1.
    assert env.batch.angle == pytest.approx(-0.3)
    assert env.batch.omega == pytest.approx(-0.285)
    assert env.batch.fuel == 999
    env.step(RIGHT)
    assert env.batch.omega == pytest.approx((-0.285 + 0.3) * 0.95)
    assert env.batch.vx == 0.0  # side thrusters only turn the drone

    env = placed(x=400, y=300, px=100, py=500)
    env.step(NONE)
    env.step(NONE)
    assert env.batch.vy == pytest.approx((0.3 * 0.99 + 0.3) * 0.99)  # free fall
    assert env.batch.fuel == 1000


def test_thrusters_need_fuel_and_an_empty_tank_ends_the_episode():
    env = placed(x=400, y=300, px=100, py=500, fuel=1)
    _, reward, terminated, truncated, info = env.step((1, 1, 1))
    # Main fires on the last unit (fuel 1 -> -1, clamped to 0); the side thrusters cannot.
    assert env.batch.fuel == 0.0
    assert env.batch.omega == 0.0
    assert env.batch.vy == pytest.approx(-0.297)
    assert terminated
    assert not truncated
    assert info == {"is_success": False, "termination_reason": "out_of_fuel"}
    assert reward < FAILURE_REWARD + 1


def test_landing_needs_the_bottom_centre_on_the_platform_slow_and_upright():
    # Bottom centre 8 px above the platform's centre line, falling 1 px/frame: after one frame
    # it is 6.7 px inside the 20 px tall platform, at 1.29 px/frame.
    env = placed(x=400, y=300 - 10 - 8, vy=1.0, px=400, py=300)
    obs, reward, terminated, truncated, info = env.step(NONE)
    assert terminated
    assert not truncated
    assert info == {"is_success": True, "termination_reason": "landed"}
    assert obs[13] == 1.0
    assert obs[14] == 0.0
    assert reward > LANDING_REWARD - 1

    # 49 px off centre still lands; 52 px misses (the platform is 100 px wide).
    assert placed(x=449, y=282, vy=1.0, px=400, py=300).step(NONE)[2]
    assert not placed(x=452, y=282, vy=1.0, px=400, py=300).step(NONE)[2]
    # Faster than 3 px/frame passes through the platform.
    _, _, terminated, _, _ = placed(x=400, y=282, vy=3.2, px=400, py=300).step(NONE)
    assert not terminated
    # Tilted beyond 20 degrees does not land (the bottom centre still on the platform).
    assert not placed(x=400, y=282, vy=1.0, angle=25, px=400, py=300).step(NONE)[2]
    assert placed(x=400, y=282, vy=1.0, angle=19, px=400, py=300).step(NONE)[2]


def test_the_ground_and_the_window_edges_crash_the_drone():
    env = placed(x=400, y=549, vy=2.0, px=100, py=300)
    obs, reward, terminated, _, info = env.step(NONE)
    assert terminated
    assert info["termination_reason"] == "crashed"
    assert obs[14] == 1.0
    assert reward < FAILURE_REWARD + 1
    env = placed(x=-49, y=300, vx=-2.0, px=400, py=300)
    _, _, terminated, _, info = env.step(NONE)
    assert terminated
    assert info["termination_reason"] == "out_of_bounds"
    # The ground line is 50 px above the window's bottom edge: y = 550 does not crash.
    assert not placed(x=400, y=549, vy=0.7, px=100, py=300).step(NONE)[2]


def test_the_time_limit_truncates_and_does_not_terminate():
    env = DroneEnv(max_steps=5, random_spawn=False)
    env.reset(seed=3)
    for step in range(5):
        _, _, terminated, truncated, info = env.step((step % 2, 0, 0))
        assert not terminated
    assert truncated
    assert info == {"is_success": False, "truncation_reason": "time_limit"}


def test_the_reward_is_bounded_and_ends_with_the_landing_or_failure_bonus():
    envs = DroneVectorEnv(64)
    envs.reset(seed=1)
    rng = np.random.default_rng(0)
    for _ in range(400):
        actions = rng.integers(0, 2, (64, 3))
        actions[:, 0] = rng.random(64) < 0.55
        _, reward, terminated, _, infos = envs.step(actions)
        shaping = reward - np.where(
            infos["is_success"], LANDING_REWARD, np.where(terminated, FAILURE_REWARD, 0.0)
        )
        assert (np.abs(shaping) < 1.0).all()
    assert STEP_COST > 0


def test_gymnasium_make_passes_check_env_and_make_vec_gives_the_numpy_batch():
    env = gym.make(sim.DRONE_ENV_ID)
    check_env(env.unwrapped)
    assert env.action_space == gym.spaces.MultiBinary(3)
    assert env.observation_space.shape == (15,)
    envs = gym.make_vec(sim.DRONE_ENV_ID, num_envs=8)
    assert isinstance(envs, DroneVectorEnv)
    assert envs.num_envs == 8
    obs, _ = envs.reset(seed=0)
    assert obs.shape == (8, 15)
    assert obs.dtype == np.float32


def test_the_vector_env_equals_n_single_envs_with_the_same_seeds():
    n = 4
    envs = gym.make_vec(sim.DRONE_ENV_ID, num_envs=n)
    singles = [DroneEnv() for _ in range(n)]
    obs, _ = envs.reset(seed=10)
    np.testing.assert_array_equal(obs, [env.reset(seed=10 + i)[0] for i, env in enumerate(singles)])
    rng = np.random.default_rng(0)
    resetting, endings = [False] * n, 0
    for _ in range(1500):
        actions = rng.integers(0, 2, (n, 3))
        actions[:, 0] = rng.random(n) < 0.55
        obs, reward, terminated, truncated, infos = envs.step(actions)
        for i, env in enumerate(singles):
            if resetting[i]:  # next-step autoreset: the batch resets on the step after an end
                expected = (env.reset()[0], 0.0, False, False)
                resetting[i] = False
            else:
                o, r, te, tr, info = env.step(actions[i])
                expected = (o, r, te, tr)
                if te or tr:
                    resetting[i], endings = True, endings + 1
                    assert infos["_is_success"][i]
                    assert infos["is_success"][i] == info["is_success"]
            np.testing.assert_array_equal(obs[i], expected[0])
            assert (reward[i], terminated[i], truncated[i]) == expected[1:]
    assert endings > 20


@pytest.mark.parametrize("action", [(2, 0, 0), (0.5, 0, 0), (1, 0), (np.nan, 0, 0), "101"])
def test_bad_actions_are_refused(action):
    env = DroneEnv()
    env.reset(seed=0)
    before = env.telemetry()
    with pytest.raises(ValueError, match="thruster bits"):
        env.step(action)
    assert env.telemetry() == before
    envs = DroneVectorEnv(2)
    envs.reset(seed=0)
    with pytest.raises(ValueError, match="thruster bits"):
        envs.step([action, (0, 0, 0)])


def test_frames_show_the_world_and_make_a_gif(tmp_path):
    env = DroneEnv(render_mode="rgb_array", random_spawn=False)
    env.reset(seed=0)
    frames = [env.render()]
    for _ in range(10):
        env.step(MAIN)
        frames.append(env.render())
    frame = frames[-1]
    assert frame.shape == (300, 400, 3)
    assert frame.dtype == np.uint8
    colours = {tuple(c) for c in frame.reshape(-1, 3)}
    assert {(135, 206, 235), (90, 160, 60), (60, 60, 60), (200, 40, 40), (255, 170, 0)} <= colours
    # The drone's body sits where its state says, at half scale.
    x, y = env.telemetry()["x"], env.telemetry()["y"]
    assert tuple(render_frame(env.batch)[int(y / 2), int(x / 2)]) == (200, 40, 40)
    path = save_gif(frames, tmp_path / "episode.gif", fps=30)
    assert path.read_bytes()[:6] == b"GIF89a"
