import pytest

from sim.baseline import PIDAutopilot
from sim.flight import fly_episode, summarize


def test_pid_holds_the_seed_task_from_a_trimmed_start(make_env):
    env = make_env("hold-trimmed")
    summary = summarize(
        fly_episode(env, PIDAutopilot(), seed=0, agent_hz=env.task.agent_hz), last_s=60.0
    )
    assert summary["outcome"] == "time_limit"
    assert summary["duration_s"] == pytest.approx(180.0)
    assert summary["in_band_last_min_pct"] >= 90.0


@pytest.mark.parametrize("seed", range(4))
def test_pid_recovers_from_random_offsets(make_env, seed):
    env = make_env("hold", episode_s=180.0)  # +-300 ft, +-45 deg, +-10 kt, rolled and pitched
    summary = summarize(
        fly_episode(env, PIDAutopilot(), seed=seed, agent_hz=env.task.agent_hz), last_s=60.0
    )
    assert summary["outcome"] == "time_limit"
    assert summary["in_band_last_min_pct"] >= 90.0


def test_pid_follows_a_new_target(make_env):
    env = make_env("hold-trimmed", episode_s=240.0)
    pid = PIDAutopilot()
    obs, _ = env.reset(seed=0)
    env.set_target(heading_deg=254.0, altitude_ft=6300.0)
    for _ in range(env.task.max_steps):
        obs, _, terminated, truncated, _ = env.step(pid.act(obs))
        if terminated or truncated:
            break
    assert not terminated
    assert abs(obs[9]) < 10.0
    assert abs(obs[10]) < 2.0


def test_pid_is_deterministic_given_the_same_observations(make_env):
    env = make_env("hold")
    first = fly_episode(env, PIDAutopilot(), seed=3, agent_hz=env.task.agent_hz)
    second = fly_episode(env, PIDAutopilot(), seed=3, agent_hz=env.task.agent_hz)
    assert first.rewards == second.rewards


def test_the_set_point_offsets_move_where_the_pid_holds_the_aircraft(make_env):
    """A steady climb offset c holds the aircraft where 0.15 /s * error + c = 0, 33 ft above
    the target for 5 ft/s; a steady bank offset b holds it where the bank target (1 deg per deg
    of heading error) cancels it, 10 deg off the target heading for 10 deg."""
    env = make_env("hold-trimmed", episode_s=120.0)
    pid = PIDAutopilot()
    obs, _ = env.reset(seed=0)
    for _ in range(env.task.max_steps):
        action = pid.act(obs, bank_offset_deg=10.0, climb_offset_fps=5.0)
        obs, _, terminated, truncated, _ = env.step(action)
        if terminated or truncated:
            break
    assert not terminated
    assert obs[9] == pytest.approx(-5.0 / 0.15, abs=4.0)  # altitude error = target - altitude
    assert obs[10] == pytest.approx(-10.0, abs=1.0)
