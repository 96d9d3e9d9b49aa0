import math

import pytest
from hypothesis import given
from hypothesis import strategies as st

from sim.tasks import TASKS, RewardConfig, Target, make_task, replace_nested, reward, wrap_degrees

finite = st.floats(allow_nan=False, allow_infinity=False, width=64)


def test_presets_are_valid_and_distinct():
    assert {"hold", "hold-trimmed", "steps", "steps-turbulent"} <= set(TASKS)
    hold = TASKS["hold"]
    assert (hold.target.heading_deg, hold.target.altitude_ft) == (164.0, 6000.0)
    assert (hold.bands.heading_deg, hold.bands.altitude_ft) == (15.0, 10.0)
    assert (hold.initial.altitude_jitter_ft, hold.initial.heading_jitter_deg) == (300.0, 45.0)
    assert hold.substeps == 12
    assert TASKS["steps"].target_steps.count == 8
    assert TASKS["steps-turbulent"].weather.turbulence == "moderate"


def test_make_task_overrides_nested_fields_and_accepts_json_lists():
    task = make_task(
        "steps", weather={"wind_speed_kts": 10}, target_steps={"heading_change_deg": [5, 30]}
    )
    assert task.weather.wind_speed_kts == 10
    assert task.weather.turbulence == "none"
    assert task.target_steps.heading_change_deg == (5, 30)
    assert TASKS["steps"].weather.wind_speed_kts == 0.0  # presets are never mutated


@pytest.mark.parametrize(
    ("overrides", "message"),
    [
        ({"altitude": 5000}, "unknown option 'altitude'"),
        ({"target": {"altitude_ft": "high"}}, "finite numbers"),
        ({"target": {"altitude_ft": math.inf}}, "finite numbers"),
        ({"target": {"heading_deg": 400.0}}, r"\[0.0, 360.0\]"),
        ({"weather": {"turbulence": "bumpy"}}, "turbulence must be one of"),
        ({"target_steps": {"count": -1}}, "count"),
        ({"target_steps": {"altitude_change_ft": [500, 100]}}, "pair"),
        ({"reward": {"altitude_weight": 0.8, "heading_weight": 0.8}}, "sum to at most 1"),
        ({"agent_hz": 7.0}, "whole multiple"),
        ({"initial": {"trim": "yes"}}, "bool"),
        ({"weather": 3}, "must be a Weather or a dict"),
    ],
)
def test_bad_task_options_raise_clear_errors(overrides, message):
    with pytest.raises(ValueError, match=message):
        make_task("hold", **overrides)


def test_unknown_preset_names_the_choices():
    with pytest.raises(ValueError, match="hold-trimmed"):
        make_task("loop-the-loop")


def test_replace_nested_rejects_non_mappings():
    with pytest.raises(ValueError, match="mapping"):
        replace_nested(Target(), [("heading_deg", 3.0)])


@given(finite, finite)
def test_reward_is_bounded_and_peaks_on_target(altitude_error, heading_error):
    config = RewardConfig()
    value = reward(altitude_error, heading_error, config)
    assert 0.0 <= value <= config.altitude_weight + config.heading_weight <= 1.0
    assert value <= reward(0.0, 0.0, config)
    assert config.failure_reward >= -1.0


@given(finite.filter(lambda x: abs(x) < 1e6), finite.filter(lambda x: abs(x) < 1e6))
def test_reward_decreases_with_error(small, large):
    small, large = sorted((abs(small), abs(large)))
    config = RewardConfig()
    assert reward(large, 0.0, config) <= reward(small, 0.0, config)
    assert reward(0.0, large, config) <= reward(0.0, small, config)


@given(st.floats(min_value=-1e6, max_value=1e6))
def test_wrap_degrees_lands_in_half_open_range(angle):
    wrapped = wrap_degrees(angle)
    assert -180.0 <= wrapped < 180.0
    assert math.isclose(
        math.cos(math.radians(wrapped)), math.cos(math.radians(angle)), abs_tol=1e-6
    )
