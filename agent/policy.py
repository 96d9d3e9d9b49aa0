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
import os
import tempfile
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import nn
from torch.distributions import Distribution

from agent.governor import GovernedPolicy, GovernorConfig
from agent.networks import NetworkConfig, make_actor
from agent.normalization import RunningNormalizer
from agent.residual import ResidualConfig, ResidualPolicy

POLICY_FORMAT = "skybridge-gaussian-policy/1"
BERNOULLI_POLICY_FORMAT = "skybridge-bernoulli-policy/1"
# The file format of each actor distribution (NetworkConfig.distribution).
FORMATS = {"gaussian": POLICY_FORMAT, "bernoulli": BERNOULLI_POLICY_FORMAT}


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


def atomic_save(state: dict[str, Any], path: str | Path) -> Path:
    """``torch.save`` to ``path`` so that a crash leaves either the old file or the new one."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", dir=path.parent)
    try:
        with os.fdopen(fd, "wb") as file:
            torch.save(state, file)
            file.flush()
            os.fsync(file.fileno())
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
    return path


def load_file(path: str | Path, expected_format: str | tuple[str, ...]) -> dict[str, Any]:
    """Load a Skybridge torch file of ``expected_format`` (one or several) safely; raise
    ``ValueError`` for anything else."""
    path = Path(path)
    if not path.is_file():
        raise ValueError(f"{path}: no such file")
    try:
        state = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as exc:
        raise ValueError(f"{path}: not a readable Skybridge file ({exc})") from None
    formats = (expected_format,) if isinstance(expected_format, str) else expected_format
    if not isinstance(state, dict) or state.get("format") not in formats:
        found = state.get("format") if isinstance(state, dict) else type(state).__name__
        raise ValueError(f"{path}: expected a {' or '.join(formats)} file, found {found!r}")
    return state


def _loader(policy_class: type[Policy]) -> Callable[[dict[str, Any]], Policy]:
    def load(state: dict[str, Any]) -> Policy:
        network = NetworkConfig(**{**state["network"], "hidden": tuple(state["network"]["hidden"])})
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


def _load_maddpg(state: dict[str, Any]) -> Any:
    from agent.maddpg import load_maddpg  # agent.maddpg imports this module

    return load_maddpg(state)


# Each kind of policy file, by its format string: how to build the object that acts from the
# loaded state. A new kind of policy adds its format here.
POLICY_LOADERS: dict[str, Callable[[dict[str, Any]], Any]] = {
    POLICY_FORMAT: _load_gaussian,
    BERNOULLI_POLICY_FORMAT: _loader(BernoulliPolicy),
    "skybridge-maddpg-policy/1": _load_maddpg,  # agent.maddpg.POLICY_FORMAT
}


def load_policy(path: str | Path) -> Any:
    """Load any Skybridge policy file (written by ``skybridge agent train --export`` or a
    trainer's ``save_policy``); the result has ``act(obs, deterministic=True)``."""
    state = load_file(path, tuple(POLICY_LOADERS))
    return POLICY_LOADERS[state["format"]](state)
