import dataclasses

import gymnasium as gym
import numpy as np
import pytest

import sim
from agent.governor import (
    ALTITUDE,
    ALTITUDE_ERROR,
    HEADING_ERROR,
    GovernedVectorEnv,
    GovernorConfig,
    ReferenceGovernor,
    heading_rate_dps,
)


def level(
    altitude: float,
    altitude_error: float,
    heading_error: float,
    yaw_rate: float = 0.0,
    speed: float = 160.0,
):
    """One C172 observation in level flight (only the fields the governor reads matter)."""
    obs = np.zeros(11, dtype=np.float32)
    obs[2], obs[ALTITUDE], obs[6] = yaw_rate, altitude, speed
    obs[ALTITUDE_ERROR], obs[HEADING_ERROR] = altitude_error, heading_error
    return obs[None]


def test_a_climb_command_is_released_at_the_climb_rate_while_the_aircraft_keeps_up():
    governor = ReferenceGovernor(GovernorConfig(climb_fpm=600.0, altitude_leash_ft=100.0))
    assert governor(level(6000, 0, 0))[0, ALTITUDE_ERROR] == 0
    # 1000 ft up is commanded: the policy first sees no error at all, then 1 ft a step (600
    # ft/min at 10 Hz) while the aircraft stays put inside the 100 ft leash.
    seen = [governor(level(6000, 1000, 0))[0, ALTITUDE_ERROR] for _ in range(120)]
    assert seen[0] == pytest.approx(1.0)
    assert np.diff(seen)[:99] == pytest.approx(1.0)
    # Beyond the leash the reference waits for the aircraft.
    assert seen[-1] == pytest.approx(seen[100])
    assert 100 <= seen[-1] <= 101
    # As the aircraft climbs, the reference moves on; at the target the error is the raw one.
    for altitude in np.arange(6000, 7001, 1.0):  # climbing at 600 ft/min
        last = governor(level(altitude, 7000 - altitude, 0))[0, ALTITUDE_ERROR]
    assert last == pytest.approx(0.0, abs=1e-3)
    assert governor.altitude_offset[0] == 0


def test_descents_release_at_their_own_rate_and_small_changes_pass_straight_through():
    governor = ReferenceGovernor(GovernorConfig(descent_fpm=1200.0))
    governor(level(6000, 0, 0))
    assert governor(level(6000, -500, 0))[0, ALTITUDE_ERROR] == pytest.approx(-2.0)
    small = ReferenceGovernor()
    small(level(6000, 0, 0))
    assert small(level(6000, 0.5, 0))[0, ALTITUDE_ERROR] == pytest.approx(0.5)


def test_turning_is_not_mistaken_for_a_heading_command():
    governor = ReferenceGovernor()
    # A 3 deg/s turn (yaw rate, wings level) closing a 20 deg heading error.
    for k in range(40):
        seen = governor(level(6000, 0, 20 - 0.3 * k, yaw_rate=3.0))
    assert governor.heading_offset[0] == 0
    assert seen[0, HEADING_ERROR] == pytest.approx(8.3)
    # A 90 deg command arrives: seen as the old error, then released at 3 deg/s.
    seen = governor(level(6000, 0, 90 + 8.0, yaw_rate=3.0))
    assert seen[0, HEADING_ERROR] == pytest.approx(8.0 + 0.3, abs=0.05)
    assert governor.heading_offset[0] == pytest.approx(89.7, abs=0.05)


def test_heading_rate_follows_the_bank():
    obs = np.zeros((1, 11))
    obs[0, 1], obs[0, 5] = 2.0, 30.0  # pitch rate in a 30 deg bank
    assert heading_rate_dps(obs)[0] == pytest.approx(1.0)


def test_fresh_rows_restart_and_others_keep_their_reference():
    governor = ReferenceGovernor()
    governor(np.concatenate([level(6000, 0, 0), level(6000, 0, 0)]))
    governor(np.concatenate([level(6000, 800, 0), level(6000, 800, 0)]))
    seen = governor(
        np.concatenate([level(6000, 800, 0), level(6000, 800, 0)]), fresh=np.array([True, False])
    )
    assert seen[0, ALTITUDE_ERROR] == pytest.approx(800)
    assert seen[1, ALTITUDE_ERROR] < 10


@pytest.mark.parametrize("field", ["climb_fpm", "turn_dps", "altitude_leash_ft"])
@pytest.mark.parametrize("value", [0.0, -1.0, float("nan"), "fast"])
def test_bad_settings_are_refused(field, value):
    with pytest.raises(ValueError, match=field):
        GovernorConfig(**{field: value})


def test_governed_training_envs_reward_the_tracking_of_the_reference():
    envs = GovernedVectorEnv(
        gym.make_vec(sim.C172_ENV_ID, 2, vectorization_mode="sync", task="steps-short")
    )
    try:
        obs, _ = envs.reset(seed=3)
        for _ in range(5):
            obs, rewards, terminated, truncated, _ = envs.step(np.zeros((2, 4), np.float32))
        config = dataclasses.replace(envs.reward_config)
        expected = config.altitude_weight * np.exp(
            -np.abs(obs[:, ALTITUDE_ERROR]) / config.altitude_scale_ft
        ) + config.heading_weight * np.exp(
            -np.abs(obs[:, HEADING_ERROR]) / config.heading_scale_deg
        )
        assert rewards == pytest.approx(expected, rel=1e-5)
        assert not terminated.any()
        assert not truncated.any()
    finally:
        envs.close()
