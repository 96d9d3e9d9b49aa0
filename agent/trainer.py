"""Training the on-policy algorithms on any vector env, with checkpoints that resume exactly.

Every algorithm is the A2C or the PPO update rule with its own defaults (:data:`ALGORITHMS`):
``reinforce`` is REINFORCE with a learned baseline (A2C's single gradient step on complete
episodes' Monte-Carlo returns, ``gae_lambda = 1``); ``ac`` the one-step actor-critic (the TD
error as advantage: ``gae_lambda = 0``, one step per update); ``gae`` actor-critic with
GAE(0.98); ``a2c`` and ``ppo`` as documented in their modules.

:class:`Trainer` owns the networks, the observation normaliser, the update rule and the
counters; :meth:`Trainer.train` alternates rollouts and updates until a step budget is spent
or ``should_stop`` says so. A checkpoint holds everything that decides what training does next
(networks, optimiser moments, normaliser statistics, counters, random-generator states and the
history of figures), written atomically, so a resumed run continues with the same state and
step count. The envs themselves cannot be captured (JSBSim's state is not serialisable, and a
bridged aircraft belongs to its bridge), so a resumed run starts fresh episodes, reset with a
seed derived from the run's seed and update count: resuming twice from one checkpoint gives
bit-identical results.
"""

from __future__ import annotations

import dataclasses
import json
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
import torch
from torch import nn
from torch.distributions import Normal
from torch.optim.swa_utils import AveragedModel, get_ema_multi_avg_fn

from agent.a2c import A2C, A2CConfig
from agent.networks import ActorCritic, NetworkConfig
from agent.normalization import ReturnScaler, RunningNormalizer
from agent.onpolicy import OnPolicyConfig, RolloutCollector, Shaping
from agent.policy import save_policy
from agent.ppo import PPO, PPOConfig
from agent.save_util import atomic_save, load_file

CHECKPOINT_FORMAT = "skybridge-checkpoint/1"
# Each algorithm: its config class (which picks the update rule) and its defaults.
ALGORITHMS: dict[str, tuple[type[OnPolicyConfig], dict[str, Any]]] = {
    "a2c": (A2CConfig, {}),
    "ppo": (PPOConfig, {}),
    "reinforce": (A2CConfig, {"gae_lambda": 1.0, "complete_episodes": True, "n_steps": 512}),
    "ac": (A2CConfig, {"gae_lambda": 0.0, "n_steps": 1}),
    "gae": (A2CConfig, {"gae_lambda": 0.98}),
}


def load_checkpoint(path: str | Path) -> dict[str, Any]:
    """A checkpoint file's state; ``ValueError`` for a missing file or anything else."""
    return load_file(path, CHECKPOINT_FORMAT)


def make_config(algo: str, **overrides: Any) -> OnPolicyConfig:
    """The default config of ``algo`` (one of :data:`ALGORITHMS`) with ``overrides``."""
    if algo not in ALGORITHMS:
        raise ValueError(f"unknown algorithm {algo!r}; expected one of {sorted(ALGORITHMS)}")
    config_class, defaults = ALGORITHMS[algo]
    overrides = {**defaults, **overrides}
    network = overrides.pop("network", None)
    if isinstance(network, dict):
        network = NetworkConfig(**{**network, "hidden": tuple(network.get("hidden", (64, 64)))})
    fields = {f.name for f in dataclasses.fields(config_class)}
    unknown = sorted(set(overrides) - fields)
    if unknown:
        raise ValueError(f"unknown {algo} settings {unknown}; expected some of {sorted(fields)}")
    if network is not None:
        overrides["network"] = network
    return config_class(**overrides)


def merge_settings(base: dict[str, Any], overrides: dict[str, Any]) -> dict[str, Any]:
    """``base`` with ``overrides`` on top, nested settings merged key by key: an override of
    ``network={"hidden": [32, 32]}`` keeps the base's other network settings."""
    merged = dict(base)
    for key, value in overrides.items():
        if isinstance(value, dict) and isinstance(merged.get(key), dict):
            value = merge_settings(merged[key], value)
        merged[key] = value
    return merged


def parse_overrides(pairs: list[str], flag: str = "--set") -> dict[str, Any]:
    """``["learning_rate=1e-3", "network={\\"hidden\\": [32, 32]}"]`` -> a dict of settings;
    errors name the command line's ``flag``."""
    overrides: dict[str, Any] = {}
    for pair in pairs:
        key, sep, text = pair.partition("=")
        if not sep or not key:
            raise ValueError(f"{flag} takes KEY=JSON, got {pair!r}")
        try:
            overrides[key] = json.loads(text)
        except json.JSONDecodeError as exc:
            raise ValueError(f"{flag} {key}: {text!r} is not JSON ({exc})") from None
    return overrides


class Trainer:
    """Trains ``algo`` with ``config`` on ``envs`` (a next-step-autoreset vector env).

    ``observation_bounds`` (one ``(low, high)`` per observation) clip the policy's inputs before
    normalisation and ``magnitudes`` turn input pairs into their vector length; see
    :class:`agent.normalization.RunningNormalizer`. ``shaping`` adds a
    training-only reward term (:data:`agent.onpolicy.Shaping`).
    """

    def __init__(
        self,
        envs: gym.vector.VectorEnv,
        algo: str,
        config: OnPolicyConfig,
        seed: int = 0,
        observation_bounds: Sequence[tuple[float, float]] | None = None,
        shaping: Shaping | None = None,
        magnitudes: Sequence[tuple[int, int]] = (),
    ) -> None:
        if envs.num_envs != config.num_envs:
            raise ValueError(
                f"config wants {config.num_envs} envs, the vector env has {envs.num_envs}"
            )
        self.envs, self.algo, self.config, self.seed = envs, algo, config, seed
        obs_dim = envs.single_observation_space.shape[0]
        act_dim = envs.single_action_space.shape[0]
        torch.manual_seed(seed)
        self.model = ActorCritic(obs_dim, act_dim, config.network)
        self.normalizer = RunningNormalizer((obs_dim,), observation_bounds, magnitudes=magnitudes)
        self.return_scaler = (
            ReturnScaler(config.num_envs, config.gamma) if config.scale_returns else None
        )
        # The delivered policy's weights (OnPolicyConfig.actor_ema_decay); a copy draws nothing.
        self.averaged_actor = (
            AveragedModel(
                self.model.actor, multi_avg_fn=get_ema_multi_avg_fn(config.actor_ema_decay)
            )
            if config.actor_ema_decay > 0.0
            else None
        )
        self.generator = torch.Generator().manual_seed(seed)
        self.algorithm = (
            PPO(self.model, config, self.generator)
            if isinstance(config, PPOConfig)
            else A2C(self.model, config)
        )
        self.global_step = 0
        self.updates = 0
        self.criterion_step: int | None = None  # when an evaluation first met the criterion
        self.history: list[dict[str, Any]] = []
        self.shaping = shaping
        self._collector: RolloutCollector | None = None

    def train(
        self,
        total_steps: int,
        on_update: Callable[[dict[str, Any]], None] | None = None,
        should_stop: Callable[[], bool] = lambda: False,
        on_step: Callable[[], None] | None = None,
    ) -> None:
        """Run updates until ``global_step >= total_steps`` or ``should_stop()`` (checked
        after every update, so training stops at a consistent point)."""
        if self._collector is None:
            self._collector = RolloutCollector(
                self.envs,
                self.model,
                self.normalizer,
                self.config,
                seed=self.seed + 1_000_003 * self.updates,
                shaping=self.shaping,
                return_scaler=self.return_scaler,
            )
        while self.global_step < total_steps and not should_stop():
            started = time.perf_counter()
            learning_rate = self.learning_rate(total_steps)
            for group in self.algorithm.optimizer.param_groups:
                group["lr"] = learning_rate
            rollout, stats = self._collector.collect(on_step)
            losses = self.algorithm.update(rollout)
            if self.averaged_actor is not None:
                self.averaged_actor.update_parameters(self.model.actor)
            self.global_step += self.config.batch_size
            self.updates += 1
            record = {
                "update": self.updates,
                "global_step": self.global_step,
                "steps_per_s": self.config.batch_size / (time.perf_counter() - started),
                **stats.summary(),
                "learning_rate": learning_rate,
                "action_std": self.action_std(rollout.obs[rollout.valid]),
                "losses": losses,
            }
            self.history.append(record)
            if on_update is not None:
                on_update(record)

    def action_std(self, obs: torch.Tensor) -> float | None:
        """The Gaussian actor's standard deviation at ``obs``, averaged over states and actions
        (None for an actor of another distribution)."""
        with torch.no_grad():
            distribution = self.model.actor(obs)
        return float(distribution.stddev.mean()) if isinstance(distribution, Normal) else None

    def learning_rate(self, total_steps: int) -> float:
        """The next update's rate: annealed to 0 at ``total_steps`` with ``anneal_lr``, and
        times ``criterion_lr_factor`` once the criterion has been met."""
        rate = self.config.learning_rate
        if self.config.anneal_lr:
            rate *= 1.0 - self.global_step / total_steps
        if self.criterion_step is not None:
            rate *= self.config.criterion_lr_factor
        return rate

    def criterion_met(self) -> None:
        """Say that an evaluation of the delivered policy met the seed task's criterion
        (:func:`agent.best_policy.meets_criterion`): the first call applies
        ``criterion_lr_factor`` from the next update on; later calls change nothing."""
        if self.criterion_step is None:
            self.criterion_step = self.global_step

    # -- checkpoints and policies ---------------------------------------------------------------

    def state_dict(self) -> dict[str, Any]:
        return {
            "format": CHECKPOINT_FORMAT,
            "algo": self.algo,
            "config": dataclasses.asdict(self.config),
            "seed": self.seed,
            "global_step": self.global_step,
            "updates": self.updates,
            "criterion_step": self.criterion_step,
            "model": self.model.state_dict(),
            "averaged_actor": None
            if self.averaged_actor is None
            else self.averaged_actor.state_dict(),
            "optimizer": self.algorithm.optimizer.state_dict(),
            "normalizer": self.normalizer.state_tensors(),
            "return_scaler": None
            if self.return_scaler is None
            else self.return_scaler.state_tensors(),
            "torch_rng": torch.get_rng_state(),
            "shuffle_rng": self.generator.get_state(),
            "history": self.history,
        }

    def save_checkpoint(self, path: str | Path) -> Path:
        """Write the whole training state to ``path`` atomically."""
        return atomic_save(self.state_dict(), path)

    @classmethod
    def from_checkpoint(
        cls, path: str | Path, envs: gym.vector.VectorEnv, shaping: Shaping | None = None
    ) -> Trainer:
        """Rebuild a trainer from :meth:`save_checkpoint`'s file, to train on ``envs``."""
        return cls.from_state(load_checkpoint(path), envs, shaping)

    @classmethod
    def from_state(
        cls, state: dict[str, Any], envs: gym.vector.VectorEnv, shaping: Shaping | None = None
    ) -> Trainer:
        """Rebuild a trainer from a loaded checkpoint (:func:`load_checkpoint`)."""
        config = make_config(state["algo"], **state["config"])
        trainer = cls(envs, state["algo"], config, state["seed"], shaping=shaping)
        trainer.model.load_state_dict(state["model"])
        if trainer.averaged_actor is not None:
            trainer.averaged_actor.load_state_dict(state["averaged_actor"])
        trainer.algorithm.optimizer.load_state_dict(state["optimizer"])
        trainer.normalizer.load_state_dict(state["normalizer"])
        if trainer.return_scaler is not None:
            trainer.return_scaler.load_state_dict(state["return_scaler"])
        torch.set_rng_state(state["torch_rng"])
        trainer.generator.set_state(state["shuffle_rng"])
        trainer.global_step, trainer.updates = state["global_step"], state["updates"]
        trainer.criterion_step = state.get("criterion_step")  # absent from older checkpoints
        trainer.history = list(state["history"])
        return trainer

    @property
    def policy_actor(self) -> nn.Module:
        """The actor a policy file gets: the averaged one where the config keeps an average."""
        return self.model.actor if self.averaged_actor is None else self.averaged_actor.module

    def save_policy(self, path: str | Path, **metadata: Any) -> Path:
        """Write :attr:`policy_actor` and the normaliser as a policy file (see
        :mod:`agent.policy`)."""
        space = self.envs.single_action_space
        # A Box's bounds; on/off actions (MultiBinary) lie in [0, 1].
        low = np.asarray(getattr(space, "low", np.zeros(space.shape)))
        high = np.asarray(getattr(space, "high", np.ones(space.shape)))
        return save_policy(
            path,
            self.policy_actor,
            self.config.network,
            self.normalizer,
            low,
            high,
            {"algo": self.algo, "seed": self.seed, "global_step": self.global_step, **metadata},
        )
