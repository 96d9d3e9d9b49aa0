import dataclasses
import json

import numpy as np
import pytest

from agent.evaluation import (
    PID_BASELINE,
    SCENARIOS,
    Figures,
    PolicySpec,
    acceptance,
    evaluate,
    evaluate_suite,
    load,
    render_tables,
)
from sim.flight import FlightLog, StepResponse, episode_figures, fly_episode

SHORT = {"episode_s": 20.0, "target_steps": {"count": 2}}
S1_SHORT = dataclasses.replace(SCENARIOS["S1"], overrides={"episode_s": 20.0})
S2_SHORT = dataclasses.replace(SCENARIOS["S2"], overrides=SHORT)
S3_SHORT = dataclasses.replace(SCENARIOS["S3"], overrides=SHORT)


class LinearPolicy:
    """A fixed linear map of the observation, row by row (test data: no training involved).

    The sum runs over a leading axis, so each row of a batch gets exactly the bits it gets alone.
    """

    batched = True

    def __init__(self, roll_gain: float = -0.02) -> None:
        self.weights = np.zeros((11, 4), dtype=np.float32)
        self.weights[5, 0] = roll_gain  # roll -> aileron; positive rolls the aircraft over
        self.weights[10, 0] = 0.002  # heading error -> aileron
        self.weights[4, 1] = -0.05  # pitch -> elevator
        self.weights[9, 1] = 0.001  # altitude error -> elevator
        self.bias = np.array([0.0, 0.05, 0.0, 0.4], dtype=np.float32)

    def act(self, obs: np.ndarray, deterministic: bool = True) -> np.ndarray:
        return (np.asarray(obs)[..., :, None] * self.weights).sum(axis=-2) + self.bias


class OneAtATime(LinearPolicy):
    batched = False


def load_linear(path: str) -> LinearPolicy:
    """``[one-at-a-time][-unstable]``: the policy class, and whether it rolls over and crashes."""
    cls = OneAtATime if path.startswith("one-at-a-time") else LinearPolicy
    return cls(roll_gain=0.05 if path.endswith("unstable") else -0.02)


def make_log(
    altitude_error: list[float],
    heading_error: list[float],
    changed_at: tuple[int, ...] = (),
    actions: list[list[float]] | None = None,
    roll: list[float] | None = None,
) -> FlightLog:
    """A hand-built 1 Hz log; in band means |altitude error| <= 10 and |heading error| <= 15."""
    n = len(altitude_error)
    log = FlightLog(agent_hz=1.0, outcome="time_limit")
    for k in range(n):
        obs = np.zeros(11, dtype=np.float32)
        obs[9], obs[10], obs[5] = altitude_error[k], heading_error[k], (roll or [0.0] * n)[k]
        log.observations.append(obs)
        log.actions.append(np.asarray(actions[k] if actions else [0.0] * 4, dtype=np.float32))
        log.rewards.append(0.0)
        log.in_band.append(abs(altitude_error[k]) <= 10 and abs(heading_error[k]) <= 15)
        log.target_changed.append(k in changed_at)
    return log


def test_settle_time_and_overshoot_after_each_change():
    # change at row 2 (t = 3 s): climb 100 ft, overshoot 15 ft, in band from row 5 (t = 6 s);
    # change at row 7 (t = 8 s): turn left, overshoot 8 deg, out of band again at the end.
    altitude = [0, 0, 100, 40, -15, -5, 0, 0, 0, 30]
    heading = [0, 0, 0, 0, 0, 0, 0, -60, 8, 3]
    figures = episode_figures(make_log(altitude, heading, changed_at=(2, 7)), 0, from_start=False)
    assert figures.responses == (
        StepResponse(start_s=3.0, settled=True, settle_s=3.0, altitude_overshoot_ft=15.0,
                     heading_overshoot_deg=0.0),
        StepResponse(start_s=8.0, settled=False, settle_s=None, altitude_overshoot_ft=0.0,
                     heading_overshoot_deg=8.0),
    )  # fmt: skip


def test_s1_settles_from_t0_and_heading_unwraps_through_180():
    # 170 deg to turn right, flown the long way round (left, through +-180): no overshoot
    heading = [170, 179, -175, -120, -10, 0, 0]
    figures = episode_figures(make_log([0.0] * 7, heading), 0, from_start=True)
    (response,) = figures.responses
    assert response.settle_s == pytest.approx(5.0)  # row 4 is t = 5 s from the reset at t = 0
    assert response.heading_overshoot_deg == 0.0
    crossing = episode_figures(make_log([0.0] * 3, [170, 100, -30]), 0, from_start=True)
    assert crossing.responses[0].heading_overshoot_deg == pytest.approx(30.0)
    instant = episode_figures(make_log([5.0] * 3, [0.0] * 3), 0, from_start=True)
    assert instant.responses[0].settle_s == 1.0  # the first logged state, one step after reset


def test_band_percentages_rms_bank_and_smoothness():
    log = make_log(
        altitude_error=[0, 20, 0, -20],
        heading_error=[3, 3, 10, -30],
        actions=[[0, 0, 0, 0], [0.4, 0, 0, 0], [0.4, 0, 0, 2.0], [0.4, 0, 0, 1.0]],
        roll=[5, -30, 10, 0],
    )
    figures = episode_figures(log, 7, from_start=True)
    assert figures.seed == 7
    assert figures.in_band_pct == pytest.approx(50.0)
    assert figures.heading_5deg_pct == pytest.approx(50.0)
    assert figures.altitude_rms_ft == pytest.approx(np.sqrt(200.0))
    assert figures.heading_rms_deg == pytest.approx(np.sqrt((9 + 9 + 100 + 900) / 4))
    assert figures.max_bank_deg == pytest.approx(30.0)
    # |delta| per step over 4 controls: 0.4/4, then 1.0 (throttle clipped to 1)/4, then 0
    assert figures.smoothness == pytest.approx((0.1 + 0.25 + 0.0) / 3)
    assert not figures.crashed


@pytest.mark.parametrize(("scenario", "variant"), [(S2_SHORT, ""), (S1_SHORT, "-unstable")])
def test_batched_flight_equals_one_episode_at_a_time(make_env, scenario, variant):
    seeds = [0, 1, 2, 3]
    spec = PolicySpec("file", f"batched{variant}")
    batched = evaluate(spec, scenario, seeds, workers=1, loader=load_linear)
    env = make_env(scenario.task, **scenario.overrides)
    policy = load_linear(f"one-at-a-time{variant}")
    logs = [fly_episode(env, policy, seed, env.task.agent_hz) for seed in seeds]
    from_start = scenario is S1_SHORT
    assert batched.episodes == tuple(
        episode_figures(log, seed, from_start) for log, seed in zip(logs, seeds, strict=True)
    )
    assert batched.seeds == seeds
    if variant:  # the episodes crash one by one while the rest of the batch flies on
        assert batched.figures.crashes == len(seeds)
        assert len({e.steps for e in batched.episodes}) == len(seeds)
    else:
        assert batched.figures.responses == 2 * len(seeds)  # two changes per episode


def test_two_workers_fly_the_same_suite_as_one():
    specs = {"linear": PolicySpec("file", "batched"), "pid": PID_BASELINE}
    args = dict(scenarios=[S1_SHORT, S3_SHORT], episodes=3, first_seed=5, loader=load_linear)
    one = evaluate_suite(specs, workers=1, **args)
    two = evaluate_suite(specs, workers=2, **args)
    assert one.to_json() == two.to_json()
    assert one.seeds == (5, 6, 7)


def test_json_has_every_figure_for_every_scenario_and_policy():
    specs = {"linear": PolicySpec("file", "one-at-a-time"), "pid": PID_BASELINE}
    suite = evaluate_suite(
        specs, scenarios=[S1_SHORT, S2_SHORT], episodes=2, workers=1, loader=load_linear
    )
    document = json.loads(json.dumps(suite.to_json(), allow_nan=False))
    assert document["seeds"] == [0, 1]
    assert document["policies"]["pid"] == {"kind": "pid", "path": ""}
    figure_names = {f.name for f in dataclasses.fields(Figures)}
    for name in ("S1", "S2"):
        for policy in specs:
            result = document["scenarios"][name]["policies"][policy]
            assert set(result["figures"]) == figure_names
            assert [e["seed"] for e in result["episodes"]] == [0, 1]
            assert all("outcome" in e and "responses" in e for e in result["episodes"])
    (table,) = render_tables(suite)
    assert table.row_count == len(figure_names) - 3  # all but episodes, responses, mean
    assert len(table.columns) == 1 + 4  # the figure, then 2 scenarios x 2 policies
    checks = acceptance(suite, "linear")
    assert set(checks) == {
        "S1 no crashes", "S1 smoothness",
        "S2 no crashes", "S2 altitude RMS", "S2 heading RMS", "S2 smoothness",
    }  # fmt: skip


def test_pid_flies_the_seed_task_without_a_crash():
    result = evaluate(PID_BASELINE, SCENARIOS["S1"], seeds=range(4), workers=1)
    figures = result.figures
    assert figures.crashes == 0
    assert figures.settled_pct == 100.0
    assert figures.max_bank_max_deg < 35.0
    assert all(e.outcome == "time_limit" and e.duration_s == 300.0 for e in result.episodes)


def test_a_learned_policy_needs_a_loader():
    with pytest.raises(ValueError, match="loader"):
        evaluate(PolicySpec("file", "policy.pt"), S1_SHORT, [0], workers=1)
    with pytest.raises(ValueError, match="path"):
        PolicySpec("file")
    assert load(PID_BASELINE, agent_hz=10.0).dt == pytest.approx(0.1)


def test_an_episode_that_ends_before_its_first_target_change_has_no_responses():
    log = FlightLog(agent_hz=10.0)
    obs = np.zeros(11, dtype=np.float32)
    info = {"target_heading_deg": 164.0, "target_altitude_ft": 6000.0, "in_band": True}
    log.record(obs, np.zeros(4), 1.0, False, False, info)
    log.record(obs, np.zeros(4), -1.0, True, False, {**info, "termination_reason": "x"})
    figures = episode_figures(log, seed=0, from_start=False)
    assert figures.responses == ()
    assert figures.crashed


def test_flying_through_the_bus_gives_the_same_figures_as_local_envs(router_endpoint):
    specs = {"linear": PolicySpec("file", "batched"), "pid": PID_BASELINE}
    args = dict(scenarios=[S2_SHORT], episodes=2, workers=1, loader=load_linear)
    bussed = evaluate_suite(specs, router=router_endpoint, **args)
    assert bussed.to_json() == evaluate_suite(specs, **args).to_json()
    assert bussed.results["S2"]["pid"].figures.responses == 4  # the overrides reached the bridge
