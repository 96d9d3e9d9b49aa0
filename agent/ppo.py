"""Proximal policy optimisation (PPO, clipped objective) with a diagonal Gaussian policy.

Each rollout of ``num_envs x n_steps`` transitions (collected by
:class:`agent.onpolicy.RolloutCollector`, with GAE(lambda) advantages and detached value
targets) is reused for ``epochs`` passes over shuffled minibatches. Per minibatch::

    ratio = pi(a|s) / pi_old(a|s),  A normalised over the minibatch
    policy_loss = -mean(min(ratio * A, clip(ratio, 1 - eps, 1 + eps) * A))
    loss = policy_loss + vf_coef * mean((V(s) - R)^2) - ent_coef * mean(H) + CAPS smoothness

with the global gradient norm clipped. The value loss is not clipped (Engstrom et al. and
Andrychowicz et al. found no gain from clipping it). With ``target_kl`` set, the epochs stop
early once the approximate KL ``mean((ratio - 1) - log ratio)`` passes ``1.5 * target_kl``.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch

from agent.networks import ActorCritic
from agent.onpolicy import OnPolicyConfig, Rollout, smoothness_penalty


@dataclass(frozen=True)
class PPOConfig(OnPolicyConfig):
    """PPO's settings; the shared ones are documented on :class:`OnPolicyConfig`."""

    n_steps: int = 64
    learning_rate: float = 3e-4
    epochs: int = 10
    minibatch_size: int = 256
    clip_coef: float = 0.2
    target_kl: float | None = None

    def __post_init__(self) -> None:
        super().__post_init__()
        if self.epochs < 1 or self.minibatch_size < 1 or not 0.0 < self.clip_coef < 1.0:
            raise ValueError("need epochs >= 1, minibatch_size >= 1 and 0 < clip_coef < 1")


class PPO:
    """The PPO update rule for ``model``; ``generator`` shuffles the minibatches."""

    def __init__(self, model: ActorCritic, config: PPOConfig, generator: torch.Generator) -> None:
        self.model, self.config, self.generator = model, config, generator
        self.optimizer = torch.optim.Adam(model.parameters(), lr=config.learning_rate, eps=1e-5)

    def update(self, rollout: Rollout) -> dict[str, float]:
        config, batch = self.config, rollout.flat()
        size = batch["obs"].shape[0]
        totals = dict.fromkeys(
            ("policy_loss", "value_loss", "entropy", "smoothness", "clip_fraction"), 0.0
        )
        minibatches, approx_kl = 0, 0.0
        for _ in range(config.epochs):
            order = torch.randperm(size, generator=self.generator)
            for start in range(0, size, config.minibatch_size):
                index = order[start : start + config.minibatch_size]
                log_prob, entropy, values = self.model.evaluate(
                    batch["obs"][index], batch["actions"][index]
                )
                log_ratio = log_prob - batch["log_probs"][index]
                ratio = log_ratio.exp()
                advantages = batch["advantages"][index]
                if advantages.numel() > 1:
                    advantages = (advantages - advantages.mean()) / (advantages.std() + 1e-8)
                clipped = ratio.clamp(1.0 - config.clip_coef, 1.0 + config.clip_coef)
                policy_loss = -torch.min(ratio * advantages, clipped * advantages).mean()
                value_loss = (values - batch["returns"][index]).pow(2).mean()
                entropy_mean = entropy.mean()
                smoothness = smoothness_penalty(
                    self.model, batch["obs"][index], batch["next_obs"][index], config
                )
                loss = (
                    policy_loss
                    + config.vf_coef * value_loss
                    - config.ent_coef * entropy_mean
                    + smoothness
                )
                self.optimizer.zero_grad()
                loss.backward()
                torch.nn.utils.clip_grad_norm_(self.model.parameters(), config.max_grad_norm)
                self.optimizer.step()
                with torch.no_grad():
                    approx_kl = ((ratio - 1.0) - log_ratio).mean().item()
                    clip_fraction = ((ratio - 1.0).abs() > config.clip_coef).float().mean()
                for name, value in (
                    ("policy_loss", policy_loss),
                    ("value_loss", value_loss),
                    ("entropy", entropy_mean),
                    ("smoothness", smoothness),
                    ("clip_fraction", clip_fraction),
                ):
                    totals[name] += value.item()
                minibatches += 1
            if config.target_kl is not None and approx_kl > 1.5 * config.target_kl:
                break
        return {**{k: v / minibatches for k, v in totals.items()}, "approx_kl": approx_kl}
