"""Learning agents for the Skybridge sims: A2C and PPO with Gaussian policies, the agent
service (train / fly / eval) and the policy files it writes."""

from agent.policy import GaussianPolicy, load_policy

__all__ = ["GaussianPolicy", "load_policy"]
