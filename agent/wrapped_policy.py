"""A policy flown through per-row state: the base of :class:`agent.governor.GovernedPolicy`
and :class:`agent.residual.ResidualPolicy`."""

from __future__ import annotations

from typing import Any

import numpy as np


class WrappedPolicy:
    """Wraps a loaded policy; ``act`` takes one observation or a batch whose rows keep their
    own state (a governor's reference, a PID's integrators) from step to step. Call
    :meth:`reset` at every episode start."""

    batched = True

    def __init__(self, policy: Any) -> None:
        self.policy = policy

    @property
    def name(self) -> str:
        return self.policy.name

    @property
    def metadata(self) -> dict[str, Any]:
        return self.policy.metadata

    def reset(self) -> None:
        raise NotImplementedError

    def act(self, obs: np.ndarray, deterministic: bool = True) -> np.ndarray:
        obs = np.asarray(obs, dtype=np.float32)
        single = obs.ndim == 1
        action = self._act(obs[None] if single else obs, deterministic)
        return action[0] if single else action

    def _act(self, batch: np.ndarray, deterministic: bool) -> np.ndarray:
        raise NotImplementedError
