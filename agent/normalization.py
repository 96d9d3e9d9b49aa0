"""Observation preprocessing whose parameters travel with the policy: fixed input bounds, then
a running normalisation."""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import torch


class RunningNormalizer:
    """Clips observations to fixed ``bounds``, then normalises them by a running mean and
    variance (Chan et al.'s parallel update, as SB3's ``VecNormalize``) and clips the result to
    ``[-clip, clip]``.

    The bounds are domain knowledge, not statistics: a C172 policy sees altitude errors beyond
    +-300 ft as +-300 ft, so a 2000 ft step looks like a large step it has trained on rather
    than a state it has never seen. A pair ``(v, v)`` pins an input to ``v``, which normalises
    to 0: the policy ignores it. Each pair ``(i, j)`` of ``magnitudes`` first replaces input
    ``i`` by the length of the vector ``(x_i, x_j)`` (for the C172: ground speed from the north
    and east velocities, which does not depend on the heading). The statistics update only
    while ``training`` is true; a loaded policy is frozen.
    """

    def __init__(
        self,
        shape: tuple[int, ...],
        bounds: Sequence[tuple[float, float]] | None = None,
        clip: float = 10.0,
        epsilon: float = 1e-8,
        magnitudes: Sequence[tuple[int, int]] = (),
    ) -> None:
        self.mean = np.zeros(shape, dtype=np.float64)
        self.var = np.ones(shape, dtype=np.float64)
        self.count = epsilon
        if bounds is None:
            bounds = [(-np.inf, np.inf)] * shape[0]
        self.low = np.array([low for low, _ in bounds], dtype=np.float64)
        self.high = np.array([high for _, high in bounds], dtype=np.float64)
        if self.low.shape != self.mean.shape or not (self.low <= self.high).all():
            raise ValueError(
                f"need one (low, high) pair with low <= high per observation, got {list(bounds)}"
            )
        self.clip, self.epsilon = clip, epsilon
        self.magnitudes = np.array(magnitudes, dtype=np.int64).reshape(-1, 2)
        if (self.magnitudes < 0).any() or (self.magnitudes >= shape[0]).any():
            raise ValueError(f"magnitude pairs index past {shape[0]} inputs: {list(magnitudes)}")
        self.training = True

    def update(self, batch: np.ndarray) -> None:
        batch = np.asarray(batch, dtype=np.float64).reshape(-1, *self.mean.shape)
        batch_mean, batch_var, n = batch.mean(axis=0), batch.var(axis=0), batch.shape[0]
        delta, total = batch_mean - self.mean, self.count + n
        self.mean = self.mean + delta * n / total
        self.var = (
            self.var * self.count + batch_var * n + delta**2 * self.count * n / total
        ) / total
        self.count = total

    def __call__(self, obs: np.ndarray) -> np.ndarray:
        """Preprocess ``obs`` (updating the statistics first when training)."""
        if len(self.magnitudes):
            obs = np.array(obs, dtype=np.float64)
            i, j = self.magnitudes[:, 0], self.magnitudes[:, 1]
            obs[..., i] = np.hypot(obs[..., i], obs[..., j])
        bounded = np.clip(obs, self.low, self.high)
        if self.training:
            self.update(bounded)
        scaled = (bounded - self.mean) / np.sqrt(self.var + self.epsilon)
        return np.clip(scaled, -self.clip, self.clip).astype(np.float32)

    def state_dict(self) -> dict[str, np.ndarray]:
        return {
            "mean": self.mean.copy(),
            "var": self.var.copy(),
            "count": np.float64(self.count),
            "low": self.low.copy(),
            "high": self.high.copy(),
            "clip": np.float64(self.clip),
            "magnitudes": self.magnitudes.copy(),
        }

    def load_state_dict(self, state: dict[str, np.ndarray | torch.Tensor]) -> None:
        arrays = {k: np.asarray(state[k], dtype=np.float64) for k in ("mean", "var", "low", "high")}
        for name, array in arrays.items():
            if array.shape != self.mean.shape:
                raise ValueError(
                    f"normaliser {name} of shape {array.shape}, expected {self.mean.shape}"
                )
        self.mean, self.var, self.low, self.high = (
            arrays[k] for k in ("mean", "var", "low", "high")
        )
        self.count, self.clip = float(state["count"]), float(state["clip"])
        if "magnitudes" in state:
            self.magnitudes = np.asarray(state["magnitudes"], dtype=np.int64).reshape(-1, 2)

    def state_tensors(self) -> dict[str, torch.Tensor]:
        """The state as torch tensors, for ``torch.save(..., weights_only=True)`` files."""
        return {k: torch.as_tensor(v) for k, v in self.state_dict().items()}

    @classmethod
    def from_tensors(cls, state: dict[str, torch.Tensor]) -> RunningNormalizer:
        normalizer = cls(tuple(state["mean"].shape))
        normalizer.load_state_dict(state)
        return normalizer


class ReturnScaler:
    """Divides each reward by the running standard deviation of the discounted return, as
    Gymnasium's ``NormalizeReward`` and SB3's ``VecNormalize(norm_reward=True)`` do, but on
    the reward the learner sees (the env's plus any training-only shaping), so the shaping keeps
    its weight against the env's reward. The critic's targets then stay near unit scale however
    much the returns grow as the policy improves (docs/agent.md, "A2C on every seed").

    The statistics travel with a checkpoint (:meth:`state_tensors`); each env's running return
    does not: a resumed run starts fresh episodes, whose returns start at 0.
    """

    def __init__(self, num_envs: int, gamma: float, epsilon: float = 1e-8) -> None:
        self.gamma, self.epsilon = gamma, epsilon
        self.returns = np.zeros(num_envs, dtype=np.float64)
        self.statistics = RunningNormalizer((1,))

    def __call__(self, rewards: np.ndarray, dones: np.ndarray) -> np.ndarray:
        """Scale one step's ``rewards`` (one per env); ``dones`` ends each env's return."""
        self.returns = self.returns * self.gamma + rewards
        self.statistics.update(self.returns[:, None])
        scaled = rewards / np.sqrt(self.statistics.var[0] + self.epsilon)
        self.returns[np.asarray(dones, dtype=bool)] = 0.0
        return scaled.astype(np.asarray(rewards).dtype)

    def state_tensors(self) -> dict[str, torch.Tensor]:
        return self.statistics.state_tensors()

    def load_state_dict(self, state: dict[str, np.ndarray | torch.Tensor]) -> None:
        self.statistics.load_state_dict(state)
