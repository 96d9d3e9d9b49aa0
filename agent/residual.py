"""Residual flight: a learned correction on top of the PID baseline's controls.

Residual policy learning (Silver et al., 2018; Johannink et al., 2019): the aircraft flies the
c172x PID autopilot's controls (:class:`sim.baseline.PIDAutopilot`) plus a bounded correction
from the learned Gaussian policy, ``u = clip(u_pid + scale * clip(r, -1, 1), -1, 1)`` per
control. The policy sees the 11 states and the PID's 4 controls (which carry the PID's
integrators). Its mean head starts near zero, so training starts from the PID's flight (no
crashes, no search for the trim) and spends its steps on what the PID's fixed limits leave:
it learns to turn faster; climbs and descents stay at the PID's rates, which its
vertical-speed loop holds against any bounded offset (docs/agent.md).

:class:`ResidualVectorEnv` wraps training envs (local or :class:`bridge.client.RemoteVectorEnv`)
in this; :class:`ResidualPolicy` flies a trained policy the same way (``agent.load_policy``
returns one for a policy file saved with a ``residual`` entry). Both keep one PID per row of
a batch and restart a row's PID at its episode start.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import gymnasium as gym
import numpy as np

from agent.wrapped_policy import WrappedPolicy
from sim.baseline import PIDAutopilot
from sim.c172 import ACTION_FIELDS
from sim.tasks import is_finite_number

ACT_DIM = len(ACTION_FIELDS)


@dataclass(frozen=True)
class ResidualConfig:
    """How far the policy may move each control (aileron, elevator, rudder, throttle) away from
    the PID's, in the action's units ([-1, 1]), and the agent rate the PID runs at."""

    scale: tuple[float, ...] = (0.3, 0.3, 0.3, 0.5)
    agent_hz: float = 10.0

    def __post_init__(self) -> None:
        scale = tuple(self.scale)
        if len(scale) != ACT_DIM or not all(is_finite_number(s) and 0 < s <= 2 for s in scale):
            raise ValueError(f"ResidualConfig.scale must be 4 numbers in (0, 2], got {scale!r}")
        if not (is_finite_number(self.agent_hz) and self.agent_hz > 0):
            raise ValueError(f"ResidualConfig.agent_hz must be > 0, got {self.agent_hz!r}")
        object.__setattr__(self, "scale", tuple(float(s) for s in scale))


class PIDRows:
    """One PID autopilot per row of a batch of C172 observations."""

    def __init__(self, agent_hz: float) -> None:
        self.agent_hz = agent_hz
        self.pids: list[PIDAutopilot] = []

    def reset(self) -> None:
        """Every row starts afresh on its next observation."""
        self.pids = []

    def __call__(self, obs: np.ndarray, fresh: np.ndarray | None = None) -> np.ndarray:
        """The PID's ``(N, 4)`` controls for ``obs`` (``(N, 11)``); rows where ``fresh`` is
        true start a new episode."""
        if len(self.pids) != len(obs):
            self.pids = [PIDAutopilot(agent_hz=self.agent_hz) for _ in obs]
        elif fresh is not None:
            for row in np.flatnonzero(fresh):
                self.pids[row].reset()
        return np.stack([pid.act(row) for pid, row in zip(self.pids, obs, strict=True)])


def residual_inputs(obs: np.ndarray, pid_actions: np.ndarray) -> np.ndarray:
    """What the residual policy sees: the 11 states, then the PID's 4 controls."""
    return np.concatenate([obs, pid_actions], axis=1).astype(np.float32)


def applied_controls(
    pid_actions: np.ndarray, residual: np.ndarray, config: ResidualConfig
) -> np.ndarray:
    """The controls flown: the PID's plus the scaled residual, within the action bounds."""
    correction = np.asarray(config.scale, np.float32) * np.clip(residual, -1.0, 1.0)
    return np.clip(pid_actions + correction, -1.0, 1.0).astype(np.float32)


class ResidualPolicy(WrappedPolicy):
    """A trained residual policy flying on the PID; same ``act`` as any policy."""

    def __init__(self, policy: Any, config: ResidualConfig) -> None:
        super().__init__(policy)
        self.config = config
        self.pids = PIDRows(config.agent_hz)

    def reset(self) -> None:
        self.pids.reset()

    def _act(self, batch: np.ndarray, deterministic: bool) -> np.ndarray:
        pid_actions = self.pids(batch)
        residual = self.policy.act(residual_inputs(batch, pid_actions), deterministic)
        return applied_controls(pid_actions, residual, self.config)


class ResidualVectorEnv(gym.vector.VectorWrapper):
    """C172 training envs flown as PID + residual: actions are residuals in [-1, 1] and
    observations carry the PID's controls (:func:`residual_inputs`). Rewards, terminations
    and infos are the env's. The wrapped env must autoreset on the step after an episode ends
    (Gymnasium's default), which restarts that row's PID."""

    def __init__(self, env: gym.vector.VectorEnv, config: ResidualConfig | None = None) -> None:
        super().__init__(env)
        self.config = config or ResidualConfig()
        self.pids = PIDRows(self.config.agent_hz)
        self._ended = np.zeros(self.num_envs, dtype=bool)
        self._pid_actions = np.zeros((self.num_envs, ACT_DIM), dtype=np.float32)
        states = env.single_observation_space
        low = np.concatenate([states.low, -np.ones(ACT_DIM)]).astype(np.float32)
        high = np.concatenate([states.high, np.ones(ACT_DIM)]).astype(np.float32)
        self.single_observation_space = gym.spaces.Box(low, high, dtype=np.float32)
        self.observation_space = gym.vector.utils.batch_space(
            self.single_observation_space, self.num_envs
        )

    def reset(self, **kwargs: Any) -> tuple[np.ndarray, dict[str, Any]]:
        obs, info = self.env.reset(**kwargs)
        self.pids.reset()
        self._ended[:] = False
        self._pid_actions = self.pids(obs)
        return residual_inputs(obs, self._pid_actions), info

    def step(self, actions: Any) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, dict]:
        controls = applied_controls(self._pid_actions, np.asarray(actions), self.config)
        obs, rewards, terminated, truncated, infos = self.env.step(controls)
        self._pid_actions = self.pids(obs, fresh=self._ended)
        self._ended = np.logical_or(terminated, truncated)
        return residual_inputs(obs, self._pid_actions), rewards, terminated, truncated, infos
