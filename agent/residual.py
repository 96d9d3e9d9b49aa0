"""Residual flight: a learned outer loop on top of the PID baseline.

Residual policy learning (Silver et al., 2018; Johannink et al., 2019), on the PID's
set-points: the aircraft flies the c172x PID autopilot (:class:`sim.baseline.PIDAutopilot`),
and the learned Gaussian policy's two outputs ``r``, each clipped to [-1, 1], move its bank
command by ``bank_deg * r[0]`` and its vertical-speed command by ``climb_fps * r[1]``. The
PID's roll and vertical-speed loops track the moved set-points, so the policy chooses how hard
to turn and climb, and the PID's integrators work for it rather than against it: a first
residual on the PID's four controls could not climb faster than the PID, as those integrators
cancelled any bounded elevator or throttle offset (docs/agent.md).

The policy sees the 11 states, as the PID does. Its mean head starts near zero, so training
starts from the PID's flight (no crashes, no search for the trim) and spends its steps on what
the PID's fixed gains and limits leave.

:class:`ResidualVectorEnv` wraps training envs (local or :class:`bridge.client.RemoteVectorEnv`)
in this; :class:`ResidualPolicy` flies a trained policy the same way (``agent.load_policy``
returns one for a policy file saved with a ``residual`` entry). Both keep one PID per row of
a batch and restart a row's PID at its episode start.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import Any

import gymnasium as gym
import numpy as np

from agent.wrapped_policy import WrappedPolicy
from sim.baseline import PIDAutopilot
from sim.tasks import is_finite_number

RESIDUAL_DIM = 2  # bank command, vertical-speed command


@dataclass(frozen=True)
class ResidualConfig:
    """How far the policy may move each of the PID's set-points (at an output of +-1), and the
    agent rate the PID runs at."""

    bank_deg: float = 10.0  # the PID's bank command, deg
    climb_fps: float = 5.0  # the PID's vertical-speed command, ft/s
    agent_hz: float = 10.0

    def __post_init__(self) -> None:
        for field in dataclasses.fields(self):
            value = getattr(self, field.name)
            if not (is_finite_number(value) and value > 0):
                raise ValueError(f"ResidualConfig.{field.name} must be > 0, got {value!r}")


class PIDRows:
    """One PID autopilot per row of a batch of C172 observations, each flying its row's
    residual."""

    def __init__(self, config: ResidualConfig) -> None:
        self.config = config
        self.pids: list[PIDAutopilot] = []

    def reset(self) -> None:
        """Every row starts afresh on its next observation."""
        self.pids = []

    def __call__(
        self, obs: np.ndarray, residual: np.ndarray, fresh: np.ndarray | None = None
    ) -> np.ndarray:
        """The ``(N, 4)`` controls flown for ``obs`` (``(N, 11)``) and the policy's ``residual``
        (``(N, 2)``); rows where ``fresh`` is true start a new episode."""
        residual = np.asarray(residual, np.float64)
        if residual.shape != (len(obs), RESIDUAL_DIM):
            raise ValueError(
                f"expected {len(obs)} x {RESIDUAL_DIM} residuals, got {residual.shape}"
            )
        if not np.isfinite(residual).all():
            raise ValueError(f"residuals must be finite, got {residual.tolist()}")
        if len(self.pids) != len(obs):
            self.pids = [PIDAutopilot(agent_hz=self.config.agent_hz) for _ in obs]
        elif fresh is not None:
            for row in np.flatnonzero(fresh):
                self.pids[row].reset()
        c = self.config
        residual = np.clip(residual, -1.0, 1.0)
        controls = np.stack(
            [
                pid.act(
                    state, bank_offset_deg=c.bank_deg * bank, climb_offset_fps=c.climb_fps * climb
                )
                for pid, state, (bank, climb) in zip(self.pids, obs, residual, strict=True)
            ]
        )
        return controls.astype(np.float32)


class ResidualPolicy(WrappedPolicy):
    """A trained residual policy flying on the PID; same ``act`` as any policy."""

    def __init__(self, policy: Any, config: ResidualConfig) -> None:
        super().__init__(policy)
        self.config = config
        self.pids = PIDRows(config)

    def reset(self) -> None:
        self.pids.reset()

    def _act(self, batch: np.ndarray, deterministic: bool) -> np.ndarray:
        return self.pids(batch, self.policy.act(batch, deterministic))


class ResidualVectorEnv(gym.vector.VectorWrapper):
    """C172 training envs flown as PID + residual: actions are residuals in [-1, 1]^2;
    observations, rewards, terminations and infos are the env's. The wrapped env must autoreset
    on the step after an episode ends (Gymnasium's default), which restarts that row's PID."""

    def __init__(self, env: gym.vector.VectorEnv, config: ResidualConfig | None = None) -> None:
        super().__init__(env)
        self.config = config or ResidualConfig()
        self.pids = PIDRows(self.config)
        self._obs: np.ndarray | None = None
        self._ended = np.zeros(self.num_envs, dtype=bool)
        self._fresh = np.zeros(self.num_envs, dtype=bool)
        self.single_action_space = gym.spaces.Box(-1.0, 1.0, (RESIDUAL_DIM,), dtype=np.float32)
        self.action_space = gym.vector.utils.batch_space(self.single_action_space, self.num_envs)

    def reset(self, **kwargs: Any) -> tuple[np.ndarray, dict[str, Any]]:
        obs, info = self.env.reset(**kwargs)
        self.pids.reset()
        self._obs = obs
        self._ended[:] = False
        self._fresh[:] = False
        return obs, info

    def step(self, actions: Any) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, dict]:
        if self._obs is None:
            raise RuntimeError("ResidualVectorEnv.step before reset")
        controls = self.pids(self._obs, np.asarray(actions), fresh=self._fresh)
        obs, rewards, terminated, truncated, infos = self.env.step(controls)
        self._fresh = self._ended  # the rows that ended were reset by this step
        self._ended = np.logical_or(terminated, truncated)
        self._obs = obs
        return obs, rewards, terminated, truncated, infos
