"""The robustness suite's scenarios change the aircraft and the air as their docstrings say,
repeat bit for bit, leave nothing behind for the next episode, and fly in ``agent eval``."""

import dataclasses
import json
import math
import shutil

import numpy as np
import pytest

from agent.evaluation import ROBUST_SCENARIOS, SUITES, PolicySpec, acceptance, evaluate_suite
from agent.policy import load_policy
from sim.baseline import PIDAutopilot
from sim.c172 import (
    HEADING_NOISE_STD_DEG,
    OBSERVATION_INDEX,
    SENSOR_NOISE_STD,
    C172Env,
    randomized,
)
from sim.flight import FlightLog, episode_figures, fly_episode
from sim.tasks import ROBUST_TASKS, TASKS, Airframe, Microburst, make_task
from sim.units import FPS_PER_KT
from skybridge.cli import main

PITCH_RATE, ROLL_RATE = OBSERVATION_INDEX["pitch_rate"], OBSERVATION_INDEX["roll_rate"]
SHIPPED = "agent/policies/c172.pt"


def first_step(env: C172Env, action) -> np.ndarray:
    env.reset(seed=3)
    return env.step(np.asarray(action, dtype=np.float32))[0]


def control_effect(env: C172Env, axis: int, rate: int) -> float:
    """The change in a body rate after one step of half stick on ``axis``, against none."""
    stick = np.zeros(4)
    stick[axis], stick[3] = 0.5, 0.3
    return first_step(env, stick)[rate] - first_step(env, [0.0, 0.0, 0.0, 0.3])[rate]


@pytest.mark.parametrize(
    ("task", "axis", "rate", "fraction"),
    [("robust-elevator-40", 1, PITCH_RATE, 0.4), ("robust-aileron-50", 0, ROLL_RATE, 0.5)],
)
def test_a_control_surface_at_reduced_effectiveness_moves_the_aircraft_that_much_less(
    make_env, task, axis, rate, fraction
):
    ratio = control_effect(make_env(task), axis, rate) / control_effect(
        make_env("hold"), axis, rate
    )
    assert ratio == pytest.approx(fraction, abs=0.03)


def test_the_microburst_has_its_documented_shape():
    burst = Microburst(downdraft_fps=12.0, outflow_kts=15.0, radius_ft=3000.0)
    assert burst.wind_fps(0.0, 0.0) == (0.0, 0.0, 12.0)
    radii = np.linspace(1.0, 20_000.0, 20_001)
    outflow = np.array([burst.wind_fps(r, 0.0)[0] for r in radii])
    assert outflow.max() == pytest.approx(15.0 * FPS_PER_KT, rel=1e-6)
    assert radii[outflow.argmax()] == pytest.approx(1.1209 * 3000.0, abs=2.0)
    north, east, down = burst.wind_fps(-3000.0, 4000.0)  # outward, weaker down
    assert north < 0.0 < east
    assert east / north == pytest.approx(-4.0 / 3.0)
    assert down == pytest.approx(12.0 * math.exp(-((5000.0 / 3000.0) ** 2)))
    assert not Microburst().active


def test_flying_through_the_microburst_turns_a_headwind_into_a_tailwind_and_pushes_down(
    make_env,
):
    env = make_env("robust-microburst")
    pid = PIDAutopilot(agent_hz=env.task.agent_hz)
    obs, _ = env.reset(seed=0)
    along, down = [], []
    for _ in range(1500):  # the burst sits about 80 s ahead
        obs, _, terminated, truncated, _ = env.step(pid.act(obs))
        track = math.radians(env.task.target.heading_deg)
        north, east = env.sim["atmosphere/wind-north-fps"], env.sim["atmosphere/wind-east-fps"]
        along.append(north * math.cos(track) + east * math.sin(track))
        down.append(env.sim["atmosphere/wind-down-fps"])
        assert not terminated
        assert not truncated
    along_kts = np.array(along) / FPS_PER_KT
    assert along_kts.min() < -12.0  # 15 kt each way, near the core
    assert along_kts.max() > 12.0
    assert along_kts.argmin() < along_kts.argmax()  # headwind first
    assert 10.0 < max(down) <= 12.0
    env.reset(seed=1)  # the next episode's air is calm again
    assert env.sim["atmosphere/wind-down-fps"] == pytest.approx(0.0, abs=1e-9)


@pytest.mark.parametrize(
    ("task", "weight", "cg"),
    [("robust-heavy", 2256.0, None), ("robust-cg-forward", 2400.0, 38.5),
     ("robust-cg-aft", 2400.0, 47.3)],
)  # fmt: skip
def test_mass_and_balance_reach_their_weight_and_cg_and_do_not_outlive_the_episode(
    make_env, task, weight, cg
):
    env = make_env(task)
    env.reset(seed=0)
    loaded_weight, loaded_cg = env.sim.loaded_weight_lbs, env.sim.loaded_cg_x_in
    assert env.sim["inertia/weight-lbs"] == pytest.approx(weight)
    assert env.sim["inertia/cg-x-in"] == pytest.approx(loaded_cg if cg is None else cg)
    env.reset(seed=0, options={"airframe": Airframe()})
    assert env.sim["inertia/weight-lbs"] == pytest.approx(loaded_weight) == 1880.0
    assert env.sim["inertia/cg-x-in"] == pytest.approx(loaded_cg)


def test_an_airframe_that_needs_negative_ballast_is_refused_before_anything_moves(make_env):
    env = make_env("hold")
    env.reset(seed=0)
    with pytest.raises(ValueError, match="ballast"):
        env.reset(seed=1, options={"airframe": {"weight_lbs": 1500.0}})
    with pytest.raises(ValueError, match="ballast"):
        env.reset(seed=1, options={"airframe": {"cg_x_in": 40.0}})  # no weight to move it
    with pytest.raises(ValueError, match="ballast"):
        C172Env("hold", airframe={"weight_lbs": 1500.0})
    assert env.step(np.zeros(4, dtype=np.float32))[0].shape == (11,)  # the episode flies on


def test_partial_power_gives_that_fraction_of_full_throttle_power(make_env):
    power = {}
    for task in ("hold", "robust-power-70"):
        env = make_env(task)
        env.reset(seed=0)
        for _ in range(20):
            env.step(np.array([0.0, 0.0, 0.0, 1.0], dtype=np.float32))
        power[task] = env.sim["propulsion/engine/power-hp"]
    assert power["robust-power-70"] / power["hold"] == pytest.approx(0.7, abs=0.03)


@pytest.mark.parametrize(
    ("task", "severity", "wind"),
    [("robust-turbulence-severe", 6, 25.0), ("robust-turbulence-extreme", 7, 30.0)],
)
def test_severe_and_extreme_turbulence_use_the_milspec_curves(make_env, task, severity, wind):
    env = make_env(task)
    env.reset(seed=0)
    assert env.sim["atmosphere/turb-type"] == 3
    assert env.sim["atmosphere/turbulence/milspec/severity"] == severity
    assert env.task.weather.wind_speed_kts == wind


def sensed_and_true(env: C172Env, steps: int) -> tuple[np.ndarray, np.ndarray]:
    """What the PID saw and what was true, flying on the sensed observations."""
    pid = PIDAutopilot(agent_hz=env.task.agent_hz)
    obs, info = env.reset(seed=5)
    sensed, true = [obs], [info["true_observation"]]
    for _ in range(steps):
        obs, _, _, _, info = env.step(pid.act(obs))
        sensed.append(obs)
        true.append(info["true_observation"])
    return np.array(sensed, dtype=np.float64), np.array(true, dtype=np.float64)


def test_sensor_noise_has_its_documented_spread_and_the_truth_stays_in_info(make_env):
    sensed, true = sensed_and_true(make_env("hold", sensors={"noise": 1.0}), 2000)
    error = sensed - true
    np.testing.assert_allclose(error[:, :9].std(axis=0), SENSOR_NOISE_STD, rtol=0.1)
    np.testing.assert_allclose(error[:, 9], -error[:, 3], atol=1e-3)  # one altimeter
    assert error[:, 10].std() == pytest.approx(HEADING_NOISE_STD_DEG, rel=0.1)
    nominal = make_env("hold")
    nominal_obs, info = nominal.reset(seed=5)
    assert "true_observation" not in info
    np.testing.assert_array_equal(nominal_obs, true[0].astype(np.float32))


def test_sensor_delay_shows_the_observation_of_that_many_steps_ago(make_env):
    sensed, true = sensed_and_true(make_env("hold", sensors={"delay_steps": 2}), 30)
    np.testing.assert_array_equal(sensed[2:], true[:-2])
    np.testing.assert_array_equal(sensed[:3], np.repeat(true[:1], 3, axis=0))


def test_the_figures_of_a_noisy_flight_measure_the_true_state():
    log = FlightLog(agent_hz=10.0)
    info = {"target_heading_deg": 164.0, "target_altitude_ft": 6000.0, "in_band": True}
    sensed = np.full(11, 50.0, dtype=np.float32)
    for _ in range(3):
        log.record(sensed, np.zeros(4), 1.0, False, False, {**info, "true_observation": [0.0] * 11})
    assert episode_figures(log, seed=0, from_start=True).altitude_rms_ft == 0.0


@pytest.mark.parametrize("task", [f"robust-{name}" for name in ROBUST_TASKS])
def test_every_robust_scenario_repeats_bit_for_bit_and_leaves_the_next_episode_nominal(
    make_env, task
):
    short = {"episode_s": 20.0}
    env, fresh = make_env(task, **short), make_env("hold", **short)
    pid = PIDAutopilot(agent_hz=10.0)
    first = fly_episode(env, pid, 11, 10.0)
    again = fly_episode(env, pid, 11, 10.0)
    np.testing.assert_array_equal(first.observations, again.observations)
    nominal_options = {"weather": TASKS["hold"].weather, "airframe": Airframe(),
                       "sensors": TASKS["hold"].sensors, "initial": TASKS["hold"].initial,
                       "target_steps": TASKS["hold"].target_steps}  # fmt: skip
    after = fly_episode(env, pid, 12, 10.0, options=nominal_options)
    nominal = fly_episode(fresh, pid, 12, 10.0)
    np.testing.assert_array_equal(after.observations, nominal.observations)


def test_held_means_within_100_ft_and_15_deg_after_the_first_minute():
    def figures(altitude_error_at_61_s: float) -> bool | None:
        log = FlightLog(agent_hz=1.0)
        info = {"target_heading_deg": 164.0, "target_altitude_ft": 6000.0}
        for t in range(1, 90):
            obs = np.zeros(11, dtype=np.float32)
            obs[9] = 500.0 if t < 60 else (altitude_error_at_61_s if t == 61 else 0.0)
            log.record(obs, np.zeros(4), 0.0, False, t == 89, {**info, "truncation_reason": "x"})
        return episode_figures(log, seed=0, from_start=True).held

    assert figures(99.0) is True
    assert figures(101.0) is False


def test_the_shipped_policy_flies_two_robust_scenarios_without_a_crash():
    scenarios = [
        dataclasses.replace(ROBUST_SCENARIOS[name], overrides={"episode_s": 90.0})
        for name in ("turbulence-severe", "elevator-40")
    ]
    suite = evaluate_suite(
        {"policy": PolicySpec("file", SHIPPED), "pid": PolicySpec("pid")},
        scenarios=scenarios,
        episodes=3,
        workers=1,
        loader=load_policy,
    )
    for scenario in scenarios:
        assert suite.results[scenario.name]["policy"].figures.crashes == 0
    checks = acceptance(suite, "policy")
    assert {"turbulence-severe altitude RMS", "elevator-40 heading RMS"} <= set(checks)


def test_eval_flies_policies_side_by_side_on_a_suite_or_named_scenarios(tmp_path, capsys):
    assert SUITES["robust"] == tuple(ROBUST_TASKS)
    twin = tmp_path / "twin.pt"
    shutil.copyfile(SHIPPED, twin)
    out = tmp_path / "robust.json"
    args = ["agent", "eval", "--episodes", "1", "--workers", "1", "--policy", SHIPPED]
    assert main([*args, str(twin), "--scenarios", "power-70", "--out", str(out)]) == 0
    report = json.loads(out.read_text())
    assert list(report["scenarios"]) == ["power-70"]
    assert report["scenarios"]["power-70"]["task"] == "robust-power-70"
    flown = report["scenarios"]["power-70"]["policies"]
    assert list(flown) == ["c172-residual-ppo", "twin", "pid"]
    assert flown["twin"]["figures"] == flown["c172-residual-ppo"]["figures"]
    assert set(report["acceptance"]) == {"c172-residual-ppo", "twin"}
    assert "power-70 no crashes" in report["acceptance"]["twin"]
    assert main([*args, SHIPPED, "--scenarios", "power-70"]) == 2
    assert "given twice" in capsys.readouterr().err
    with pytest.raises(SystemExit) as exit_info:
        main([*args, "--suite", "robust", "--scenarios", "S1"])
    assert exit_info.value.code == 2
    assert "not allowed with argument" in capsys.readouterr().err


def test_randomized_training_draws_every_factor_from_its_range_repeatably():
    task = TASKS["steps-short-randomized"]
    spec = task.randomization
    draws = [randomized(task, np.random.default_rng(seed)) for seed in range(300)]
    again = [randomized(task, np.random.default_rng(seed)) for seed in range(300)]
    assert draws == again
    assert randomized(TASKS["steps-short"], np.random.default_rng(0)) is TASKS["steps-short"]
    weather = [d.weather for d in draws]
    airframes = [d.airframe for d in draws]
    assert {w.turbulence for w in weather} == {"none", *spec.turbulence}
    winds = [w.wind_speed_kts for w in weather if w.wind_speed_kts]
    assert spec.wind_speed_kts[0] <= min(winds) <= max(winds) <= spec.wind_speed_kts[1]
    bursts = [w.microburst for w in weather if w.microburst.active]
    assert 0.3 < len(bursts) / len(draws) < 0.7
    weakened = [a.elevator_effectiveness for a in airframes if a.elevator_effectiveness < 1.0]
    assert min(weakened) >= spec.elevator_effectiveness[0]
    assert all(a.weight_lbs >= spec.cg_min_weight_lbs for a in airframes if a.cg_x_in is not None)
    assert any(d.sensors.delay_steps == spec.delay_steps for d in draws)


def test_a_randomization_that_could_draw_negative_ballast_is_refused(make_env):
    with pytest.raises(ValueError, match="ballast"):
        make_env("steps-short-randomized", randomization={"weight_lbs": [1500.0, 2400.0]})
    with pytest.raises(ValueError, match="ballast"):  # a CG drawn at the loaded weight
        make_env(
            "steps-short-randomized",
            randomization={"weight_lbs": [1880.0, 2400.0], "cg_min_weight_lbs": 1000.0},
        )
    env = make_env("steps-short-randomized")
    first = [env.reset(seed=seed)[0] for seed in range(5)]
    np.testing.assert_array_equal(first, [env.reset(seed=seed)[0] for seed in range(5)])


@pytest.mark.parametrize(
    ("overrides", "message"),
    [
        ({"airframe": {"elevator_effectiveness": math.nan}}, "must be finite"),
        ({"airframe": {"weight_lbs": math.inf}}, "must be finite"),
        ({"airframe": {"power_fraction": 1.5}}, "must lie in"),
        ({"sensors": {"delay_steps": "2"}}, "must be an int"),
        ({"sensors": {"bogus": 1}}, "unknown option 'bogus'"),
        ({"weather": {"microburst": {"radius_ft": -1.0}}}, "must lie in"),
        ({"weather": {"turbulence": "violent"}}, "must be one of"),
        ({"randomization": {"turbulence": ["bogus"]}}, "must be levels of"),
        ({"randomization": {"wind_speed_kts": [30.0, 5.0]}}, "pair"),
    ],
)
def test_bad_robustness_options_are_refused_with_a_clear_error(make_env, overrides, message):
    env = make_env("hold")
    obs, _ = env.reset(seed=0)
    with pytest.raises(ValueError, match=message):
        make_task("hold", **overrides)
    # randomisation belongs to the task, not to one episode: a reset refuses it as such
    per_episode = "randomization" not in overrides
    with pytest.raises(ValueError, match=message if per_episode else "cannot change per episode"):
        env.reset(seed=1, options=overrides)
    np.testing.assert_array_equal(env.reset(seed=0)[0], obs)  # nothing of it stayed behind
