"""Fly one episode of the C172 with any policy, keep its log, and summarise it."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any, Protocol

import gymnasium as gym
import numpy as np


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
        keep the outcome (the termination or truncation reason) and whether it terminated."""
        self.observations.append(obs)
        self.actions.append(np.asarray(action, dtype=np.float32))
        self.rewards.append(float(step_reward))
        self.targets.append((info["target_heading_deg"], info["target_altitude_ft"]))
        self.in_band.append(bool(info.get("in_band", False)))
        self.target_changed.append(bool(info.get("target_changed", False)))
        if terminated or truncated:
            self.outcome = info.get("termination_reason") or info.get("truncation_reason", "")
            self.terminated = bool(terminated)


def fly_episode(
    env: gym.Env,
    policy: Policy,
    seed: int,
    agent_hz: float,
    options: dict[str, Any] | None = None,
    on_step: Callable[[int], Any] | None = None,
) -> FlightLog:
    """Reset ``env`` (a C172 env, local or bridged) with ``seed`` and ``options`` and fly
    ``policy`` until the episode ends. ``agent_hz`` is the env's step rate."""
    if hasattr(policy, "reset"):
        policy.reset()
    obs, _ = env.reset(seed=seed, options=options)
    log = FlightLog(agent_hz=agent_hz)
    while True:
        action = policy.act(obs, deterministic=True)
        obs, step_reward, terminated, truncated, info = env.step(action)
        log.record(obs, action, step_reward, terminated, truncated, info)
        if on_step is not None:
            on_step(len(log.rewards))
        if terminated or truncated:
            return log


def summarize(log: FlightLog, last_s: float = 60.0) -> dict[str, float | str]:
    """Headline figures: outcome, time in band (whole flight and last ``last_s``), RMS errors."""
    obs = np.asarray(log.observations, dtype=np.float64)
    actions = np.asarray(log.actions, dtype=np.float64)
    in_band = np.asarray(log.in_band, dtype=bool)
    last = max(1, round(last_s * log.agent_hz))
    return {
        "outcome": log.outcome,
        "duration_s": len(log.rewards) / log.agent_hz,
        "return": float(np.sum(log.rewards)),
        "in_band_pct": 100.0 * float(in_band.mean()),
        "in_band_last_min_pct": 100.0 * float(in_band[-last:].mean()),
        "altitude_rms_ft": float(np.sqrt(np.mean(obs[:, 9] ** 2))),
        "heading_rms_deg": float(np.sqrt(np.mean(obs[:, 10] ** 2))),
        "max_bank_deg": float(np.max(np.abs(obs[:, 5]))),
        "mean_abs_control_change": float(np.mean(np.abs(np.diff(actions, axis=0))))
        if len(actions) > 1
        else 0.0,
    }
