"""A reference governor: large target changes reach the policy as a moving reference.

A policy trained to hold a target sees altitude errors of a few hundred feet and heading errors
of tens of degrees. A commanded change of 2000 ft or 180 deg would hold its inputs at their
bounds for minutes, a state it never saw (and in which it stalls or overbanks). The governor
does what an autopilot's vertical-speed and turn-rate modes do: it releases a large change at a
standard rate (by default 300 ft/min up, 500 ft/min down, 3 deg/s), and the policy flies
towards a reference that moves at that rate. The reference waits while the aircraft lags it by
more than a leash (50 ft, 15 deg), so the policy's errors stay in the range it knows.

It works on observations alone (the 11 C172 states of :mod:`sim.c172`): the commanded
altitude is ``altitude + altitude_error`` and a change of commanded heading shows as a jump of
the heading error that the heading rate (from the body rates and attitude) does not explain.
Changes smaller than the thresholds pass straight through. It keeps one reference per row of
a batch; :meth:`ReferenceGovernor.reset` starts every row afresh (call it at every episode
start).
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import Any

import gymnasium as gym
import numpy as np

from agent.wrapped_policy import WrappedPolicy
from sim.c172 import OBSERVATION_INDEX
from sim.tasks import RewardConfig, is_finite_number

ALTITUDE, PITCH, ROLL = (OBSERVATION_INDEX[name] for name in ("altitude", "pitch", "roll"))
PITCH_RATE, YAW_RATE = OBSERVATION_INDEX["pitch_rate"], OBSERVATION_INDEX["yaw_rate"]
ALTITUDE_ERROR = OBSERVATION_INDEX["altitude_error"]
HEADING_ERROR = OBSERVATION_INDEX["heading_error"]


@dataclass(frozen=True)
class GovernorConfig:
    """Release rates, leashes and thresholds of :class:`ReferenceGovernor`."""

    climb_fpm: float = 300.0
    descent_fpm: float = 500.0
    turn_dps: float = 3.0
    altitude_leash_ft: float = 50.0
    heading_leash_deg: float = 15.0
    altitude_threshold_ft: float = 1.0
    heading_threshold_deg: float = 2.0
    agent_hz: float = 10.0

    def __post_init__(self) -> None:
        for field in dataclasses.fields(self):
            value = getattr(self, field.name)
            if not is_finite_number(value) or value <= 0:
                raise ValueError(f"GovernorConfig.{field.name} must be a number > 0, got {value!r}")


def _wrap(degrees: np.ndarray) -> np.ndarray:
    return (degrees + 180.0) % 360.0 - 180.0


def _toward_zero(offset: np.ndarray, step: np.ndarray | float) -> np.ndarray:
    return np.sign(offset) * np.maximum(np.abs(offset) - step, 0.0)


def heading_rate_dps(obs: np.ndarray) -> np.ndarray:
    """The rate of change of heading (deg/s) from the body rates and attitude of ``obs``."""
    roll, pitch = np.radians(obs[:, ROLL]), np.radians(obs[:, PITCH])
    q, r = obs[:, PITCH_RATE], obs[:, YAW_RATE]
    return (q * np.sin(roll) + r * np.cos(roll)) / np.maximum(np.cos(pitch), 0.1)


class ReferenceGovernor:
    """Maps a batch of observations to the same observations with their two errors taken
    against the governed reference instead of the commanded target."""

    def __init__(self, config: GovernorConfig | None = None) -> None:
        self.config = config or GovernorConfig()
        self.reset()

    def reset(self) -> None:
        """Start every row afresh: the next observation's errors pass unchanged."""
        self._previous: tuple[np.ndarray, np.ndarray, np.ndarray] | None = None
        self.altitude_offset = np.zeros(0)
        self.heading_offset = np.zeros(0)

    def __call__(self, obs: np.ndarray, fresh: np.ndarray | None = None) -> np.ndarray:
        """Governed copies of ``obs`` (``(N, 11)``); rows where ``fresh`` is true start a new
        episode (their reference restarts on their target)."""
        obs = np.asarray(obs, dtype=np.float64)
        commanded_altitude = obs[:, ALTITUDE] + obs[:, ALTITUDE_ERROR]
        heading_rate = heading_rate_dps(obs)
        if self._previous is None or self._previous[0].shape != commanded_altitude.shape:
            self.altitude_offset = np.zeros(len(obs))
            self.heading_offset = np.zeros(len(obs))
        else:
            self._absorb_changes(obs, commanded_altitude, heading_rate)
            if fresh is not None:
                self.altitude_offset[fresh] = 0.0
                self.heading_offset[fresh] = 0.0
        self._previous = (commanded_altitude, obs[:, HEADING_ERROR].copy(), heading_rate)
        self._release(obs)
        governed = obs.copy()
        governed[:, ALTITUDE_ERROR] = obs[:, ALTITUDE_ERROR] - self.altitude_offset
        governed[:, HEADING_ERROR] = _wrap(obs[:, HEADING_ERROR] - self.heading_offset)
        return governed.astype(np.float32)

    def _absorb_changes(
        self, obs: np.ndarray, commanded_altitude: np.ndarray, heading_rate: np.ndarray
    ) -> None:
        """Add each row's change of commanded target (if any) to its unreleased offset."""
        config, dt = self.config, 1.0 / self.config.agent_hz
        previous_altitude, previous_heading_error, previous_rate = self._previous
        altitude_change = commanded_altitude - previous_altitude
        expected_heading_error = previous_heading_error - 0.5 * (previous_rate + heading_rate) * dt
        heading_change = _wrap(obs[:, HEADING_ERROR] - expected_heading_error)
        self.altitude_offset += np.where(
            np.abs(altitude_change) > config.altitude_threshold_ft, altitude_change, 0.0
        )
        self.heading_offset = _wrap(
            self.heading_offset
            + np.where(np.abs(heading_change) > config.heading_threshold_deg, heading_change, 0.0)
        )

    def _release(self, obs: np.ndarray) -> None:
        """Move each reference towards its target at the standard rate, unless the aircraft
        lags it by more than the leash."""
        config, dt = self.config, 1.0 / self.config.agent_hz
        climb = np.where(self.altitude_offset > 0, config.climb_fpm, config.descent_fpm) / 60.0
        lagging = np.abs(obs[:, ALTITUDE_ERROR] - self.altitude_offset) > config.altitude_leash_ft
        self.altitude_offset = np.where(
            lagging, self.altitude_offset, _toward_zero(self.altitude_offset, climb * dt)
        )
        turning_lag = np.abs(_wrap(obs[:, HEADING_ERROR] - self.heading_offset))
        self.heading_offset = np.where(
            turning_lag > config.heading_leash_deg,
            self.heading_offset,
            _toward_zero(self.heading_offset, config.turn_dps * dt),
        )


class GovernedPolicy(WrappedPolicy):
    """A C172 policy flying behind a :class:`ReferenceGovernor`; same ``act`` as the policy."""

    def __init__(self, policy: Any, config: GovernorConfig | None = None) -> None:
        super().__init__(policy)
        self.governor = ReferenceGovernor(config)

    def reset(self) -> None:
        self.governor.reset()

    def _act(self, batch: np.ndarray, deterministic: bool) -> np.ndarray:
        return self.policy.act(self.governor(batch), deterministic=deterministic)


class GovernedVectorEnv(gym.vector.VectorWrapper):
    """Training envs seen through the governor: the two errors of every observation are taken
    against the governed reference and the reward is the task's reward on those errors (a
    failing step keeps the env's failure reward). The wrapped env must autoreset on the step
    after an episode ends (Gymnasium's default), which restarts that row's reference."""

    def __init__(
        self,
        env: gym.vector.VectorEnv,
        config: GovernorConfig | None = None,
        reward: RewardConfig | None = None,
    ) -> None:
        super().__init__(env)
        self.governor = ReferenceGovernor(config)
        self.reward_config = reward or RewardConfig()
        self._ended = np.zeros(self.num_envs, dtype=bool)

    def reset(self, **kwargs: Any) -> tuple[np.ndarray, dict[str, Any]]:
        obs, info = self.env.reset(**kwargs)
        self.governor.reset()
        self._ended[:] = False
        return self.governor(obs), info

    def step(self, actions: Any) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, dict]:
        obs, rewards, terminated, truncated, infos = self.env.step(actions)
        governed = self.governor(obs, fresh=self._ended)
        config = self.reward_config
        tracking = config.altitude_weight * np.exp(
            -np.abs(governed[:, ALTITUDE_ERROR]) / config.altitude_scale_ft
        ) + config.heading_weight * np.exp(
            -np.abs(governed[:, HEADING_ERROR]) / config.heading_scale_deg
        )
        rewards = np.where(terminated | self._ended, rewards, tracking)
        self._ended = np.logical_or(terminated, truncated)
        return governed, rewards, terminated, truncated, infos
