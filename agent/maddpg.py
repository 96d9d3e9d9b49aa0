"""MADDPG (Lowe et al. 2017) in PyTorch, after openai/maddpg, trained on batched swarm worlds.

Read top to bottom: the networks, Gumbel-softmax, the replay buffer, one update, the training
loop, the policy file.

* Decentralised actors: agent i's actor maps its own observation to 5 action logits; the
  action is a Gumbel-softmax sample of them (soft, temperature 1, as openai/maddpg sends to
  the env; ``straight_through`` makes it a one-hot in the forward pass with the soft
  gradient).
* Centralised critics: agent i's critic sees every agent's observation and action.
  ``y = r_i + gamma * Q'_i(o', a'_1..N)``, each ``a'_j`` sampled from agent j's target actor.
  Episodes only end at the time limit, so the target always bootstraps (openai/maddpg stores
  MPE's ``done``, which is always False).
* Actor loss: ``-Q_i(o, a_1..a_i ~ pi_i..a_N) + 1e-3 * mean(logits^2)``, the other agents'
  actions from the buffer. Both losses are clipped at a gradient norm of 0.5 per agent; the
  target networks follow with Polyak tau = 0.01 after every update.
* One replay buffer holds the joint transition, so one index samples every agent's part of
  the same step (openai/maddpg draws one shared index across its per-agent buffers).

The agents' networks are stacked: agent i's weights are slice i of one ``(agents, in, out)``
tensor and a batched matrix product evaluates all agents at once. Adam is elementwise and the
losses are summed over agents, so this is exactly N separate networks and optimisers, at the
cost of one. Observations of different sizes are zero-padded to the largest.

Defaults are openai/maddpg's (lr 1e-2, gamma 0.95, batch 1024, 64 units, buffer 1e6, updates
from 1024 * 25 transitions on, tau 0.01) except two: ``update_every``, one update every 100
env steps in the original, is 25 here, so that 1 M env steps give 40 k updates (the seed's 10 M
steps gave the original 100 k); and 50 worlds collect side by side (``num_envs``) where the
original steps one env.
"""

from __future__ import annotations

import dataclasses
import itertools
import math
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import nn

from agent.save_util import atomic_save, load_file
from sim.swarm import SOFT_ACTION_DIM, SwarmConfig, SwarmWorlds, action_to_force, agent_names

POLICY_FORMAT = "skybridge-maddpg-policy/1"
CHECKPOINT_FORMAT = "skybridge-maddpg-checkpoint/1"
# Training episodes are seeded from here on, evaluation episodes below.
TRAIN_SEED_BASE = 1_000_000


@dataclass(frozen=True)
class MADDPGConfig:
    """MADDPG's settings (``--set KEY=VALUE`` on ``skybridge agent train``)."""

    num_envs: int = 50  # worlds stepped together
    learning_rate: float = 1e-2
    gamma: float = 0.95
    batch_size: int = 1024
    hidden: int = 64
    buffer_size: int = 1_000_000
    learning_starts: int = 1024 * 25
    update_every: int = 25  # env steps (over all worlds) per update
    tau: float = 0.01
    max_grad_norm: float = 0.5
    logit_regularizer: float = 1e-3
    straight_through: bool = False

    def __post_init__(self) -> None:
        for name in ("num_envs", "batch_size", "hidden", "buffer_size", "update_every"):
            if getattr(self, name) < 1:
                raise ValueError(f"{name} must be >= 1, got {getattr(self, name)}")
        if not 0 < self.tau <= 1 or not 0 <= self.gamma < 1 or not self.learning_rate > 0:
            raise ValueError("need 0 < tau <= 1, 0 <= gamma < 1 and learning_rate > 0")


def make_config(**overrides: Any) -> MADDPGConfig:
    fields = {field.name for field in dataclasses.fields(MADDPGConfig)}
    unknown = sorted(set(overrides) - fields)
    if unknown:
        raise ValueError(f"unknown MADDPG settings {unknown}; expected some of {sorted(fields)}")
    return MADDPGConfig(**overrides)


# --- networks --------------------------------------------------------------------------------


class StackedMLP(nn.Module):
    """One MLP per agent (two hidden ReLU layers, linear output), weights stacked on a leading
    agent axis: ``(agents, batch, inputs) -> (agents, batch, outputs)``. Glorot-uniform
    weights and zero biases, as TensorFlow's ``fully_connected`` that openai/maddpg used."""

    def __init__(self, agents: int, inputs: int, outputs: int, hidden: int) -> None:
        super().__init__()
        sizes = (inputs, hidden, hidden, outputs)
        self.sizes = sizes
        self.weights = nn.ParameterList()
        self.biases = nn.ParameterList()
        for fan_in, fan_out in itertools.pairwise(sizes):
            bound = math.sqrt(6.0 / (fan_in + fan_out))
            self.weights.append(
                nn.Parameter(torch.empty(agents, fan_in, fan_out).uniform_(-bound, bound))
            )
            self.biases.append(nn.Parameter(torch.zeros(agents, 1, fan_out)))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        last = len(self.weights) - 1
        for layer, (weight, bias) in enumerate(zip(self.weights, self.biases, strict=True)):
            x = torch.baddbmm(bias, x, weight)
            if layer < last:
                x = torch.relu(x)
        return x


def gumbel_softmax(
    logits: torch.Tensor, generator: torch.Generator | None = None, hard: bool = False
) -> torch.Tensor:
    """``softmax(logits - log(-log u))``, ``u ~ U(0, 1)``: a differentiable sample whose
    argmax is distributed as ``softmax(logits)``; ``hard`` returns the one-hot of the sample in
    the forward pass and the soft sample's gradient (straight-through)."""
    u = torch.rand(logits.shape, generator=generator).clamp(1e-10, 1 - 1e-7)
    soft = torch.softmax(logits - torch.log(-torch.log(u)), dim=-1)
    if not hard:
        return soft
    one_hot = nn.functional.one_hot(soft.argmax(-1), soft.shape[-1]).to(soft.dtype)
    return (one_hot - soft).detach() + soft


def pad_observations(observations: Sequence[np.ndarray], width: int) -> np.ndarray:
    """Per-agent ``(B, dim_i)`` arrays -> ``(agents, B, width)``, zero-padded."""
    padded = np.zeros((len(observations), len(observations[0]), width), dtype=np.float32)
    for i, obs in enumerate(observations):
        padded[i, :, : obs.shape[1]] = obs
    return padded


# --- replay buffer ---------------------------------------------------------------------------


class ReplayBuffer:
    """A ring of joint transitions: every agent's (padded) observation, action, reward and
    next observation of one step sit at one index, so one sampled index aligns all agents."""

    def __init__(self, capacity: int, agents: int, obs_width: int, seed: int) -> None:
        self.capacity, self.size, self.cursor = capacity, 0, 0
        self.obs = np.zeros((capacity, agents, obs_width), dtype=np.float32)
        self.next_obs = np.zeros_like(self.obs)
        self.actions = np.zeros((capacity, agents, SOFT_ACTION_DIM), dtype=np.float32)
        self.rewards = np.zeros((capacity, agents), dtype=np.float32)
        self.rng = np.random.default_rng(seed)

    def add(
        self, obs: np.ndarray, actions: np.ndarray, rewards: np.ndarray, next_obs: np.ndarray
    ) -> None:
        """Store a batch of transitions: ``obs`` / ``next_obs`` ``(B, agents, width)``,
        ``actions`` ``(B, agents, 5)``, ``rewards`` ``(B, agents)``."""
        index = (self.cursor + np.arange(len(obs))) % self.capacity
        self.obs[index], self.actions[index] = obs, actions
        self.rewards[index], self.next_obs[index] = rewards, next_obs
        self.cursor = (self.cursor + len(obs)) % self.capacity
        self.size = min(self.size + len(obs), self.capacity)

    def sample(self, batch_size: int) -> tuple[torch.Tensor, ...]:
        """``(obs, actions, rewards, next_obs)`` of ``batch_size`` transitions, batch first."""
        index = self.rng.integers(0, self.size, batch_size)
        return tuple(
            torch.from_numpy(array[index])
            for array in (self.obs, self.actions, self.rewards, self.next_obs)
        )


# --- the algorithm ---------------------------------------------------------------------------


def clip_per_agent(parameters: Sequence[nn.Parameter], max_norm: float) -> torch.Tensor:
    """Clip each agent's gradient (slice ``i`` of every stacked parameter) to ``max_norm``;
    return the agents' norms before clipping."""
    squares = sum(p.grad.pow(2).flatten(1).sum(1) for p in parameters)
    norms = squares.sqrt()
    scale = (max_norm / (norms + 1e-6)).clamp(max=1.0)
    for p in parameters:
        p.grad.mul_(scale.view(-1, *([1] * (p.grad.dim() - 1))))
    return norms


class MADDPG:
    """MADDPG on ``config.num_envs`` batched worlds of one swarm experiment, with the
    training interface of :class:`agent.trainer.Trainer` (``train``, ``save_checkpoint``,
    ``save_policy``, ``from_state``, ``history``)."""

    algo = "maddpg"

    def __init__(self, experiment: SwarmConfig, config: MADDPGConfig, seed: int = 0) -> None:
        self.experiment, self.config, self.seed = experiment, config, seed
        self.worlds = SwarmWorlds(experiment, config.num_envs)
        self.agents = agent_names(experiment)
        self.obs_dims = self.worlds.observation_dims
        n, width = len(self.agents), max(self.obs_dims)
        critic_inputs = sum(self.obs_dims) + n * SOFT_ACTION_DIM
        torch.manual_seed(seed)
        self.actor = StackedMLP(n, width, SOFT_ACTION_DIM, config.hidden)
        self.critic = StackedMLP(n, critic_inputs, 1, config.hidden)
        self.target_actor = StackedMLP(n, width, SOFT_ACTION_DIM, config.hidden)
        self.target_critic = StackedMLP(n, critic_inputs, 1, config.hidden)
        self.target_actor.load_state_dict(self.actor.state_dict())
        self.target_critic.load_state_dict(self.critic.state_dict())
        self.actor_optimizer = torch.optim.Adam(self.actor.parameters(), lr=config.learning_rate)
        self.critic_optimizer = torch.optim.Adam(self.critic.parameters(), lr=config.learning_rate)
        self.generator = torch.Generator().manual_seed(seed)
        self.buffer = ReplayBuffer(config.buffer_size, n, width, seed)
        # Which slot of the joint action each critic gets from its own actor.
        self.own_slot = torch.eye(n, dtype=torch.bool)[:, :, None, None]
        self.obs_mask = torch.from_numpy(
            np.array([[d < dim for d in range(width)] for dim in self.obs_dims])
        )
        self.global_step = 0
        self.episodes = 0
        self.updates = 0
        self.history: list[dict[str, Any]] = []

    # The critics' input: every agent's observation (unpadded) and action, the same for all.
    def _critic_input(self, obs: torch.Tensor, actions: torch.Tensor) -> torch.Tensor:
        """``obs`` ``(B, agents, width)``, ``actions`` ``(critics, B, agents, 5)`` ->
        ``(critics, B, inputs)``."""
        flat_obs = obs[:, self.obs_mask]  # (B, sum of dims)
        critics, batch = actions.shape[:2]
        flat_obs = flat_obs.expand(critics, batch, flat_obs.shape[-1])
        return torch.cat([flat_obs, actions.reshape(critics, batch, -1)], -1)

    def update(self) -> dict[str, np.ndarray]:
        """One critic and one actor step for every agent, then the Polyak target update; the
        losses, one per agent (``q_loss``: its critic's squared TD error, ``p_loss``: minus its
        critic's value of its policy)."""
        config, n = self.config, len(self.agents)
        obs, actions, rewards, next_obs = self.buffer.sample(config.batch_size)
        with torch.no_grad():
            next_logits = self.target_actor(next_obs.transpose(0, 1))
            next_actions = gumbel_softmax(next_logits, self.generator).transpose(0, 1)
            joint_next = next_actions.expand(n, *next_actions.shape)
            q_next = self.target_critic(self._critic_input(next_obs, joint_next))[..., 0]
            target = rewards.T + config.gamma * q_next
        joint = actions.expand(n, *actions.shape)
        q = self.critic(self._critic_input(obs, joint))[..., 0]
        critic_losses = (q - target).pow(2).mean(1)  # one per agent's critic
        critic_loss = critic_losses.sum()
        self.critic_optimizer.zero_grad()
        critic_loss.backward()
        clip_per_agent(list(self.critic.parameters()), config.max_grad_norm)
        self.critic_optimizer.step()

        logits = self.actor(obs.transpose(0, 1))  # (agents, B, 5)
        own = gumbel_softmax(logits, self.generator, hard=config.straight_through)
        # Critic i gets agent i's fresh action, the others' from the buffer.
        joint = torch.where(self.own_slot, own[None], actions.transpose(0, 1)[None])
        joint = joint.transpose(1, 2)  # (critics, B, agents, 5)
        q_policy = self.critic(self._critic_input(obs, joint))[..., 0]
        regularizer = logits.pow(2).mean((1, 2))
        actor_loss = (-q_policy.mean(1) + config.logit_regularizer * regularizer).sum()
        self.actor_optimizer.zero_grad()
        actor_loss.backward()
        clip_per_agent(list(self.actor.parameters()), config.max_grad_norm)
        self.actor_optimizer.step()

        with torch.no_grad():
            for net, target_net in (
                (self.actor, self.target_actor),
                (self.critic, self.target_critic),
            ):
                for p, tp in zip(net.parameters(), target_net.parameters(), strict=True):
                    tp.lerp_(p, config.tau)
        self.updates += 1
        return {
            "q_loss": critic_losses.detach().numpy(),
            "p_loss": -q_policy.mean(1).detach().numpy(),
        }

    def _act(self, observations: list[np.ndarray]) -> np.ndarray:
        """Exploration actions ``(agents, B, 5)`` for padded observations."""
        padded = torch.from_numpy(pad_observations(observations, self.buffer.obs.shape[-1]))
        with torch.no_grad():
            return gumbel_softmax(self.actor(padded), self.generator).numpy()

    def _seeds(self) -> list[int]:
        first = TRAIN_SEED_BASE + self.seed * 100_000_000 + self.episodes
        return list(range(first, first + self.config.num_envs))

    def train(
        self,
        total_steps: int,
        on_log: Callable[[dict[str, Any]], None] | None = None,
        should_stop: Callable[[], bool] = lambda: False,
    ) -> None:
        """Collect and learn until ``global_step`` (env steps summed over worlds) reaches
        ``total_steps`` or ``should_stop()``; ``on_log`` gets one record per round of episodes
        (every world finishes its episode at the same step)."""
        config, width = self.config, self.buffer.obs.shape[-1]
        observations = self.worlds.reset(self._seeds())
        returns = np.zeros((config.num_envs, len(self.agents)))  # per world and agent
        due, losses, started = 0, {}, time.perf_counter()
        round_start = self.global_step
        while self.global_step < total_steps and not should_stop():
            actions = self._act(observations)  # (agents, B, 5)
            forces = action_to_force(actions.transpose(1, 0, 2))
            next_observations, rewards, done = self.worlds.step(forces)
            self.buffer.add(
                pad_observations(observations, width).transpose(1, 0, 2),
                actions.transpose(1, 0, 2),
                rewards,
                pad_observations(next_observations, width).transpose(1, 0, 2),
            )
            returns += rewards
            self.global_step += config.num_envs
            observations = next_observations
            if self.buffer.size >= config.learning_starts:
                due += config.num_envs
                while due >= config.update_every:
                    due -= config.update_every
                    losses = self.update()
            if done:
                self.episodes += config.num_envs
                elapsed = time.perf_counter() - started
                # The keys of agent.trainer's records, so that the train command's bar,
                # metrics and curves serve both; "update" counts rounds of episodes.
                record = {
                    "update": len(self.history) + 1,
                    "global_step": self.global_step,
                    "episodes": config.num_envs,
                    "gradient_steps": self.updates,
                    "mean_return": float(returns.sum(1).mean()),
                    "mean_length": float(self.experiment.episode_steps),
                    "in_band_pct": None,
                    "failures": 0,
                    "steps_per_s": (self.global_step - round_start) / max(elapsed, 1e-9),
                    "losses": {name: float(value.mean()) for name, value in losses.items()},
                    "agents": {
                        agent: {
                            "mean_return": float(returns[:, i].mean()),
                            **{name: float(value[i]) for name, value in losses.items()},
                        }
                        for i, agent in enumerate(self.agents)
                    },
                }
                self.history.append(record)
                if on_log is not None:
                    on_log(record)
                returns[:] = 0.0
                observations = self.worlds.reset(self._seeds())

    # --- files ---

    def policy(self) -> MADDPGPolicy:
        return MADDPGPolicy(self.actor, self.agents, self.obs_dims, self._metadata())

    def _metadata(self) -> dict[str, Any]:
        return {
            "experiment": self.experiment.name,
            "global_step": self.global_step,
            "seed": self.seed,
        }

    def save_policy(self, path: str | Path, name: str = "maddpg") -> Path:
        state = {
            "format": POLICY_FORMAT,
            "experiment": dataclasses.asdict(self.experiment),
            "agents": self.agents,
            "obs_dims": list(self.obs_dims),
            "hidden": self.config.hidden,
            "actor": self.actor.state_dict(),
            "metadata": {**self._metadata(), "name": name},
        }
        return atomic_save(state, path)

    def save_checkpoint(self, path: str | Path) -> Path:
        """Networks, targets, optimisers, counters and the noise generator. The replay buffer
        (up to 1e6 transitions) is not saved: a resumed run refills it before it updates."""
        nets = ("actor", "critic", "target_actor", "target_critic")
        state = {
            "format": CHECKPOINT_FORMAT,
            "experiment": dataclasses.asdict(self.experiment),
            "config": dataclasses.asdict(self.config),
            "seed": self.seed,
            **{name: getattr(self, name).state_dict() for name in nets},
            "actor_optimizer": self.actor_optimizer.state_dict(),
            "critic_optimizer": self.critic_optimizer.state_dict(),
            "generator": self.generator.get_state(),
            "counters": [self.global_step, self.episodes, self.updates],
            "history": self.history,
        }
        return atomic_save(state, path)

    @classmethod
    def from_state(cls, state: dict[str, Any]) -> MADDPG:
        trainer = cls(
            SwarmConfig(**state["experiment"]), MADDPGConfig(**state["config"]), state["seed"]
        )
        for name in ("actor", "critic", "target_actor", "target_critic"):
            getattr(trainer, name).load_state_dict(state[name])
        trainer.actor_optimizer.load_state_dict(state["actor_optimizer"])
        trainer.critic_optimizer.load_state_dict(state["critic_optimizer"])
        trainer.generator.set_state(state["generator"])
        trainer.global_step, trainer.episodes, trainer.updates = state["counters"]
        trainer.history = list(state["history"])
        return trainer


def load_checkpoint(path: str | Path) -> dict[str, Any]:
    return load_file(path, CHECKPOINT_FORMAT)


# --- the policy ------------------------------------------------------------------------------


class MADDPGPolicy:
    """The trained actors of every follower.

    ``act(observations)`` maps a PettingZoo observation dict to an action dict of soft
    5-vectors (the env's default ``Box(0, 1, (5,))``). Deterministic actions are
    ``softmax(logits)``, the noise-free relaxed action; otherwise a Gumbel-softmax sample.
    """

    def __init__(
        self,
        actor: StackedMLP,
        agents: Sequence[str],
        obs_dims: Sequence[int],
        metadata: dict[str, Any],
    ) -> None:
        self.actor, self.agents, self.obs_dims = actor, list(agents), tuple(obs_dims)
        self.metadata = metadata
        self._generator = torch.Generator().manual_seed(int(metadata.get("seed", 0)))

    @property
    def name(self) -> str:
        return str(self.metadata.get("name", "maddpg"))

    def act_batch(
        self, observations: Sequence[np.ndarray], deterministic: bool = True
    ) -> np.ndarray:
        """Per-agent ``(B, dim_i)`` observations -> actions ``(agents, B, 5)``."""
        padded = torch.from_numpy(pad_observations(observations, self.actor.sizes[0]))
        with torch.no_grad():
            logits = self.actor(padded)
            if deterministic:
                return torch.softmax(logits, -1).numpy()
            return gumbel_softmax(logits, self._generator).numpy()

    def act(
        self, observations: dict[str, np.ndarray], deterministic: bool = True
    ) -> dict[str, np.ndarray]:
        missing = sorted(set(self.agents) - set(observations))
        if missing:
            raise ValueError(f"observations lack agents {missing}")
        arrays = []
        for agent, dim in zip(self.agents, self.obs_dims, strict=True):
            obs = np.asarray(observations[agent], dtype=np.float32)
            if obs.shape != (dim,) or not np.isfinite(obs).all():
                raise ValueError(
                    f"{agent}: expected a finite observation of shape ({dim},), got {obs.shape}"
                )
            arrays.append(obs[None])
        actions = self.act_batch(arrays, deterministic)
        return {agent: actions[i, 0] for i, agent in enumerate(self.agents)}


def load_maddpg(state: dict[str, Any]) -> MADDPGPolicy:
    dims = list(state["obs_dims"])
    actor = StackedMLP(len(dims), max(dims), SOFT_ACTION_DIM, int(state["hidden"]))
    actor.load_state_dict(state["actor"])
    return MADDPGPolicy(actor.eval(), state["agents"], dims, state["metadata"])


def evaluate(
    policy: MADDPGPolicy, experiment: SwarmConfig, seeds: Sequence[int], deterministic: bool = True
) -> np.ndarray:
    """Each seeded episode's accumulated reward, summed over the followers (the seed's
    figure), all episodes at once in one batch of worlds."""
    worlds = SwarmWorlds(experiment, len(seeds))
    observations = worlds.reset(seeds)
    returns = np.zeros(len(seeds))
    done = False
    while not done:
        actions = policy.act_batch(observations, deterministic)
        observations, rewards, done = worlds.step(action_to_force(actions.transpose(1, 0, 2)))
        returns += rewards.sum(1)
    return returns
