"""The networks every on-policy agent here uses: an actor (a diagonal Gaussian for continuous
controls, or independent Bernoullis for on/off ones) and a value critic.

The actor follows seed 002's design (a mean head and a standard-deviation head), with one
independent Gaussian per action instead of one shared by all four: the standard deviation is
state-dependent, ``softplus(head(x)) + min_std``, so the policy can be sure in steady flight
and explore after a target change, or (``state_dependent_std=False``) one learned parameter per
action, ``softplus(p) + min_std``, which A2C's single unclipped step cannot shrink in one
region of the state space while the rest still explores (docs/agent.md, "A2C on every seed").
Sampled actions are *not* squashed: the env clips them to [-1, 1] and the unclipped sample is
what the log-probability is taken of (the 37 PPO details, continuous-action detail 5). Actor
and critic are separate Tanh MLPs, orthogonally initialised (hidden sqrt(2), mean head 0.01,
value head 1), as SB3 and CleanRL do.

The forward passes call ``torch.nn.functional`` on the layers' parameters instead of calling
the layers: on networks this small, ``nn.Module.__call__``'s per-call bookkeeping costs more
than the arithmetic. The distributions skip their argument checks too: the standard
deviation is positive by construction, and a policy file with weights that are not finite is
refused when it loads (:func:`agent.policy.load_policy`). The operations, and so every result
bit, are those of calling the layers.

The Bernoulli actor is seed 000's: one sigmoid head per switch (for the drone, one per
thruster), each sampled independently; its deterministic action switches on where the
probability passes 0.5.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
from torch import nn
from torch.distributions import Bernoulli, Distribution, Normal
from torch.nn import functional as F


@dataclass(frozen=True)
class NetworkConfig:
    """Sizes of the actor and critic MLPs, the actor's distribution (``"gaussian"`` or
    ``"bernoulli"``, see :data:`ACTORS`), the range of a Gaussian actor's standard deviation
    and whether it is a head on the trunk (``state_dependent_std``) or one learned parameter
    per action, as SB3's and CleanRL's ``log_std``."""

    hidden: tuple[int, ...] = (64, 64)
    init_std: float = 0.5
    min_std: float = 0.02
    distribution: str = "gaussian"
    state_dependent_std: bool = True

    def __post_init__(self) -> None:
        if not self.hidden or any(h < 1 for h in self.hidden):
            raise ValueError(f"hidden sizes must be positive, got {self.hidden}")
        if self.distribution not in ACTORS:
            raise ValueError(
                f"unknown distribution {self.distribution!r}; expected one of {sorted(ACTORS)}"
            )
        if not 0.0 < self.min_std < self.init_std:
            raise ValueError("need 0 < min_std < init_std")


def layer(n_in: int, n_out: int, gain: float) -> nn.Linear:
    linear = nn.Linear(n_in, n_out)
    nn.init.orthogonal_(linear.weight, gain)
    nn.init.zeros_(linear.bias)
    return linear


def linear(module: nn.Linear, x: torch.Tensor) -> torch.Tensor:
    """``module(x)`` without ``nn.Module.__call__``'s overhead."""
    return F.linear(x, module.weight, module.bias)


class TanhMLP(nn.Sequential):
    """Linear layers, each followed by a tanh (``Linear, Tanh, Linear, Tanh, ...``)."""

    def __init__(self, n_in: int, hidden: tuple[int, ...]) -> None:
        layers: list[nn.Module] = []
        for width in hidden:
            layers += [layer(n_in, width, math.sqrt(2.0)), nn.Tanh()]
            n_in = width
        super().__init__(*layers)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        for module in self:
            if isinstance(module, nn.Linear):  # its tanh follows: applied here
                x = torch.tanh(linear(module, x))
        return x


class GaussianActor(nn.Module):
    """``obs -> Normal(mean(obs), std(obs))``, one independent Gaussian per action."""

    def __init__(self, obs_dim: int, act_dim: int, config: NetworkConfig) -> None:
        super().__init__()
        self.trunk = TanhMLP(obs_dim, config.hidden)
        self.mean = layer(config.hidden[-1], act_dim, 0.01)
        self.min_std = config.min_std
        # softplus(raw std) + min_std = init_std at initialisation.
        initial = math.log(math.expm1(config.init_std - config.min_std))
        self.std: nn.Linear | None = None
        if config.state_dependent_std:
            self.std = layer(config.hidden[-1], act_dim, 0.01)
            nn.init.constant_(self.std.bias, initial)
        else:
            self.raw_std = nn.Parameter(torch.full((act_dim,), initial))

    def forward(self, obs: torch.Tensor) -> Normal:
        features = self.trunk.forward(obs)
        mean = linear(self.mean, features)
        raw_std = self.raw_std.expand_as(mean) if self.std is None else linear(self.std, features)
        return Normal(mean, F.softplus(raw_std) + self.min_std, validate_args=False)

    def act(self, obs: torch.Tensor, deterministic: bool) -> torch.Tensor:
        distribution = self(obs)
        return distribution.mean if deterministic else distribution.sample()


class BernoulliActor(nn.Module):
    """``obs -> Bernoulli(sigmoid(logits(obs)))``, one independent switch per action."""

    def __init__(self, obs_dim: int, act_dim: int, config: NetworkConfig) -> None:
        super().__init__()
        self.trunk = TanhMLP(obs_dim, config.hidden)
        self.logits = layer(config.hidden[-1], act_dim, 0.01)

    def forward(self, obs: torch.Tensor) -> Bernoulli:
        return Bernoulli(logits=linear(self.logits, self.trunk.forward(obs)), validate_args=False)

    def act(self, obs: torch.Tensor, deterministic: bool) -> torch.Tensor:
        distribution = self(obs)
        return (distribution.probs > 0.5).float() if deterministic else distribution.sample()


ACTORS: dict[str, type[GaussianActor | BernoulliActor]] = {
    "gaussian": GaussianActor,
    "bernoulli": BernoulliActor,
}


def make_actor(obs_dim: int, act_dim: int, config: NetworkConfig) -> nn.Module:
    """The actor ``config.distribution`` names."""
    return ACTORS[config.distribution](obs_dim, act_dim, config)


class Critic(nn.Module):
    """``obs -> V(obs)``."""

    def __init__(self, obs_dim: int, config: NetworkConfig) -> None:
        super().__init__()
        self.net = nn.Sequential(TanhMLP(obs_dim, config.hidden), layer(config.hidden[-1], 1, 1.0))

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        trunk, head = self.net
        return linear(head, trunk.forward(obs)).squeeze(-1)


class ActorCritic(nn.Module):
    """The actor and the critic, trained together by A2C and PPO."""

    def __init__(self, obs_dim: int, act_dim: int, config: NetworkConfig) -> None:
        super().__init__()
        self.actor = make_actor(obs_dim, act_dim, config)
        self.critic = Critic(obs_dim, config)

    def evaluate(
        self, obs: torch.Tensor, actions: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """Log-probabilities (summed over action dimensions), entropies and values."""
        distribution: Distribution = self.actor(obs)
        log_prob = distribution.log_prob(actions).sum(-1)
        return log_prob, distribution.entropy().sum(-1), self.critic(obs)
