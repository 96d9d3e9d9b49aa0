"""Advantage actor-critic (A2C) with a diagonal Gaussian policy.

One update per rollout of ``num_envs x n_steps`` transitions (collected by
:class:`agent.onpolicy.RolloutCollector`, which also computes the GAE(lambda) advantages and
the detached value targets), one gradient step on::

    loss = -mean(A * log pi(a|s)) + vf_coef * mean((V(s) - R)^2) - ent_coef * mean(H[pi(.|s)])
           + the CAPS smoothness terms (see OnPolicyConfig)

with the global gradient norm clipped to ``max_grad_norm``. ``gae_lambda = 1`` gives the
n-step returns of the original A2C; the default 0.95 trades a little bias for much less
variance. Adam with eps 1e-5 replaces SB3's RMSprop: on this task it is no slower and far less
sensitive to the learning rate.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch

from agent.networks import ActorCritic
from agent.onpolicy import OnPolicyConfig, Rollout, smoothness_penalty


@dataclass(frozen=True)
class A2CConfig(OnPolicyConfig):
    """A2C's settings; the shared ones are documented on :class:`OnPolicyConfig`."""

    normalize_advantage: bool = True


class A2C:
    """The A2C update rule for ``model``."""

    def __init__(self, model: ActorCritic, config: A2CConfig) -> None:
        self.model, self.config = model, config
        self.optimizer = torch.optim.Adam(model.parameters(), lr=config.learning_rate, eps=1e-5)

    def update(self, rollout: Rollout) -> dict[str, float]:
        config, batch = self.config, rollout.flat()
        advantages = batch["advantages"]
        if config.normalize_advantage and advantages.numel() > 1:
            advantages = (advantages - advantages.mean()) / (advantages.std() + 1e-8)
        log_prob, entropy, values = self.model.evaluate(batch["obs"], batch["actions"])
        policy_loss = -(advantages * log_prob).mean()
        value_loss = (values - batch["returns"]).pow(2).mean()
        entropy_mean = entropy.mean()
        smoothness = smoothness_penalty(self.model, batch["obs"], batch["next_obs"], config)
        loss = (
            policy_loss + config.vf_coef * value_loss - config.ent_coef * entropy_mean + smoothness
        )
        self.optimizer.zero_grad()
        loss.backward()
        grad_norm = torch.nn.utils.clip_grad_norm_(self.model.parameters(), config.max_grad_norm)
        self.optimizer.step()
        return {
            "policy_loss": policy_loss.item(),
            "value_loss": value_loss.item(),
            "entropy": entropy_mean.item(),
            "smoothness": smoothness.item(),
            "grad_norm": grad_norm.item(),
        }
