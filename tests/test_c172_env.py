import math

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env
from hypothesis import given, settings
from hypothesis import strategies as st

import sim
from sim.c172 import (
    ACTION_FIELDS,
    OBSERVATION_FIELDS,
    C172Env,
    action_to_controls,
    observation_from_telemetry,
)
from sim.tasks import TASKS

CRUISE = np.array([0.0, 0.0, 0.0, 0.5], dtype=np.float32)


@pytest.fixture(scope="module")
def shared_env():
    """One env for property tests, which run many examples (each test resets it)."""
    env = C172Env("hold")
    yield env
    env.close()


def rollout(env, seed, actions, options=None):
    obs, _ = env.reset(seed=seed, options=options)
    trajectory = [obs]
    for action in actions:
        obs, _, terminated, truncated, _ = env.step(action)
        trajectory.append(obs)
        if terminated or truncated:
            break
    return np.array(trajectory)


@pytest.mark.parametrize("task", sorted(TASKS))
def test_registered_env_passes_gymnasium_check_env(task):
    env = gym.make(sim.C172_ENV_ID, task=task)
    check_env(env.unwrapped)
    assert env.observation_space.shape == (len(OBSERVATION_FIELDS),) == (11,)
    assert env.action_space.shape == (len(ACTION_FIELDS),) == (4,)
    env.close()


def test_make_passes_task_kwargs_through():
    env = gym.make(sim.C172_ENV_ID, task="hold", weather={"turbulence": "light"}, episode_s=5.0)
    assert env.unwrapped.task.weather.turbulence == "light"
    assert env.unwrapped.task.max_steps == 50
    env.close()


@pytest.mark.parametrize("task", ["hold", "steps-turbulent"])
def test_same_seed_gives_bit_identical_trajectories(make_env, task):
    actions = np.random.default_rng(0).uniform(-0.3, 0.3, size=(400, 4)).astype(np.float32)
    env, other = make_env(task), make_env(task)
    first = rollout(env, 7, actions)
    rollout(env, 99, actions[::-1])  # a different episode in between
    again = rollout(env, 7, actions)
    fresh = rollout(other, 7, actions)
    assert len(first) == 401
    np.testing.assert_array_equal(first, again)
    np.testing.assert_array_equal(first, fresh)


def test_different_seeds_give_different_starts_and_turbulence(make_env):
    env = make_env(
        "steps-turbulent", initial={"altitude_jitter_ft": 0.0, "heading_jitter_deg": 0.0}
    )
    actions = np.tile(CRUISE, (200, 1))
    a, b = rollout(env, 1, actions), rollout(env, 2, actions)
    np.testing.assert_array_equal(a[0], b[0])  # same start: only the turbulence differs
    assert np.abs(a[-1] - b[-1]).max() > 1.0


def test_zero_controls_for_60_seconds_stay_finite(make_env):
    env = make_env(
        "hold",
        episode_s=60.0,
        limits={"floor_agl_ft": 0.0, "max_roll_deg": 180.0, "max_pitch_deg": 90.0},
    )
    trajectory = rollout(env, 3, np.zeros((600, 4), dtype=np.float32))
    assert len(trajectory) == 601
    assert np.isfinite(trajectory).all()
    assert env.telemetry()["time_s"] == pytest.approx(60.0, abs=1e-6)


def test_nose_down_dive_crashes_with_reason(make_env):
    env = make_env("hold", target={"altitude_ft": 1500.0}, initial={"pitch_deg": -10.0})
    env.reset(seed=0)
    dive = np.array([0.0, -1.0, 0.0, 1.0], dtype=np.float32)
    for _ in range(3000):
        _, step_reward, terminated, truncated, info = env.step(dive)
        if terminated or truncated:
            break
    assert terminated
    assert not truncated
    assert info["termination_reason"] in {"altitude_floor", "loss_of_control"}
    assert step_reward == env.task.reward.failure_reward


def test_full_aileron_is_loss_of_control(make_env):
    env = make_env("hold", limits={"max_roll_deg": 60.0})
    env.reset(seed=0)
    for _ in range(300):
        _, _, terminated, _, info = env.step(np.array([1.0, 0.0, 0.0, 0.5], dtype=np.float32))
        if terminated:
            break
    assert info["termination_reason"] == "loss_of_control"


def test_non_finite_state_terminates(make_env):
    env = make_env("hold")
    env.reset(seed=0)
    env.sim["atmosphere/wind-north-fps"] = math.nan  # poison the physics
    _, _, terminated, _, info = env.step(CRUISE)
    assert terminated
    assert info["termination_reason"] == "non_finite_state"


def test_time_limit_truncates_and_does_not_terminate(make_env):
    env = make_env("hold-trimmed", episode_s=3.0)
    env.reset(seed=0)
    for step in range(1, 31):
        _, _, terminated, truncated, info = env.step(CRUISE)
        assert not terminated
        assert truncated == (step == 30)
    assert info["truncation_reason"] == "time_limit"
    with pytest.raises(RuntimeError, match="reset"):
        env.step(CRUISE)


@pytest.mark.parametrize(
    "bad_action",
    [
        np.array([np.nan, 0, 0, 0], dtype=np.float32),
        np.array([0, np.inf, 0, 0], dtype=np.float32),
        np.zeros(3, dtype=np.float32),
        np.zeros((1, 4), dtype=np.float32),
        "full throttle",
        None,
    ],
)
def test_bad_actions_raise_and_leave_the_sim_untouched(make_env, bad_action):
    env = make_env("hold")
    env.reset(seed=0)
    env.step(CRUISE)
    before = env.telemetry()
    with pytest.raises(ValueError, match="action"):
        env.step(bad_action)
    assert env.telemetry() == before


def test_out_of_range_actions_are_clipped():
    assert action_to_controls([5.0, -5.0, 2.0, -3.0]) == (1.0, 1.0, -1.0, 0.0)
    assert action_to_controls([1e308, 1e308, 0.0, 0.0]) == (1.0, -1.0, -0.0, 0.5)
    assert action_to_controls([0.0, 0.5, -0.5, 1.0]) == (0.0, -0.5, 0.5, 1.0)


def test_the_action_check_refuses_every_non_finite_value_and_clips_the_rest():
    specials = [np.nan, np.inf, -np.inf, 1e308, -1e308, 0.0, -0.0, 1.0, -1.0, 2.0, 0.3]
    rng = np.random.default_rng(0)
    for _ in range(2000):
        action = rng.choice(specials + list(rng.uniform(-3, 3, 4)), size=4)
        if not np.isfinite(action).all():
            with pytest.raises(ValueError, match="finite"):
                action_to_controls(action)
            continue
        ail, ele, rud, thr = np.clip(action, -1.0, 1.0).tolist()
        assert action_to_controls(action) == (ail, -ele, -rud, 0.5 * (thr + 1.0))


def test_action_signs_follow_pilot_conventions(make_env):
    env = make_env("hold-trimmed")
    for index, field, sign in ((0, 0, 1.0), (1, 1, 1.0), (2, 2, 1.0)):  # p, q, r rates
        env.reset(seed=0)
        action = CRUISE.copy()
        action[index] = 0.5
        for _ in range(5):
            obs, *_ = env.step(action)
        assert sign * obs[field] > 1.0, (ACTION_FIELDS[index], obs[field])


def test_observation_errors_follow_the_target(make_env):
    env = make_env(
        "hold",
        target={"heading_deg": 10.0, "altitude_ft": 5000.0},
        initial={"heading_offset_deg": -20.0},
    )
    obs, info = env.reset(seed=0)
    assert info["target_heading_deg"] == 10.0
    assert obs[9] == pytest.approx(5000.0 - obs[3], abs=1e-2)
    env.set_target(heading_deg=350.0, altitude_ft=5500.0)
    obs, *_ = env.step(CRUISE)
    heading = env.telemetry()["heading_true_deg"]
    assert obs[10] == pytest.approx(((350.0 - heading + 180.0) % 360.0) - 180.0, abs=1e-3)
    assert obs[9] == pytest.approx(5500.0 - obs[3], abs=1e-2)
    with pytest.raises(ValueError, match="heading_deg"):
        env.set_target(heading_deg=math.nan)


def test_target_steps_command_new_targets_during_the_episode(make_env):
    env = make_env("steps", episode_s=90.0, target_steps={"count": 3})
    env.reset(seed=5)
    changes = []
    for step in range(1, env.task.max_steps + 1):
        _, _, terminated, truncated, info = env.step(CRUISE)
        if info.get("target_changed"):
            changes.append((step, info["target_heading_deg"], info["target_altitude_ft"]))
        if terminated or truncated:
            break
    assert len(changes) == 3
    previous = (env.task.target.heading_deg, env.task.target.altitude_ft)
    limits = env.task.target_steps.altitude_limits_ft
    for _, heading, altitude in changes:
        turn = abs(((heading - previous[0] + 180.0) % 360.0) - 180.0)
        assert 10.0 - 1e-9 <= turn <= 180.0
        assert abs(altitude - previous[1]) >= 200.0 - 1e-9 or altitude in limits
        assert limits[0] <= altitude <= limits[1]
        previous = (heading, altitude)


def test_more_target_steps_than_agent_steps_still_all_arrive(make_env):
    env = make_env("steps", episode_s=1.0, target_steps={"count": 30})
    env.reset(seed=0)
    changed = 0
    for _ in range(env.task.max_steps):
        *_, info = env.step(CRUISE)
        changed += bool(info.get("target_changed"))
    assert env._schedule == []
    assert 1 <= changed <= 10


def test_initial_conditions_are_randomised_within_their_bounds(make_env):
    env = make_env("hold")
    starts = []
    for seed in range(8):
        env.reset(seed=seed)
        t = env.telemetry()
        starts.append((t["altitude_ft"], t["heading_true_deg"], t["airspeed_kcas"]))
    starts = np.array(starts)
    assert np.all(np.abs(starts[:, 0] - 6000.0) <= 301.0)
    assert np.all(np.abs(((starts[:, 1] - 164.0 + 180.0) % 360.0) - 180.0) <= 45.01)
    assert np.all(np.abs(starts[:, 2] - 100.0) <= 11.0)
    assert len(np.unique(starts[:, 0])) == 8


def test_wind_blows_from_where_it_is_said_to(make_env):
    env = make_env("hold-trimmed", weather={"wind_speed_kts": 20.0, "wind_from_deg": 270.0})
    env.reset(seed=0)
    env.step(CRUISE)
    assert env.sim["atmosphere/wind-east-fps"] == pytest.approx(20.0 * 1.6878, rel=1e-3)
    assert env.telemetry()["airspeed_kcas"] == pytest.approx(100.0, abs=3.0)


def test_a_placement_takes_a_given_velocity_and_rotation_and_reads_them_back(make_env):
    env = make_env("hold")
    env.reset(seed=0)
    env.step(CRUISE)
    before = env.telemetry()
    env.set_pose(velocity_north_fps=150.0, velocity_down_fps=-8.0, roll_rate_dps=5.0)
    placed = env.telemetry()
    assert placed["velocity_north_fps"] == pytest.approx(150.0, abs=1e-9)
    assert placed["velocity_down_fps"] == pytest.approx(-8.0, abs=1e-9)
    assert placed["velocity_east_fps"] == pytest.approx(before["velocity_east_fps"], abs=1e-9)
    assert placed["roll_rate_dps"] == pytest.approx(5.0, abs=1e-9)
    assert placed["pitch_rate_dps"] == pytest.approx(before["pitch_rate_dps"], abs=1e-9)
    assert placed["altitude_ft"] == pytest.approx(before["altitude_ft"], abs=1e-6)
    env.step(CRUISE)
    assert env.telemetry()["altitude_ft"] > placed["altitude_ft"]  # climbing at 8 ft/s
    env.set_pose(altitude_ft=5000.0)  # without velocity fields: level, no rotation
    level = env.telemetry()
    assert level["velocity_down_fps"] == pytest.approx(0.0, abs=1e-9)
    assert level["roll_rate_dps"] == pytest.approx(0.0, abs=1e-2)  # the Earth's turn only


def test_a_placement_refuses_an_airspeed_beside_a_velocity_untouched(make_env):
    env = make_env("hold")
    env.reset(seed=0)
    before = env.telemetry()
    with pytest.raises(ValueError, match="airspeed_kcas or the velocity"):
        env.set_pose(airspeed_kcas=90.0, velocity_east_fps=10.0, altitude_ft=100.0)
    with pytest.raises(ValueError, match="roll_rate_dps"):
        env.set_pose(roll_rate_dps=math.nan)
    assert env.telemetry() == before


def test_the_floor_stands_on_the_configured_terrain(make_env):
    env = make_env("hold", initial={"terrain_elevation_ft": 433.0})
    env.reset(seed=0)
    start = env.telemetry()
    assert start["altitude_agl_ft"] == pytest.approx(start["altitude_ft"] - 433.0, abs=0.5)
    env.set_pose(altitude_ft=520.0)  # 87 ft above the ground: under the 100 ft floor
    assert env.telemetry()["altitude_agl_ft"] == pytest.approx(87.0, abs=0.5)
    _, _, terminated, _, info = env.step(CRUISE)
    assert terminated
    assert info["termination_reason"] == "altitude_floor"
    with pytest.raises(ValueError, match="terrain_elevation_ft"):
        C172Env("hold", initial={"terrain_elevation_ft": 20_000.0})


def test_trimmed_start_reports_trim(make_env):
    env = make_env("hold-trimmed")
    _, info = env.reset(seed=0)
    assert info["trimmed"] is True
    assert -1.0 < info["trim_throttle"] < 1.0


def test_failed_trim_is_reported_quietly(make_env, capfd):
    env = make_env(
        "hold",
        target={"altitude_ft": 19000.0},
        initial={"airspeed_kcas": 50.0, "pitch_deg": -20.0, "roll_deg": 60.0, "trim": True},
    )
    obs, info = env.reset(seed=0)
    assert info["trimmed"] is False
    assert "trim_throttle" not in info
    assert np.isfinite(obs).all()
    out, _ = capfd.readouterr()
    assert out == ""


def test_telemetry_has_the_full_record(make_env):
    env = make_env("hold")
    env.reset(seed=0)
    env.step(CRUISE)
    record = env.telemetry()
    for key in (
        "latitude_deg",
        "longitude_deg",
        "heading_true_deg",
        "airspeed_kcas",
        "vertical_speed_fpm",
        "load_factor",
        "alpha_deg",
        "aileron_deg",
        "elevator_deg",
        "rudder_deg",
        "engine_rpm",
        "on_ground",
    ):
        assert key in record
    assert record["latitude_deg"] == pytest.approx(47.45, abs=0.1)
    assert record["engine_rpm"] > 1000.0
    assert record["on_ground"] is False


@pytest.mark.parametrize(
    "options",
    [
        {"weather": {"turbulence": "hurricane"}},
        {"target": {"altitude_ft": math.nan}},
        {"target": {"heading": 10.0}},
        {"agent_hz": 5.0},
        {"initial": "fast"},
    ],
)
def test_bad_reset_options_raise_and_leave_the_episode_alone(make_env, options):
    env = make_env("hold")
    env.reset(seed=0)
    env.step(CRUISE)
    before = env.telemetry()
    with pytest.raises(ValueError, match=r"must|unknown|cannot"):
        env.reset(seed=1, options=options)
    assert env.telemetry() == before
    env.step(CRUISE)  # the episode carries on


def test_reset_options_apply_to_one_episode_only(make_env):
    env = make_env("hold")
    _, info = env.reset(seed=0, options={"target": {"altitude_ft": 4000.0}})
    assert info["target_altitude_ft"] == 4000.0
    _, info = env.reset(seed=0)
    assert info["target_altitude_ft"] == 6000.0


@settings(max_examples=60, deadline=None)
@given(st.lists(st.lists(st.floats(width=32), min_size=4, max_size=4), min_size=1, max_size=30))
def test_any_action_sequence_either_raises_or_flies_on(shared_env, action_rows):
    env = shared_env
    env.reset(seed=0)
    for row in action_rows:
        action = np.array(row, dtype=np.float32)
        if not np.isfinite(action).all():
            before = env.telemetry()
            with pytest.raises(ValueError, match="finite"):
                env.step(action)
            assert env.telemetry() == before
            continue
        obs, step_reward, terminated, truncated, info = env.step(action)
        assert env.observation_space.contains(obs) or terminated
        assert -1.0 <= step_reward <= 1.0
        if terminated or truncated:
            assert "termination_reason" in info or "truncation_reason" in info
            break


def test_make_vec_steps_a_batch_with_autoreset():
    envs = gym.make_vec(sim.C172_ENV_ID, num_envs=2, episode_s=1.0)
    obs, _ = envs.reset(seed=[0, 1])
    assert obs.shape == (2, 11)
    assert not np.array_equal(obs[0], obs[1])
    for _ in range(10):
        obs, _, terminated, truncated, _ = envs.step(np.tile(CRUISE, (2, 1)))
    assert truncated.all()
    assert not terminated.any()
    envs.close()


def test_observation_rebuilt_from_telemetry_matches_the_env(make_env):
    env = make_env("steps")
    obs, _ = env.reset(seed=4)
    rng = np.random.default_rng(0)
    for _ in range(30):
        obs, *_ = env.step(rng.uniform(-0.3, 0.3, 4))
        np.testing.assert_allclose(
            observation_from_telemetry(env.telemetry()), obs, rtol=1e-5, atol=1e-3
        )
