"""Fly C172 episodes with any policy, keep their logs, and their figures: the one definition
of a flight's figures, which ``skybridge agent eval``, ``skybridge up`` and ``agent fly`` report.

Per-episode figures (:func:`episode_figures`), from the log of every step (row ``k``: the state
after action ``k``, the target then in force, the env's in-band flag and whether the target
changed on that step). Rows whose state is not finite (the failing step of a
``non_finite_state`` crash) are dropped first.

* ``crashed``: the episode terminated (altitude floor, ground contact, loss of control or a
  non-finite state) instead of reaching its time limit.
* ``in_band_pct``: % of steps inside both bands at once, +-10 ft and +-15 deg (the env's
  ``info["in_band"]``; a failing step is never in band).
* ``heading_5deg_pct``: % of steps with ``|heading error| <= 5`` deg.
* ``altitude_rms_ft``, ``heading_rms_deg``: root mean square of the observed altitude error and
  (wrapped) heading error over all steps.
* ``max_bank_deg``: the largest ``|roll|``.
* ``smoothness``: mean over steps ``k >= 1`` and the 4 controls of ``|a_k - a_(k-1)|``, the
  actions as applied (clipped to [-1, 1]); lower is smoother.
* ``responses``: one per commanded target change (``info["target_changed"]``). In a task
  without target steps (S1) the episode start is the one response instead, timed from t = 0.
  A response's segment runs from its change to the next change or the episode's end.

  - ``settle_s``: time from the change (the time of the first step that sees the new target,
    or 0 for the episode start) to the first step from which the aircraft stays in band until
    the segment ends; ``settled`` is false (and ``settle_s`` is ``None``) when the segment's
    last step is out of band, so an episode that crashes never settles its last response.
  - ``altitude_overshoot_ft``, ``heading_overshoot_deg``: the largest excursion past the new
    target in the direction the aircraft had to go (the sign of the error on the segment's
    first step), ``max(0, max(-sign(e_0) * e))`` over the segment, 0 if never past. The heading
    error is unwrapped along the segment, so a turn through +-180 stays continuous; a turn the
    long way round counts as no overshoot.
* ``held`` (tasks without target steps only, else ``None``): the episode reached its time limit
  and from its first minute on never left +-100 ft and +-15 deg of the target (the robustness
  suite's "holds").
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any, Protocol

import gymnasium as gym
import numpy as np

from sim.c172 import OBSERVATION_INDEX

ALTITUDE = OBSERVATION_INDEX["altitude"]
ROLL = OBSERVATION_INDEX["roll"]
ALTITUDE_ERROR = OBSERVATION_INDEX["altitude_error"]
HEADING_ERROR = OBSERVATION_INDEX["heading_error"]
HEADING_TIGHT_DEG = 5.0
HOLD_AFTER_S, HOLD_ALTITUDE_FT, HOLD_HEADING_DEG = 60.0, 100.0, 15.0


class Policy(Protocol):
    """Anything that maps an observation to an action: a learned policy or the PID baseline."""

    def act(self, obs: np.ndarray, deterministic: bool = True) -> np.ndarray: ...


@dataclass
class FlightLog:
    """Per-step records of one episode (row ``k`` is the state after action ``k``)."""

    agent_hz: float
    observations: list[np.ndarray] = field(default_factory=list)
    actions: list[np.ndarray] = field(default_factory=list)
    rewards: list[float] = field(default_factory=list)
    targets: list[tuple[float, float]] = field(default_factory=list)
    in_band: list[bool] = field(default_factory=list)
    target_changed: list[bool] = field(default_factory=list)
    outcome: str = ""
    terminated: bool = False

    @property
    def time_s(self) -> np.ndarray:
        return np.arange(1, len(self.rewards) + 1) / self.agent_hz

    def record(
        self,
        obs: np.ndarray,
        action: np.ndarray,
        step_reward: float,
        terminated: bool,
        truncated: bool,
        info: dict[str, Any],
    ) -> None:
        """Append one ``env.step`` (its ``action`` and what came back); on the last step also
        keep the outcome (the termination or truncation reason) and whether it terminated.
        With faulty sensors the log keeps the true state (``info["true_observation"]``), not
        what the policy saw, so the figures measure the flight."""
        true_obs = info.get("true_observation")
        self.observations.append(obs if true_obs is None else np.asarray(true_obs, np.float32))
        self.actions.append(np.asarray(action, dtype=np.float32))
        self.rewards.append(float(step_reward))
        self.targets.append((info["target_heading_deg"], info["target_altitude_ft"]))
        self.in_band.append(bool(info.get("in_band", False)))
        self.target_changed.append(bool(info.get("target_changed", False)))
        if terminated or truncated:
            self.outcome = info.get("termination_reason") or info.get("truncation_reason", "")
            self.terminated = bool(terminated)


# -- flying ---------------------------------------------------------------------------------

# Maps every env's latest observation to one action per env.
BatchAct = Callable[[list[np.ndarray]], Sequence[np.ndarray]]


def _fly(
    envs: Sequence[gym.Env],
    act: BatchAct,
    seeds: Sequence[int],
    agent_hz: float,
    options: dict[str, Any] | None,
    on_step: Callable[[int], Any] | None = None,
) -> list[FlightLog]:
    """One episode per env in lockstep, env ``i`` reset with ``seeds[i]``: ``act`` sees every
    env's latest observation each step (an ended episode's stays, its action unused)."""
    logs = [FlightLog(agent_hz=agent_hz) for _ in envs]
    obs = [env.reset(seed=seed, options=options)[0] for env, seed in zip(envs, seeds, strict=True)]
    flying = [True] * len(envs)
    steps = 0
    while any(flying):
        actions = act(obs)
        for i in (i for i, f in enumerate(flying) if f):
            obs[i], step_reward, terminated, truncated, info = envs[i].step(actions[i])
            logs[i].record(obs[i], actions[i], step_reward, terminated, truncated, info)
            flying[i] = not (terminated or truncated)
        steps += 1
        if on_step is not None:
            on_step(steps)
    return logs


def fly_episode(
    env: gym.Env,
    policy: Policy,
    seed: int,
    agent_hz: float,
    options: dict[str, Any] | None = None,
    on_step: Callable[[int], Any] | None = None,
) -> FlightLog:
    """Reset ``env`` (a C172 env, local or bridged) with ``seed`` and ``options`` and fly
    ``policy`` until the episode ends. ``agent_hz`` is the env's step rate; ``on_step`` is
    called with the number of steps flown after each."""
    if hasattr(policy, "reset"):
        policy.reset()
    return _fly(
        [env],
        lambda obs: [policy.act(obs[0], deterministic=True)],
        [seed],
        agent_hz,
        options,
        on_step,
    )[0]


def fly_batch(
    envs: Sequence[gym.Env],
    policy: Policy,
    seeds: Sequence[int],
    agent_hz: float,
    options: dict[str, Any] | None = None,
) -> list[FlightLog]:
    """Fly one episode per env (C172 envs, local or bridged, stepping at ``agent_hz``), env
    ``i`` reset with ``seeds[i]`` and ``options``, in lockstep: one ``policy.act`` call per
    step on the ``(N, 11)`` batch of every env's latest observation.

    The batch keeps its shape to the end (an ended episode's row stays, its action unused): a
    policy's numerics may depend on the batch size (e.g. torch's matrix kernels), never on how
    many episodes are still flying.
    """
    if hasattr(policy, "reset"):
        policy.reset()
    return _fly(
        envs,
        lambda obs: np.array(policy.act(np.stack(obs), deterministic=True), dtype=np.float32),
        seeds,
        agent_hz,
        options,
    )


# -- figures --------------------------------------------------------------------------------


@dataclass(frozen=True)
class StepResponse:
    """How one commanded target change (or, in S1, the episode start) was flown."""

    start_s: float
    settled: bool
    settle_s: float | None
    altitude_overshoot_ft: float
    heading_overshoot_deg: float


@dataclass(frozen=True)
class EpisodeFigures:
    """One episode's figures (see the module docstring for each definition)."""

    seed: int
    outcome: str
    crashed: bool
    steps: int
    duration_s: float
    in_band_pct: float
    heading_5deg_pct: float
    altitude_rms_ft: float
    heading_rms_deg: float
    max_bank_deg: float
    smoothness: float
    responses: tuple[StepResponse, ...]
    held: bool | None


def episode_figures(log: FlightLog, seed: int, from_start: bool) -> EpisodeFigures:
    """The figures of one flown episode. ``from_start``: the episode start is the one response
    (a task without target steps) instead of the commanded changes."""
    obs = np.asarray(log.observations, dtype=np.float64)
    finite = np.isfinite(obs).all(axis=1)
    obs = obs[finite]
    actions = np.clip(np.asarray(log.actions, dtype=np.float64)[finite], -1.0, 1.0)
    in_band = np.asarray(log.in_band, dtype=bool)[finite]
    changed = np.asarray(log.target_changed, dtype=bool)[finite]
    time_s = log.time_s[finite]
    starts = [0] if from_start else np.flatnonzero(changed).tolist()
    ends = [*starts[1:], len(obs)] if starts else []  # a crash may come before any change
    responses = tuple(
        step_response(obs[a:b], in_band[a:b], time_s[a:b], 0.0 if from_start else time_s[a])
        for a, b in zip(starts, ends, strict=True)
    )
    return EpisodeFigures(
        seed=seed,
        outcome=log.outcome,
        crashed=log.terminated,
        steps=len(obs),
        duration_s=len(log.rewards) / log.agent_hz,
        in_band_pct=100.0 * float(in_band.mean()),
        heading_5deg_pct=100.0 * float(np.mean(np.abs(obs[:, HEADING_ERROR]) <= HEADING_TIGHT_DEG)),
        altitude_rms_ft=_rms(obs[:, ALTITUDE_ERROR]),
        heading_rms_deg=_rms(obs[:, HEADING_ERROR]),
        max_bank_deg=float(np.max(np.abs(obs[:, ROLL]))),
        smoothness=float(np.mean(np.abs(np.diff(actions, axis=0)))) if len(actions) > 1 else 0.0,
        responses=responses,
        held=_held(obs, time_s, log.terminated) if from_start else None,
    )


def _held(obs: np.ndarray, time_s: np.ndarray, crashed: bool) -> bool:
    after = obs[time_s > HOLD_AFTER_S]
    return bool(
        not crashed
        and np.all(np.abs(after[:, ALTITUDE_ERROR]) <= HOLD_ALTITUDE_FT)
        and np.all(np.abs(after[:, HEADING_ERROR]) <= HOLD_HEADING_DEG)
    )


def step_response(
    obs: np.ndarray, in_band: np.ndarray, time_s: np.ndarray, start_s: float
) -> StepResponse:
    """Settle time and overshoots over one response's segment of rows (see the module doc)."""
    outside = np.flatnonzero(~in_band)
    settled = not outside.size or outside[-1] < len(in_band) - 1
    settle_at = outside[-1] + 1 if outside.size else 0
    return StepResponse(
        start_s=float(start_s),
        settled=bool(settled),
        settle_s=float(time_s[settle_at] - start_s) if settled else None,
        altitude_overshoot_ft=_overshoot(obs[:, ALTITUDE_ERROR]),
        heading_overshoot_deg=_overshoot(np.unwrap(obs[:, HEADING_ERROR], period=360.0)),
    )


def _overshoot(error: np.ndarray) -> float:
    """The largest excursion past zero error away from the first error's side, or 0."""
    return max(0.0, float(np.max(-np.sign(error[0]) * error)))


def _rms(values: np.ndarray) -> float:
    return float(np.sqrt(np.mean(np.square(values))))


def summarize(log: FlightLog, last_s: float = 60.0) -> dict[str, float | str]:
    """A flight's headline figures for a person (``skybridge up``, ``agent fly``): those of
    :func:`episode_figures`, the return, and the time in band over the last ``last_s``."""
    figures = episode_figures(log, seed=0, from_start=True)
    in_band = np.asarray(log.in_band, dtype=bool)
    last = max(1, round(last_s * log.agent_hz))
    return {
        "outcome": figures.outcome,
        "duration_s": figures.duration_s,
        "return": float(np.sum(log.rewards)),
        "in_band_pct": figures.in_band_pct,
        "in_band_last_min_pct": 100.0 * float(in_band[-last:].mean()),
        "altitude_rms_ft": figures.altitude_rms_ft,
        "heading_rms_deg": figures.heading_rms_deg,
        "max_bank_deg": figures.max_bank_deg,
        "mean_abs_control_change": figures.smoothness,
    }
