"""What A2C and PPO share: their common settings, rollout collection and GAE(lambda).

Collection runs any Gymnasium vector env with next-step autoreset: the local
``gymnasium.make_vec`` env and :class:`bridge.client.RemoteVectorEnv` alike. In that mode the
step that ends an episode returns the episode's real final observation, and the *next* step
ignores its action and returns the reset observation with reward 0. So:

* ``obs[t + 1]`` is always what step ``t`` returned, and the value of a truncated episode's final
  state, ``V(obs[t + 1])``, is already in the rollout: truncation bootstraps from it, and only
  termination cuts the return (``r + gamma * V(s') * (1 - terminated)``).
* The reset steps are not transitions of the policy: they are masked out of every loss
  (``Rollout.valid``).
* A step cut by a lost bridge (``info["bridge_restarted"]``, :class:`bridge.client.RemoteVectorEnv`
  with ``wait=True``) is not a transition either: no action reached a sim, so it is masked out
  like a reset step, and the episode is truncated at the last step the bridge answered (that
  step bootstraps from ``V`` of the observation it returned, as at a time limit). The cut
  episode is left out of the episode statistics; the next step is its reset step.
* With ``complete_episodes`` (REINFORCE), the steps of episodes still running when the rollout
  ends are masked out too, so with ``gae_lambda = 1`` every advantage is a Monte-Carlo return
  minus the baseline, bootstrapped only where the time limit truncated the episode.

Box actions are clipped to their bounds on the way to the env (the unclipped sample is what is
stored); other spaces (``MultiBinary``) get the sample cast to their dtype.

Targets and advantages are computed under ``torch.no_grad`` from stored values and are plain
data in the losses: the critic's target does not move with the critic's own gradient step
(the "moving target" bug of seed 000), and the policy gradient cannot flow into the critic.

With discount ``gamma`` at an agent rate of ``f`` Hz the return looks about
``1 / (1 - gamma)`` steps, ``1 / ((1 - gamma) f)`` seconds ahead: 10 s for 0.99 at 10 Hz, long
enough to see a climb through a 300 ft offset pay off, short enough to learn quickly.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import gymnasium as gym
import numpy as np
import torch

from agent.networks import ActorCritic, NetworkConfig
from agent.normalization import ReturnScaler, RunningNormalizer
from sim.tasks import is_finite_number

# How CAPS measures a change of the mean action, per action dimension (OnPolicyConfig).
SMOOTHNESS_NORMS: dict[str, Callable[[torch.Tensor], torch.Tensor]] = {
    "squared": torch.square,
    "l1": torch.abs,
}


@dataclass(frozen=True)
class OnPolicyConfig:
    """Settings A2C and PPO share. ``num_envs * n_steps`` transitions make one update.

    ``temporal_smoothness`` and ``spatial_smoothness`` weigh CAPS's action-smoothness
    regularisers (Mysore et al., 2021, "Regularizing action policies for smooth control"):
    the change of the mean action between consecutive observations, and between an
    observation and a copy perturbed by Gaussian noise of ``spatial_noise`` (in normalised
    units). They make the deterministic policy smooth without changing the env or its reward.
    ``smoothness_norm`` measures a change: ``"squared"``, the sum of its squares (a jump
    costs, the small steady moves of a policy holding its target hardly at all), or ``"l1"``,
    the sum of its absolute values, in proportion to every move (what an evaluation's mean
    ``|delta u|`` counts). ``scale_returns`` divides the learner's reward by the running
    standard deviation of its discounted return (:class:`agent.normalization.ReturnScaler`).
    ``actor_ema_decay`` > 0 makes the policy a run delivers (its policy files, and so every
    evaluation of it) an exponential moving average of the actor's weights, updated after
    every update with this decay (Polyak-Ruppert averaging); training itself is unchanged. At
    a constant learning rate the weights keep moving about the optimum, and the deterministic
    policy with them; their average moves far less (docs/agent.md, "A2C on every seed").
    ``criterion_lr_factor`` multiplies the learning rate from the first update after an
    evaluation of the delivered policy meets the seed task's criterion
    (:meth:`agent.trainer.Trainer.criterion_met`; called by ``skybridge agent train
    --eval-every`` and the benches' checks), as a step decay on a validation figure does: a
    learner that needs a large step to find the criterion then takes small ones that keep it.
    """

    num_envs: int = 16
    n_steps: int = 8
    gamma: float = 0.99
    gae_lambda: float = 0.95
    learning_rate: float = 7e-4
    anneal_lr: bool = False
    ent_coef: float = 0.0
    vf_coef: float = 0.5
    max_grad_norm: float = 0.5
    temporal_smoothness: float = 0.03
    spatial_smoothness: float = 0.03
    spatial_noise: float = 0.05
    smoothness_norm: str = "squared"
    complete_episodes: bool = False
    scale_returns: bool = False
    actor_ema_decay: float = 0.0
    criterion_lr_factor: float = 1.0
    network: NetworkConfig = field(default_factory=NetworkConfig)

    def __post_init__(self) -> None:
        if self.num_envs < 1 or self.n_steps < 1:
            raise ValueError("num_envs and n_steps must be >= 1")
        if not 0.0 < self.gamma < 1.0 or not 0.0 <= self.gae_lambda <= 1.0:
            raise ValueError("need 0 < gamma < 1 and 0 <= gae_lambda <= 1")
        for name in ("learning_rate", "max_grad_norm"):
            value = getattr(self, name)
            if not (is_finite_number(value) and value > 0.0):
                raise ValueError(f"{name} must be a finite number > 0, got {value!r}")
        weights = ("ent_coef", "vf_coef", "temporal_smoothness", "spatial_smoothness")
        for name in (*weights, "spatial_noise"):
            value = getattr(self, name)
            if not (is_finite_number(value) and value >= 0.0):
                raise ValueError(f"{name} must be a finite number >= 0, got {value!r}")
        if not (is_finite_number(self.actor_ema_decay) and 0.0 <= self.actor_ema_decay < 1.0):
            raise ValueError(f"actor_ema_decay must be in [0, 1), got {self.actor_ema_decay!r}")
        factor = self.criterion_lr_factor
        if not (is_finite_number(factor) and 0.0 < factor <= 1.0):
            raise ValueError(f"criterion_lr_factor must be in (0, 1], got {factor!r}")
        if self.smoothness_norm not in SMOOTHNESS_NORMS:
            raise ValueError(
                f"smoothness_norm must be one of {sorted(SMOOTHNESS_NORMS)}, "
                f"got {self.smoothness_norm!r}"
            )

    @property
    def batch_size(self) -> int:
        return self.num_envs * self.n_steps

    def horizon_s(self, agent_hz: float) -> float:
        """How far ahead the discounted return looks, in seconds: ``1 / ((1 - gamma) f)``."""
        return 1.0 / ((1.0 - self.gamma) * agent_hz)


@dataclass
class Rollout:
    """``n_steps`` x ``num_envs`` transitions, with the advantages and value targets."""

    obs: torch.Tensor  # normalised, (T, N, obs_dim)
    next_obs: torch.Tensor  # normalised observation each step returned, (T, N, obs_dim)
    actions: torch.Tensor  # the unclipped samples, (T, N, act_dim)
    log_probs: torch.Tensor  # (T, N)
    values: torch.Tensor  # (T, N)
    advantages: torch.Tensor  # (T, N)
    returns: torch.Tensor  # advantages + values: the critic's targets, (T, N)
    valid: torch.Tensor  # False on the reset steps of next-step autoreset, (T, N)

    def flat(self) -> dict[str, torch.Tensor]:
        """The valid transitions, flattened to one batch dimension."""
        mask = self.valid.reshape(-1)
        return {
            name: getattr(self, name).reshape(mask.shape[0], *getattr(self, name).shape[2:])[mask]
            for name in (
                "obs",
                "next_obs",
                "actions",
                "log_probs",
                "values",
                "advantages",
                "returns",
            )
        }


def smoothness_penalty(
    model: ActorCritic,
    obs: torch.Tensor,
    next_obs: torch.Tensor,
    config: OnPolicyConfig,
) -> torch.Tensor:
    """CAPS's temporal and spatial smoothness terms, weighted (0 when both weights are 0)."""
    penalty = torch.zeros(())
    if config.temporal_smoothness == 0.0 and config.spatial_smoothness == 0.0:
        return penalty
    size = SMOOTHNESS_NORMS[config.smoothness_norm]
    mean = model.actor(obs).mean
    if config.temporal_smoothness > 0.0:
        change = mean - model.actor(next_obs).mean
        penalty = penalty + config.temporal_smoothness * size(change).sum(-1).mean()
    if config.spatial_smoothness > 0.0:
        nearby = obs + config.spatial_noise * torch.randn_like(obs)
        change = mean - model.actor(nearby).mean
        penalty = penalty + config.spatial_smoothness * size(change).sum(-1).mean()
    return penalty


def gae(
    rewards: np.ndarray,
    values: np.ndarray,
    next_values: np.ndarray,
    terminated: np.ndarray,
    dones: np.ndarray,
    gamma: float,
    gae_lambda: float,
) -> np.ndarray:
    """GAE(lambda) advantages, shape (T, N).

    ``next_values[t]`` is ``V`` of the observation step ``t`` returned (its final observation
    when the episode ended there). ``terminated`` cuts the bootstrap; ``dones`` (terminated or
    truncated) cuts the sum across episodes.
    """
    advantages = np.zeros_like(rewards)
    running = np.zeros(rewards.shape[1], dtype=rewards.dtype)
    for t in reversed(range(rewards.shape[0])):
        delta = rewards[t] + gamma * next_values[t] * (1.0 - terminated[t]) - values[t]
        running = delta + gamma * gae_lambda * (1.0 - dones[t]) * running
        advantages[t] = running
    return advantages


@dataclass
class EpisodeStats:
    """Episodes finished during collection: return, length, fraction of steps in band and,
    from envs that report Gymnasium's ``is_success`` at the end of an episode, success."""

    returns: list[float] = field(default_factory=list)
    lengths: list[int] = field(default_factory=list)
    in_band: list[float] = field(default_factory=list)
    successes: list[bool] = field(default_factory=list)
    failures: int = 0

    def summary(self) -> dict[str, float | None]:
        def mean(values: list[float]) -> float | None:
            return float(np.mean(values)) if values else None

        in_band = mean(self.in_band)
        return {
            "episodes": len(self.returns),
            "mean_return": mean(self.returns),
            "mean_length": mean([float(n) for n in self.lengths]),
            "in_band_pct": None if in_band is None else 100.0 * in_band,
            "failures": self.failures,
            "success_pct": 100.0 * mean(self.successes) if self.successes else None,
        }


def info_flags(infos: dict[str, Any], key: str, n: int) -> np.ndarray:
    """A boolean per env from a vector env's info dict (False where the key is absent)."""
    if key not in infos:
        return np.zeros(n, dtype=bool)
    return np.asarray(infos[key], dtype=bool) & np.asarray(infos.get(f"_{key}", True), bool)


def env_actions(space: gym.Space) -> Callable[[np.ndarray], np.ndarray]:
    """How sampled actions go to an env with action space ``space``: clipped to a ``Box``,
    cast to the dtype of anything else (a ``MultiBinary``'s 0/1 samples)."""
    if isinstance(space, gym.spaces.Box):
        return lambda actions: np.clip(actions, space.low, space.high)
    return lambda actions: actions.astype(space.dtype)


# (previous raw obs, raw obs, infos) -> a reward added to each env's: see agent.agent_sims.
Shaping = Callable[[np.ndarray, np.ndarray, dict[str, Any]], np.ndarray]


class RolloutCollector:
    """Steps ``envs`` with the current policy and returns :class:`Rollout` objects.

    Holds the state that carries over between rollouts: the last observation, which envs are
    due a reset step, and each env's running episode statistics. ``shaping``, when given, adds
    a training-only reward term, and ``return_scaler`` then scales the sum; the episode
    statistics report the env's own return.
    """

    def __init__(
        self,
        envs: gym.vector.VectorEnv,
        model: ActorCritic,
        normalizer: RunningNormalizer,
        config: OnPolicyConfig,
        seed: int,
        shaping: Shaping | None = None,
        return_scaler: ReturnScaler | None = None,
    ) -> None:
        self.envs, self.model, self.normalizer, self.config = envs, model, normalizer, config
        self.shaping, self.return_scaler = shaping, return_scaler
        n = envs.num_envs
        self.obs, _ = envs.reset(seed=seed)
        self.resetting = np.zeros(n, dtype=bool)
        self._return = np.zeros(n)
        self._length = np.zeros(n, dtype=np.int64)
        self._in_band = np.zeros(n, dtype=np.int64)
        self.to_env = env_actions(envs.single_action_space)

    def collect(self, on_step: Callable[[], None] | None = None) -> tuple[Rollout, EpisodeStats]:
        config, n, t_max = self.config, self.envs.num_envs, self.config.n_steps
        obs_dim = self.envs.single_observation_space.shape[0]
        act_dim = self.envs.single_action_space.shape[0]
        obs_buf = np.zeros((t_max, n, obs_dim), dtype=np.float32)
        next_obs_buf = np.zeros((t_max, n, obs_dim), dtype=np.float32)
        act_buf = np.zeros((t_max, n, act_dim), dtype=np.float32)
        logp_buf, value_buf, reward_buf = (np.zeros((t_max, n), np.float32) for _ in range(3))
        next_value_buf = np.zeros((t_max, n), dtype=np.float32)
        terminated_buf, done_buf = np.zeros((t_max, n)), np.zeros((t_max, n))
        valid_buf = np.zeros((t_max, n), dtype=bool)
        stats = EpisodeStats()
        obs = self.normalizer(self.obs)
        for t in range(t_max):
            with torch.no_grad():
                obs_tensor = torch.from_numpy(obs)
                distribution = self.model.actor(obs_tensor)
                action = distribution.sample()
                logp_buf[t] = distribution.log_prob(action).sum(-1).numpy()
                value_buf[t] = self.model.critic(obs_tensor).numpy()
            obs_buf[t], act_buf[t] = obs, action.numpy()
            valid_buf[t] = ~self.resetting
            raw_obs, reward, terminated, truncated, infos = self.envs.step(self.to_env(act_buf[t]))
            done = terminated | truncated
            cut = info_flags(infos, "bridge_restarted", n)
            valid_buf[t] &= ~cut
            if t > 0:
                done_buf[t - 1] = np.maximum(done_buf[t - 1], cut)
            shaped = (
                reward if self.shaping is None else reward + self.shaping(self.obs, raw_obs, infos)
            )
            if self.return_scaler is not None:
                shaped = self.return_scaler(shaped, done)
            reward_buf[t], terminated_buf[t], done_buf[t] = shaped, terminated, done
            self._track(reward, done, terminated, infos, stats, cut)
            self.resetting = done
            self.obs = raw_obs
            obs = next_obs_buf[t] = self.normalizer(raw_obs)
            if t > 0:
                next_value_buf[t - 1] = value_buf[t]
            if on_step is not None:
                on_step()
        with torch.no_grad():
            next_value_buf[-1] = self.model.critic(torch.from_numpy(obs)).numpy()
        if config.complete_episodes:
            # True where an episode ends at or after step t within this rollout.
            ends_later = np.flip(np.logical_or.accumulate(np.flip(done_buf > 0, 0), 0), 0)
            valid_buf &= ends_later
        advantages = gae(
            reward_buf,
            value_buf,
            next_value_buf,
            terminated_buf,
            done_buf,
            config.gamma,
            config.gae_lambda,
        )
        rollout = Rollout(
            obs=torch.from_numpy(obs_buf),
            next_obs=torch.from_numpy(next_obs_buf),
            actions=torch.from_numpy(act_buf),
            log_probs=torch.from_numpy(logp_buf),
            values=torch.from_numpy(value_buf),
            advantages=torch.from_numpy(advantages),
            returns=torch.from_numpy(advantages + value_buf),
            valid=torch.from_numpy(valid_buf),
        )
        return rollout, stats

    def _track(
        self,
        reward: np.ndarray,
        done: np.ndarray,
        terminated: np.ndarray,
        infos: dict[str, Any],
        stats: EpisodeStats,
        cut: np.ndarray,
    ) -> None:
        n = len(done)
        in_band = info_flags(infos, "in_band", n)
        reports_success = "is_success" in infos
        success = info_flags(infos, "is_success", n)
        live = ~self.resetting & ~cut
        self._return += np.where(live, reward, 0.0)
        self._length += live
        self._in_band += live & in_band
        for i in np.flatnonzero(done & live):
            stats.returns.append(float(self._return[i]))
            stats.lengths.append(int(self._length[i]))
            stats.in_band.append(self._in_band[i] / max(1, self._length[i]))
            stats.failures += int(terminated[i])
            if reports_success:
                stats.successes.append(bool(success[i]))
        self._return[done] = 0.0
        self._length[done] = 0
        self._in_band[done] = 0
