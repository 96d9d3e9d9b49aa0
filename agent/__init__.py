"""Learning agents for the Skybridge sims: A2C and PPO (and, for the drone, REINFORCE and the
one-step actor-critic) with Gaussian or Bernoulli policies, the agent service
(train / fly / eval) and the policy files it writes."""

from agent.policy import BernoulliPolicy, GaussianPolicy, load_policy

__all__ = ["BernoulliPolicy", "GaussianPolicy", "load_policy"]
