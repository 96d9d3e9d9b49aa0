"""Advantage actor-critic (A2C), with a diagonal Gaussian or a Bernoulli policy.

One update per rollout of ``num_envs x n_steps`` transitions (collected by
:class:`agent.onpolicy.RolloutCollector`, which also computes the GAE(lambda) advantages and
the detached value targets), one gradient step on::

    loss = -mean(A * log pi(a|s)) + vf_coef * mean((V(s) - R)^2) - ent_coef * mean(H[pi(.|s)])
           + the CAPS smoothness terms (see OnPolicyConfig)

with the global gradient norm clipped to ``max_grad_norm``. ``gae_lambda = 1`` gives the
n-step returns of the original A2C; the default 0.95 trades a little bias for much less
variance. Adam with eps 1e-5 replaces SB3's RMSprop: on this task it is no slower and far less
sensitive to the learning rate.

The same update is REINFORCE with a learned baseline (``gae_lambda = 1`` on complete episodes),
the one-step actor-critic (``gae_lambda = 0``: the advantage is the TD error
``r + gamma V(s') - V(s)``) and actor-critic with GAE; see agent.trainer.ALGORITHMS.

Why seed 000's GAE critic values exploded to thousands, and what prevents it here. A critic
regressed on bootstrapped targets diverges when its targets feed back on themselves faster than
they shrink: (1) a target that is not detached moves with every step on it (the seed's "moving
target"); (2) a GAE sum that runs on across episode boundaries, or bootstraps from the next
episode's reset observation, mixes unrelated returns into each target; (3) treating the time
limit as termination with a -500 penalty makes the same state worth 0 or -500 by the clock;
(4) unbounded rewards (the seed's +800 + 100 * fuel landing, -500 timeouts) make the squared
error's gradient huge, so a few steps overshoot and every later target inherits the overshoot.
Here: targets and advantages are computed under ``no_grad`` from stored values; GAE is cut at
every episode end and bootstraps only truncated episodes, from their real final observation
(agent.onpolicy); the drone's reward is bounded (sim.drone); the gradient norm is clipped and
the advantages normalised.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch.nn.utils import clip_grad_norm_, clip_grads_with_norm_, get_total_norm

from agent.networks import ActorCritic
from agent.onpolicy import OnPolicyConfig, Rollout, smoothness_penalty


@dataclass(frozen=True)
class A2CConfig(OnPolicyConfig):
    """A2C's settings; the shared ones are documented on :class:`OnPolicyConfig`.

    ``clip_each_network`` clips the actor's and the critic's gradients to ``max_grad_norm``
    each instead of together: with one joint clip the critic's gradient, which grows with the
    returns, sets the norm and cuts the actor's step (docs/agent.md, "A2C on every seed")."""

    normalize_advantage: bool = True
    clip_each_network: bool = False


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
        # Each network's norm before any clip: docs/agent.md's diagnosis ("A2C on every seed").
        actor, critic = list(self.model.actor.parameters()), list(self.model.critic.parameters())
        actor_norm = get_total_norm([p.grad for p in actor])
        critic_norm = get_total_norm([p.grad for p in critic])
        if config.clip_each_network:
            clip_grads_with_norm_(actor, config.max_grad_norm, actor_norm)
            clip_grads_with_norm_(critic, config.max_grad_norm, critic_norm)
            grad_norm = torch.hypot(actor_norm, critic_norm)
        else:
            grad_norm = clip_grad_norm_(self.model.parameters(), config.max_grad_norm)
        self.optimizer.step()
        return {
            "policy_loss": policy_loss.item(),
            "value_loss": value_loss.item(),
            "entropy": entropy_mean.item(),
            "smoothness": smoothness.item(),
            "grad_norm": grad_norm.item(),
            "actor_grad_norm": actor_norm.item(),
            "critic_grad_norm": critic_norm.item(),
        }
