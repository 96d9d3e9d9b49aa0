"""Seed 001's circle sandbox: a scripted leader on a circle, learning followers, landmarks that
switch on at random times, on the physics of OpenAI's multi-agent particle environments (MPE).

Two faces of one simulation:

* :class:`SwarmWorlds` steps a batch of worlds at once in numpy (what MADDPG trains on);
* :func:`parallel_env` wraps one world as a PettingZoo ``ParallelEnv``::

    import sim.swarm
    env = sim.swarm.parallel_env("exp9")
    observations, infos = env.reset(seed=0)
    while env.agents:
        actions = {agent: env.action_space(agent).sample() for agent in env.agents}
        observations, rewards, terminations, truncations, infos = env.step(actions)

Physics (``multiagent/core.py``, with the seed's contact force of 500): dt 0.1 s, damping
0.25, mass 1, radius 0.05; per step the action force ``u`` plus the pairwise contact forces
``F = 500 * dp / |dp| * k * log(1 + exp(-(|dp| - r_a - r_b) / k))``, ``k = 1e-3``, then the
original MPE's semi-implicit Euler: ``v *= 1 - damping; v += F / m * dt``; speed capped at
``max_speed``; ``p += v * dt``. Episodes last 100 steps and are truncated, never terminated.

Actions (the ``actions`` option), all turned into the force ``u``:

* ``"soft"`` (default, MPE's ``discrete_action_space`` with vector input, what MADDPG sends):
  ``Box(0, 1, (5,))`` over [no-op, right, left, up, down], ``u = 5 * (a1 - a2, a3 - a4)``;
* ``"discrete"``: ``Discrete(5)``, the one-hot vector of the index;
* ``"continuous"``: ``Box(-1, 1, (2,))``, ``u = 5 * a``.

Agent 0, the leader, is scripted; the followers ``agent_1 ... agent_N`` learn. Follower ``i``'s
*target* is agent ``i - 1`` (a chain; the leader for ``agent_1``). Observations and rewards of
the ten experiments (:data:`EXPERIMENTS`) follow the seed's section 4; ``d`` is a distance,
``dx, dy`` an offset (other minus self), ``v`` a velocity:

=====  ============================================================  ===========================
 exp    observation of follower i                                     reward of follower i
=====  ============================================================  ===========================
 1      target dx, dy                                                 -ln d(target)
 2      predicted target dx, dy; own vx, vy                           -ln d(target)
 3      own v; predicted target dx, dy; goal dx, dy; goal active       -ln d(goal) if active,
                                                                      else -ln d(target)
 4      as 3 with the current target offset                           as 3 towards the lagged
                                                                      target position
 5      own v; target dx, dy; target v; goal dx, dy; goal active      as 3 (2 followers)
 6, 7   as 5 (6: 2 followers, 7: 3)                                   -ln d(goal) if active,
                                                                      else 0.7 (-ln d(target))
                                                                      + 0.3 max(0, cos(v, v_t))
 8      as 5, with the shared goal                                    as 6, with the shared goal
 9      target dx, dy; dv angle, dv magnitude; goal dx, dy; active    exp(-d(goal)) if active,
                                                                      else 0.7 exp(-d(target))
                                                                      + 0.3 max(0, cos)
 10     own v; as 9; each other follower's dx, dy, then each one's    as 9
        dv angle, dv magnitude
=====  ============================================================  ===========================

Choices where the seed is silent or ambiguous (its world file is not published):

* The leader flies a circle of radius 0.6 around the origin, counter-clockwise, one lap per
  100 steps (speed 0.38 /s); it starts at a random angle. With ``random_leader_speed`` (on in
  exp8-10, the seed's "randomness in the speed of the leader" after exp7) its angular speed is
  scaled by a factor drawn uniformly from [0.5, 1.5] per episode. Its velocity is the circle's
  tangent velocity (the seed's ``fix_agent_vel``). The leader does not collide: the seed's
  follower "sometimes overlaps the leader"; followers collide with each other.
* Followers start uniformly in [-1, 1]^2 at rest, speed cap 1.0 /s. Landmarks lie uniformly in
  [-1, 1]^2, do not collide, and each is active for one window of 25 steps starting at a step
  drawn uniformly from [0, 75]. Exp3-7 give follower ``i`` landmark ``i - 1`` (its offset is
  observed whether active or not); exp8-10 share the *last activated* of the active
  landmarks, and observe zeros and flag 0 while none is active (the seed's code).
* "Predicted" target position (exp2/3 observations, exp9/10 reward, the seed's
  ``estimate_target_pos``): ``p_t + v_t * dt``. Exp4's lagged position is ``p_t - 4 v_t dt``,
  4 steps back as the seed says (its code multiplies by 4 without dt, which with velocities in
  units per second would be 40 steps back). Exp5-8 rewards use the target's current position
  (the seed's formula).
* The log reward is ``-ln(max(d, 1e-3))``: the seed names the log(0) crash but not its guard; a
  floor at the contact margin caps it at 6.9 per step, finite at zero distance.
* Cosine alignment and the dv angle are 0 when either velocity is zero. The dv angle is the
  signed angle from the follower's velocity to the target's, in (-pi, pi]; dv magnitude is
  ``|v_t| - |v|``.
* Exp10's other followers exclude the leader, the follower itself and its target (the seed's
  code), so ``agent_1`` sees two others and ``agent_2``, ``agent_3`` one each; exp10 keeps the
  own velocity of the seed's code, which exp9's list omits.

All randomness is drawn at reset from one generator per world, seeded by that world's seed, so
an episode is a function of its seed and the actions, alike in a batch or alone.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any, ClassVar, Literal

import gymnasium as gym
import numpy as np
from pettingzoo import ParallelEnv

# MPE's World and Entity constants, with the seed's stronger contact force.
DT = 0.1
DAMPING = 0.25
CONTACT_FORCE = 500.0
CONTACT_MARGIN = 1e-3
RADIUS = 0.05
MASS = 1.0
SENSITIVITY = 5.0  # MPE's default acceleration: u *= 5
MAX_SPEED = 1.0

LEADER_RADIUS = 0.6
LEADER_OMEGA = 2 * math.pi / 10.0  # rad/s: one lap per 100 steps of 0.1 s
LEADER_SPEED_RANGE = (0.5, 1.5)
ARENA = 1.0  # followers and landmarks start in [-ARENA, ARENA]^2
LANDMARK_ACTIVE_STEPS = 25
LAG_STEPS = 4.0  # exp4's lagged target, in steps
LOG_DISTANCE_FLOOR = 1e-3
SIGMA = 1.0  # exp9/10's exponential decay scale
DISTANCE_WEIGHT, ALIGNMENT_WEIGHT = 0.7, 0.3

# No observation can reach it (speeds <= 1 /s for 10 s from within [-1, 1]^2 give offsets under
# 25); finite, so that the spaces travel on the bus as JSON.
OBSERVATION_BOUND = 100.0

ActionKind = Literal["soft", "discrete", "continuous"]
ACTION_KINDS: tuple[str, ...] = ("soft", "discrete", "continuous")
SOFT_ACTION_DIM = 5


@dataclass(frozen=True)
class SwarmConfig:
    """One experiment of the seed: who is there, what each follower sees, what it earns."""

    name: str
    followers: int
    observation: Literal["offset", "predictive", "goal", "chain", "relative", "neighbours"]
    reward: Literal["log", "log_align", "exp_align"]
    goals: Literal["none", "own", "shared"] = "none"
    # The target position the reward measures: now, one step ahead, or LAG_STEPS behind.
    target_estimate: Literal["current", "predicted", "lagged"] = "current"
    # Exp3's and exp4's observations differ only here.
    predicted_offset: bool = False
    random_leader_speed: bool = False
    episode_steps: int = 100
    # The seed's summary table: accumulated reward per episode over all followers, and the
    # training length in episodes.
    seed_reward: float = 0.0
    seed_episodes: int = 0

    def __post_init__(self) -> None:
        if not 1 <= self.followers <= 8:
            raise ValueError(f"followers must be in [1, 8], got {self.followers}")
        if self.episode_steps < 1:
            raise ValueError(f"episode_steps must be >= 1, got {self.episode_steps}")

    @property
    def landmarks(self) -> int:
        return 0 if self.goals == "none" else self.followers


EXPERIMENTS: dict[str, SwarmConfig] = {
    config.name: config
    for config in (
        SwarmConfig("exp1", 1, "offset", "log", seed_reward=327, seed_episodes=5_000),
        SwarmConfig(
            "exp2", 1, "predictive", "log", predicted_offset=True,
            seed_reward=391, seed_episodes=5_000,
        ),
        SwarmConfig(
            "exp3", 1, "goal", "log", "own", predicted_offset=True,
            seed_reward=220, seed_episodes=5_000,
        ),
        SwarmConfig(
            "exp4", 1, "goal", "log", "own", "lagged", seed_reward=201, seed_episodes=5_000
        ),
        SwarmConfig("exp5", 2, "chain", "log", "own", seed_reward=385, seed_episodes=25_000),
        SwarmConfig(
            "exp6", 2, "chain", "log_align", "own", seed_reward=282, seed_episodes=10_000
        ),
        SwarmConfig(
            "exp7", 3, "chain", "log_align", "own", seed_reward=390, seed_episodes=20_000
        ),
        SwarmConfig(
            "exp8", 3, "chain", "log_align", "shared", random_leader_speed=True,
            seed_reward=349, seed_episodes=100_000,
        ),
        SwarmConfig(
            "exp9", 3, "relative", "exp_align", "shared", "predicted",
            random_leader_speed=True, seed_reward=197, seed_episodes=100_000,
        ),
        SwarmConfig(
            "exp10", 3, "neighbours", "exp_align", "shared", "predicted",
            random_leader_speed=True, seed_reward=199, seed_episodes=100_000,
        ),
    )
}  # fmt: skip


def make_config(name: str, **overrides: Any) -> SwarmConfig:
    """The experiment ``name`` with any :class:`SwarmConfig` field overridden."""
    if name not in EXPERIMENTS:
        raise ValueError(f"unknown swarm experiment {name!r}; expected one of {list(EXPERIMENTS)}")
    fields = {field.name for field in dataclasses.fields(SwarmConfig)} - {"name"}
    unknown = sorted(set(overrides) - fields)
    if unknown:
        raise ValueError(f"unknown swarm options {unknown}; expected some of {sorted(fields)}")
    return dataclasses.replace(EXPERIMENTS[name], **overrides)


# --- physics ---------------------------------------------------------------------------------


def contact_forces(positions: np.ndarray, radius: float = RADIUS) -> np.ndarray:
    """MPE's softplus contact force on each of ``(..., n, 2)`` colliding particles, summed
    over the others; coincident particles push nothing (MPE would divide by zero)."""
    delta = positions[..., :, None, :] - positions[..., None, :, :]
    dist = np.linalg.norm(delta, axis=-1, keepdims=True)
    penetration = np.logaddexp(0.0, -(dist - 2 * radius) / CONTACT_MARGIN) * CONTACT_MARGIN
    unit = np.divide(delta, dist, out=np.zeros_like(delta), where=dist > 0)
    return (CONTACT_FORCE * unit * penetration).sum(axis=-2)


def integrate(
    positions: np.ndarray, velocities: np.ndarray, forces: np.ndarray, max_speed: float
) -> tuple[np.ndarray, np.ndarray]:
    """One step of MPE's ``integrate_state``: damping, then the force, then the speed cap, then
    the position from the new velocity."""
    velocities = velocities * (1 - DAMPING) + forces / MASS * DT
    speed = np.linalg.norm(velocities, axis=-1, keepdims=True)
    velocities = np.where(speed > max_speed, velocities / np.maximum(speed, 1e-12) * max_speed,
                          velocities)  # fmt: skip
    return positions + velocities * DT, velocities


def action_to_force(actions: np.ndarray, kind: ActionKind = "soft") -> np.ndarray:
    """Actions of shape ``(..., 5)`` (soft), ``(...)`` integers (discrete) or ``(..., 2)``
    (continuous) -> the force ``u``, ``(..., 2)``."""
    if kind == "discrete":
        actions = np.eye(SOFT_ACTION_DIM)[np.asarray(actions, dtype=np.int64)]
        kind = "soft"
    actions = np.asarray(actions, dtype=np.float64)
    if kind == "soft":
        u = np.stack([actions[..., 1] - actions[..., 2], actions[..., 3] - actions[..., 4]], -1)
    else:
        u = actions
    return u * SENSITIVITY


# --- observations and rewards ----------------------------------------------------------------


def log_reward(distance: np.ndarray) -> np.ndarray:
    """``-ln d``, with the distance floored so that a perfect match earns a finite reward."""
    return -np.log(np.maximum(distance, LOG_DISTANCE_FLOOR))


def cosine_alignment(v: np.ndarray, v_target: np.ndarray) -> np.ndarray:
    """``max(0, cos(v, v_target))``; 0 where either velocity is zero."""
    norms = np.linalg.norm(v, axis=-1) * np.linalg.norm(v_target, axis=-1)
    dot = (v * v_target).sum(-1)
    cos = np.divide(dot, norms, out=np.zeros_like(dot), where=norms > 0)
    return np.maximum(0.0, cos)


def velocity_difference(v_target: np.ndarray, v: np.ndarray) -> np.ndarray:
    """The seed's ``get_angle_signed_and_mag``: the signed angle from ``v`` to ``v_target``
    and ``|v_target| - |v|``, stacked on the last axis."""
    cross = v[..., 0] * v_target[..., 1] - v[..., 1] * v_target[..., 0]
    dot = (v * v_target).sum(-1)
    angle = np.arctan2(cross, dot)
    magnitude = np.linalg.norm(v_target, axis=-1) - np.linalg.norm(v, axis=-1)
    return np.stack([angle, magnitude], -1)


def observation_dims(config: SwarmConfig) -> tuple[int, ...]:
    """The observation size of each follower."""
    base = {"offset": 2, "predictive": 4, "goal": 7, "chain": 9, "relative": 7, "neighbours": 9}
    dims = []
    for index in range(config.followers):
        others = 0
        if config.observation == "neighbours":
            others = config.followers - 1 - (index > 0)
        dims.append(base[config.observation] + 4 * others)
    return tuple(dims)


class SwarmWorlds:
    """``num_worlds`` worlds of one experiment, stepped together.

    State: ``positions`` and ``velocities`` ``(B, 1 + followers, 2)`` (agent 0 is the leader),
    ``landmarks`` ``(B, L, 2)``, each landmark's first active step ``(B, L)``, the leader's
    start angle and angular speed ``(B,)`` and the step count shared by all worlds.
    """

    def __init__(self, config: SwarmConfig, num_worlds: int = 1) -> None:
        if num_worlds < 1:
            raise ValueError(f"num_worlds must be >= 1, got {num_worlds}")
        self.config, self.num_worlds = config, num_worlds
        self.observation_dims = observation_dims(config)
        n, lm = 1 + config.followers, config.landmarks
        self.positions = np.zeros((num_worlds, n, 2))
        self.velocities = np.zeros((num_worlds, n, 2))
        self.landmarks = np.zeros((num_worlds, lm, 2))
        self.activation = np.zeros((num_worlds, lm), dtype=np.int64)
        self.leader_angle = np.zeros(num_worlds)
        self.leader_omega = np.full(num_worlds, LEADER_OMEGA)
        self.t = 0

    # The leader's scripted circle at step t.
    def _place_leader(self) -> None:
        angle = self.leader_angle + self.leader_omega * self.t * DT
        direction = np.stack([np.cos(angle), np.sin(angle)], -1)
        tangent = np.stack([-np.sin(angle), np.cos(angle)], -1)
        self.positions[:, 0] = LEADER_RADIUS * direction
        self.velocities[:, 0] = (LEADER_RADIUS * self.leader_omega)[:, None] * tangent

    def reset(self, seeds: Sequence[int]) -> list[np.ndarray]:
        """Start every world afresh, world ``b`` from ``seeds[b]``; return the observations."""
        if len(seeds) != self.num_worlds:
            raise ValueError(f"need {self.num_worlds} seeds, got {len(seeds)}")
        config, lm = self.config, self.config.landmarks
        for b, seed in enumerate(seeds):
            rng = np.random.default_rng(int(seed))
            self.leader_angle[b] = rng.uniform(0, 2 * math.pi)
            scale = rng.uniform(*LEADER_SPEED_RANGE) if config.random_leader_speed else 1.0
            self.leader_omega[b] = LEADER_OMEGA * scale
            self.positions[b, 1:] = rng.uniform(-ARENA, ARENA, (config.followers, 2))
            self.landmarks[b] = rng.uniform(-ARENA, ARENA, (lm, 2))
            latest = max(config.episode_steps - LANDMARK_ACTIVE_STEPS, 0)
            self.activation[b] = rng.integers(0, latest + 1, lm)
        self.velocities[:] = 0.0
        self.t = 0
        self._place_leader()
        return self.observations()

    def step(self, forces: np.ndarray) -> tuple[list[np.ndarray], np.ndarray, bool]:
        """Apply the followers' forces ``(B, followers, 2)`` for one step; return the
        observations, the rewards ``(B, followers)`` and whether the episodes are over."""
        forces = np.asarray(forces, dtype=np.float64)
        if forces.shape != (self.num_worlds, self.config.followers, 2):
            raise ValueError(
                f"forces must have shape {(self.num_worlds, self.config.followers, 2)}, "
                f"got {forces.shape}"
            )
        if not np.isfinite(forces).all():
            raise ValueError("forces must be finite")
        followers = self.positions[:, 1:]
        total = forces + contact_forces(followers)
        self.positions[:, 1:], self.velocities[:, 1:] = integrate(
            followers, self.velocities[:, 1:], total, MAX_SPEED
        )
        self.t += 1
        self._place_leader()
        return self.observations(), self.rewards(), self.t >= self.config.episode_steps

    # --- what each follower sees and earns, from the current state ---

    def active(self) -> np.ndarray:
        """``(B, L)``: whether each landmark is on at the current step."""
        return (self.t >= self.activation) & (self.t < self.activation + LANDMARK_ACTIVE_STEPS)

    def goals(self) -> tuple[np.ndarray, np.ndarray]:
        """Each follower's goal position ``(B, F, 2)`` and whether it is active ``(B, F)``.

        ``own``: follower i's landmark i - 1. ``shared``: the last activated of the active
        landmarks, position zero when none is (only the flag is meaningful then).
        """
        b, f = self.num_worlds, self.config.followers
        if self.config.goals == "none":
            return np.zeros((b, f, 2)), np.zeros((b, f), dtype=bool)
        active = self.active()
        if self.config.goals == "own":
            return self.landmarks, active
        latest = np.where(active, self.activation, -1)
        index = latest.argmax(axis=1)
        position = self.landmarks[np.arange(b), index] * active.any(axis=1)[:, None]
        any_active = active.any(axis=1)
        return np.repeat(position[:, None], f, 1), np.repeat(any_active[:, None], f, 1)

    def target_position(self, estimate: str) -> np.ndarray:
        """Each follower's target (the agent before it) at the current, predicted or lagged
        position, ``(B, F, 2)``."""
        p, v = self.positions[:, :-1], self.velocities[:, :-1]
        shift = {"current": 0.0, "predicted": DT, "lagged": -LAG_STEPS * DT}[estimate]
        return p + v * shift

    def observations(self) -> list[np.ndarray]:
        """One ``(B, dim_i)`` float32 array per follower."""
        config = self.config
        me_p, me_v = self.positions[:, 1:], self.velocities[:, 1:]
        target_v = self.velocities[:, :-1]
        estimate = "predicted" if config.predicted_offset else "current"
        target_dp = self.target_position(estimate) - me_p
        goal_p, goal_on = self.goals()
        goal_dp = np.where(goal_on[..., None] | (config.goals == "own"), goal_p - me_p, 0.0)
        flag = goal_on[..., None].astype(np.float64)
        dv = velocity_difference(target_v, me_v)
        parts = {
            "offset": [target_dp],
            "predictive": [target_dp, me_v],
            "goal": [me_v, target_dp, goal_dp, flag],
            "chain": [me_v, target_dp, target_v, goal_dp, flag],
            "relative": [target_dp, dv, goal_dp, flag],
            "neighbours": [me_v, target_dp, dv, goal_dp, flag],
        }[config.observation]
        shared = np.concatenate(parts, -1)
        if config.observation != "neighbours":
            return [shared[:, i].astype(np.float32) for i in range(config.followers)]
        result = []
        for i in range(config.followers):
            others = [j for j in range(config.followers) if j not in (i, i - 1)]
            offsets = [me_p[:, j] - me_p[:, i] for j in others]
            velocities = [velocity_difference(me_v[:, j], me_v[:, i]) for j in others]
            result.append(np.concatenate([shared[:, i], *offsets, *velocities], -1))
        return [obs.astype(np.float32) for obs in result]

    def rewards(self) -> np.ndarray:
        """``(B, followers)``: each follower's reward for the current state."""
        config = self.config
        me_p, me_v = self.positions[:, 1:], self.velocities[:, 1:]
        d_target = np.linalg.norm(self.target_position(config.target_estimate) - me_p, axis=-1)
        goal_p, goal_on = self.goals()
        d_goal = np.linalg.norm(goal_p - me_p, axis=-1)
        align = cosine_alignment(me_v, self.velocities[:, :-1])
        if config.reward == "log":
            return np.where(goal_on, log_reward(d_goal), log_reward(d_target))
        if config.reward == "log_align":
            follow = DISTANCE_WEIGHT * log_reward(d_target) + ALIGNMENT_WEIGHT * align
            return np.where(goal_on, log_reward(d_goal), follow)
        follow = DISTANCE_WEIGHT * np.exp(-d_target / SIGMA) + ALIGNMENT_WEIGHT * align
        return np.where(goal_on, np.exp(-d_goal / SIGMA), follow)

    def render(self, world: int = 0, size: int = 320) -> np.ndarray:
        """An RGB ``(size, size, 3)`` uint8 frame of one world: the leader's circle in grey,
        the leader red, followers blue, landmarks green when active and grey when not."""
        frame = np.full((size, size, 3), 255, dtype=np.uint8)
        scale = size / (2 * (ARENA + 0.3))
        ys, xs = np.mgrid[0:size, 0:size]
        wx, wy = (xs + 0.5) / scale - (ARENA + 0.3), (ARENA + 0.3) - (ys + 0.5) / scale
        ring = np.abs(np.hypot(wx, wy) - LEADER_RADIUS) < 0.5 / scale * 2
        frame[ring] = (215, 215, 215)

        def disc(center: np.ndarray, radius: float, colour: tuple[int, int, int]) -> None:
            frame[(wx - center[0]) ** 2 + (wy - center[1]) ** 2 <= radius**2] = colour

        active = self.active()[world]
        for index, landmark in enumerate(self.landmarks[world]):
            disc(landmark, 0.06, (60, 180, 75) if active[index] else (190, 190, 190))
        for index, position in enumerate(self.positions[world]):
            shade = 200 - 120 * (index - 1) // max(self.config.followers, 1)
            disc(position, RADIUS, (220, 40, 40) if index == 0 else (40, shade // 2, shade))
        return frame


# --- PettingZoo ------------------------------------------------------------------------------


def agent_names(config: SwarmConfig) -> list[str]:
    """The learning agents' names: ``agent_1 ... agent_N`` (agent 0 is the scripted leader)."""
    return [f"agent_{i + 1}" for i in range(config.followers)]


class SwarmParallelEnv(ParallelEnv):
    """One world of an experiment as a PettingZoo ``ParallelEnv`` (see the module docstring)."""

    metadata: ClassVar[dict[str, Any]] = {
        "name": "skybridge_swarm_v0",
        "render_modes": ["rgb_array"],
        "render_fps": 10,
    }

    def __init__(
        self,
        config: SwarmConfig,
        actions: ActionKind = "soft",
        render_mode: str | None = None,
    ) -> None:
        if actions not in ACTION_KINDS:
            raise ValueError(f"actions must be one of {ACTION_KINDS}, got {actions!r}")
        if render_mode not in (None, "rgb_array"):
            raise ValueError(f"render_mode must be None or 'rgb_array', got {render_mode!r}")
        self.config, self.action_kind, self.render_mode = config, actions, render_mode
        self.world = SwarmWorlds(config, 1)
        self.possible_agents = agent_names(config)
        self.agents: list[str] = []
        self._observation_spaces = {
            agent: gym.spaces.Box(-OBSERVATION_BOUND, OBSERVATION_BOUND, (dim,), np.float32)
            for agent, dim in zip(self.possible_agents, self.world.observation_dims, strict=True)
        }
        self._action_space = {
            "soft": gym.spaces.Box(0.0, 1.0, (SOFT_ACTION_DIM,), np.float32),
            "discrete": gym.spaces.Discrete(SOFT_ACTION_DIM),
            "continuous": gym.spaces.Box(-1.0, 1.0, (2,), np.float32),
        }[actions]
        self._seed_rng = np.random.default_rng()

    def observation_space(self, agent: str) -> gym.spaces.Box:
        return self._observation_spaces[agent]

    def action_space(self, agent: str) -> gym.spaces.Space:
        return self._action_space

    def reset(
        self, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[dict[str, np.ndarray], dict[str, dict[str, Any]]]:
        if seed is not None:
            self._seed_rng = np.random.default_rng(seed)
            episode_seed = seed
        else:
            episode_seed = int(self._seed_rng.integers(2**31))
        self._action_space.seed(episode_seed)
        observations = self.world.reset([episode_seed])
        self.agents = list(self.possible_agents)
        return self._by_agent(observations), {agent: {} for agent in self.agents}

    def _by_agent(self, observations: list[np.ndarray]) -> dict[str, np.ndarray]:
        return {
            agent: obs[0] for agent, obs in zip(self.possible_agents, observations, strict=True)
        }

    def _force(self, agent: str, action: Any) -> np.ndarray:
        space = self._action_space
        action = np.asarray(action)
        if self.action_kind == "discrete":
            if action.shape != () or not space.contains(int(action)):
                raise ValueError(
                    f"{agent}: a discrete action is an integer in [0, 5), got {action}"
                )
            return action_to_force(int(action), "discrete")
        if action.shape != space.shape or not np.isfinite(action).all():
            raise ValueError(
                f"{agent}: expected a finite action of shape {space.shape}, got {action}"
            )
        return action_to_force(np.clip(action, space.low, space.high), self.action_kind)

    def step(self, actions: dict[str, Any]) -> tuple[dict, dict, dict, dict, dict]:
        if not self.agents:
            raise ValueError("step() after the episode ended: call reset()")
        unknown = sorted(set(actions) - set(self.agents))
        missing = sorted(set(self.agents) - set(actions))
        if unknown or missing:
            raise ValueError(f"actions: unknown agents {unknown}, missing agents {missing}")
        forces = np.stack([self._force(agent, actions[agent]) for agent in self.agents])
        observations, rewards, done = self.world.step(forces[None])
        obs = self._by_agent(observations)
        reward = {agent: float(rewards[0, i]) for i, agent in enumerate(self.agents)}
        terminations = {agent: False for agent in self.agents}
        truncations = {agent: done for agent in self.agents}
        infos = {agent: {} for agent in self.agents}
        if done:
            self.agents = []
        return obs, reward, terminations, truncations, infos

    def render(self) -> np.ndarray | None:
        if self.render_mode is None:
            gym.logger.warn("render() without render_mode='rgb_array' draws nothing")
            return None
        return self.world.render()

    def state(self) -> np.ndarray:
        """The whole world: every agent's position and velocity, then the landmarks' positions
        and active flags."""
        world = self.world
        return np.concatenate(
            [
                world.positions[0].ravel(),
                world.velocities[0].ravel(),
                world.landmarks[0].ravel(),
                world.active()[0].astype(np.float64),
            ]
        ).astype(np.float32)

    def close(self) -> None:
        pass


def parallel_env(name: str = "exp9", **options: Any) -> SwarmParallelEnv:
    """The experiment ``name`` (``exp1`` ... ``exp10``) as a PettingZoo ``ParallelEnv``.

    ``options``: ``actions`` (``"soft"``, ``"discrete"``, ``"continuous"``), ``render_mode``
    (``"rgb_array"``) and any :class:`SwarmConfig` field (``random_leader_speed=True``,
    ``episode_steps=50``, ...). Unknown names raise ``ValueError``.
    """
    env_options = {key: options.pop(key) for key in ("actions", "render_mode") if key in options}
    return SwarmParallelEnv(make_config(name, **options), **env_options)


def record_episode(env: SwarmParallelEnv, policy: Any, seed: int) -> list[np.ndarray]:
    """The frames of one episode of ``policy`` (``act(observations) -> actions``, or None for
    random actions) from ``seed``, for :func:`sim.animation.save_gif`."""
    observations, _ = env.reset(seed=seed)
    frames = [env.world.render()]
    while env.agents:
        if policy is None:
            actions = {agent: env.action_space(agent).sample() for agent in env.agents}
        else:
            actions = policy.act(observations, deterministic=True)
        observations, *_ = env.step(actions)
        frames.append(env.world.render())
    return frames
