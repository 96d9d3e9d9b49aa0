"""A trained policy as a small file, and the object scripts fly with.

A policy file holds only what acting needs: the actor's weights, the frozen observation
normaliser and a few facts about how it was trained. It is a ``torch.save`` of plain tensors,
numbers and strings, loaded with ``weights_only=True`` (no pickled code runs on load)::

    from agent import load_policy
    policy = load_policy("agent/policies/c172.pt")
    action = policy.act(obs)                 # one observation -> one action
    actions = policy.act(batch_of_obs)       # (N, obs_dim) -> (N, act_dim)

A Gaussian policy (the C172's) acts with floats in its action bounds; a Bernoulli policy (the
drone's) with on/off bits, ints 0 or 1, one per switch.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import nn
from torch.distributions import Distribution

from agent import maddpg
from agent.governor import GovernedPolicy, GovernorConfig
from agent.networks import NetworkConfig, make_actor
from agent.normalization import RunningNormalizer
from agent.residual import ResidualConfig, ResidualPolicy
from agent.save_util import atomic_save, load_file

POLICY_FORMAT = "skybridge-gaussian-policy/1"
BERNOULLI_POLICY_FORMAT = "skybridge-bernoulli-policy/1"
# The file format of each actor distribution (NetworkConfig.distribution).
FORMATS = {"gaussian": POLICY_FORMAT, "bernoulli": BERNOULLI_POLICY_FORMAT}
# The shipped policies (make policy, make drone-policies): the autopilot and the drone's PPO.
SHIPPED_POLICIES = Path(__file__).parent / "policies"
SHIPPED_C172_POLICY = SHIPPED_POLICIES / "c172.pt"
SHIPPED_DRONE_POLICY = SHIPPED_POLICIES / "drone-ppo.pt"


class Policy:
    """An actor behind its frozen observation normaliser; ``act`` takes one observation or a
    batch. Subclasses choose the action from the actor's distribution."""

    batched = True

    def __init__(
        self,
        actor: nn.Module,
        normalizer: RunningNormalizer,
        low: np.ndarray,
        high: np.ndarray,
        metadata: dict[str, Any],
    ) -> None:
        self.actor, self.normalizer = actor.eval(), normalizer
        self.normalizer.training = False
        self.low, self.high = low.astype(np.float32), high.astype(np.float32)
        self.metadata = metadata
        self._generator = torch.Generator().manual_seed(int(metadata.get("seed", 0)))

    @property
    def name(self) -> str:
        return str(self.metadata.get("name", "policy"))

    def act(self, obs: np.ndarray, deterministic: bool = True) -> np.ndarray:
        obs = np.asarray(obs, dtype=np.float32)
        single = obs.ndim == 1
        batch = torch.from_numpy(self.normalizer(obs[None] if single else obs))
        with torch.no_grad():
            action = self._choose(self.actor(batch), deterministic)
        return action[0] if single else action

    def _choose(self, distribution: Distribution, deterministic: bool) -> np.ndarray:
        raise NotImplementedError


class GaussianPolicy(Policy):
    """A Gaussian actor's policy: the deterministic action is the Gaussian's mean. Actions are
    clipped to the action bounds, as the env would clip them."""

    def _choose(self, distribution: Distribution, deterministic: bool) -> np.ndarray:
        if deterministic:
            action = distribution.mean
        else:
            noise = torch.randn(distribution.mean.shape, generator=self._generator)
            action = distribution.mean + distribution.stddev * noise
        return np.clip(action.numpy(), self.low, self.high)


class BernoulliPolicy(Policy):
    """A Bernoulli actor behind its frozen normaliser: ``act`` returns one bit (int64 0 or 1)
    per switch; the deterministic action switches on where the probability passes 0.5."""

    def _choose(self, distribution: Distribution, deterministic: bool) -> np.ndarray:
        probs = distribution.probs
        if not deterministic:
            return (torch.rand(probs.shape, generator=self._generator) < probs).long().numpy()
        return (probs > 0.5).long().numpy()


def save_policy(
    path: str | Path,
    actor: nn.Module,
    network: NetworkConfig,
    normalizer: RunningNormalizer,
    low: np.ndarray,
    high: np.ndarray,
    metadata: dict[str, Any],
) -> Path:
    """Write a policy file atomically (a temporary file in the same folder, then a rename)."""
    state = {
        "format": FORMATS[network.distribution],
        "network": dataclasses.asdict(network),
        "obs_dim": int(normalizer.mean.shape[0]),
        "act_dim": int(low.shape[0]),
        "actor": actor.state_dict(),
        "normalizer": normalizer.state_tensors(),
        "low": torch.as_tensor(low),
        "high": torch.as_tensor(high),
        "metadata": metadata,
    }
    return atomic_save(state, path)


def _loader(policy_class: type[Policy]) -> Callable[[dict[str, Any]], Policy]:
    def load(state: dict[str, Any]) -> Policy:
        network = NetworkConfig(**{**state["network"], "hidden": tuple(state["network"]["hidden"])})
        # The actor's initialisation draws from torch's global generator: loading a policy
        # inside a training process (a criterion check) must not change what training draws.
        with torch.random.fork_rng(devices=[]):
            actor = make_actor(state["obs_dim"], state["act_dim"], network)
        actor.load_state_dict(state["actor"])
        if not all(torch.isfinite(p).all() for p in actor.parameters()):
            raise ValueError("the policy's weights are not all finite (a diverged training?)")
        normalizer = RunningNormalizer.from_tensors(state["normalizer"])
        return policy_class(
            actor, normalizer, state["low"].numpy(), state["high"].numpy(), state["metadata"]
        )

    return load


def _load_gaussian(state: dict[str, Any]) -> Policy:
    """A Gaussian policy, flying behind the governor or on the PID it was trained with if its
    file names one."""
    policy = _loader(GaussianPolicy)(state)
    for key, wrapper, config in (
        ("governor", GovernedPolicy, GovernorConfig),
        ("residual", ResidualPolicy, ResidualConfig),
    ):
        settings = state["metadata"].get(key)
        if settings is None:
            continue
        try:
            return wrapper(policy, config(**settings))
        except TypeError as exc:  # a setting this version does not know
            raise ValueError(f"the policy's {key} settings {settings} are invalid: {exc}") from None
    return policy


# Each kind of policy file, by its format string: how to build the object that acts from the
# loaded state. A new kind of policy adds its format here.
POLICY_LOADERS: dict[str, Callable[[dict[str, Any]], Any]] = {
    POLICY_FORMAT: _load_gaussian,
    BERNOULLI_POLICY_FORMAT: _loader(BernoulliPolicy),
    maddpg.POLICY_FORMAT: maddpg.load_maddpg,
}


def load_policy(path: str | Path) -> Any:
    """Load any Skybridge policy file (written by ``skybridge agent train --export`` or a
    trainer's ``save_policy``); the result has ``act(obs, deterministic=True)``."""
    state = load_file(path, tuple(POLICY_LOADERS))
    return POLICY_LOADERS[state["format"]](state)
