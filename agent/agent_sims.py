"""What the agent needs to know about each sim it learns: how to build its local training
envs, which bridge variant serves the same task over the bus, and how its policy's inputs are
bounded. A new sim adds one :class:`AgentSim` here."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import gymnasium as gym
import numpy as np

import sim
from agent.governor import GovernorConfig
from agent.onpolicy import Shaping, info_flags
from agent.residual import ResidualConfig
from sim.c172 import OBSERVATION_INDEX
from sim.drone import VARIANTS as DRONE_VARIANTS

ALTITUDE_ERROR = OBSERVATION_INDEX["altitude_error"]
HEADING_ERROR = OBSERVATION_INDEX["heading_error"]

# How a C172 policy sees the 11 observations (see agent.normalization). Altitude errors beyond
# +-300 ft and heading errors beyond +-45 deg look like the seed task's largest initial offsets,
# so a 2000 ft or 180 deg step is flown like the largest offsets trained on. The absolute
# altitude is pinned (ignored) and the north / east velocities become the ground speed: through
# them a policy trained on one target learns that target's altitude and direction instead of
# following the errors.
_FREE = (-float("inf"), float("inf"))
_IGNORED = (0.0, 0.0)
C172_OBSERVATION_BOUNDS = (
    _FREE,  # roll rate
    _FREE,  # pitch rate
    _FREE,  # yaw rate
    _IGNORED,  # altitude
    _FREE,  # pitch
    _FREE,  # roll
    _FREE,  # velocity north, replaced by the ground speed (C172_MAGNITUDES)
    _IGNORED,  # velocity east
    _FREE,  # velocity down
    (-300.0, 300.0),  # altitude error
    (-45.0, 45.0),  # heading error
)
C172_MAGNITUDES = ((6, 7),)  # ground speed, which says how much energy a climb has left


@dataclass(frozen=True)
class C172Progress:
    """Reward progress towards the target, up to a rate: the step's reduction of
    ``|altitude error|`` per ``altitude_ft`` plus that of ``|heading error|`` per
    ``heading_deg``, each at most its cap a step.

    The env's reward, ``exp(-|e| / scale)``, is flat far from the target: 1000 ft below it, a
    climb earns nothing within the 10 s the discount looks ahead, so nothing teaches the policy
    to climb after a large target step. The progress term has the same slope everywhere and
    sums over an episode to at most ``(|e_start| - |e_end|) / scale``: it is bounded, and cannot
    be farmed by oscillating. The cap removes any gain from manoeuvring harder than its rate,
    which would otherwise teach steep banks and zoom climbs. Moving away from the target costs
    in full. A step on which the target changed earns nothing (the errors before and after
    refer to different targets). Training only: evaluations use the env's reward and figures.
    """

    altitude_ft: float
    heading_deg: float
    altitude_cap: float
    heading_cap: float

    def __call__(
        self, previous: np.ndarray, current: np.ndarray, infos: dict[str, Any]
    ) -> np.ndarray:
        altitude = (
            np.abs(previous[:, ALTITUDE_ERROR]) - np.abs(current[:, ALTITUDE_ERROR])
        ) / self.altitude_ft
        heading = (
            np.abs(previous[:, HEADING_ERROR]) - np.abs(current[:, HEADING_ERROR])
        ) / self.heading_deg
        progress = np.minimum(altitude, self.altitude_cap) + np.minimum(heading, self.heading_cap)
        changed = info_flags(infos, "target_changed", len(progress))
        return np.where(changed, 0.0, progress)


def c172_slow_flight(obs: np.ndarray) -> np.ndarray:
    """A penalty that grows from 0 at :data:`C172_MIN_GROUND_SPEED_FPS` to
    :data:`C172_SLOW_PENALTY` a step 30 ft/s below it.

    Neither the env's reward nor the progress term says anything about speed, and without this a
    policy settles into slow flight (55 kt, 12 deg nose up): it holds altitude there, but has no
    energy left to climb and mushes towards a stall on the next climb command.
    """
    north, east = OBSERVATION_INDEX["velocity_north"], OBSERVATION_INDEX["velocity_east"]
    ground_speed = np.hypot(obs[:, north], obs[:, east])
    deficit = (C172_MIN_GROUND_SPEED_FPS - ground_speed) / 30.0
    return C172_SLOW_PENALTY * np.clip(deficit, 0.0, 1.0)


@dataclass(frozen=True)
class C172Shaping:
    """The C172's training-only reward terms: progress towards the target, less slow flight."""

    progress: C172Progress

    def __call__(
        self, previous: np.ndarray, current: np.ndarray, infos: dict[str, Any]
    ) -> np.ndarray:
        return self.progress(previous, current, infos) - c172_slow_flight(current)


C172_MIN_GROUND_SPEED_FPS = 130.0  # 77 kt, above the best-rate-of-climb speed
C172_SLOW_PENALTY = 0.1

# A 500 ft/min climb (0.83 ft a step at 10 Hz) and a standard-rate turn (0.3 deg a step) each
# earn the cap, 0.02 a step.
C172_PROGRESS_ALTITUDE_FT = 0.833 / 0.02
C172_PROGRESS_HEADING_DEG = 0.3 / 0.02
C172_PROGRESS_CAP = 0.02
c172_progress = C172Progress(
    C172_PROGRESS_ALTITUDE_FT, C172_PROGRESS_HEADING_DEG, C172_PROGRESS_CAP, C172_PROGRESS_CAP
)


@dataclass(frozen=True)
class C172Precision:
    """Pay ``weight * exp(-|altitude error| / altitude_ft)`` a step: the env's altitude reward
    at the seed task's criterion's scale.

    The env pays ``0.5 * exp(-|e| / 100 ft)``, so holding 8 ft off the target earns only 0.014 a
    step (of at most 1) more than holding 11 ft off it, and a policy's steady offset drifts with
    the noise of its updates across the criterion's +-10 ft band (an A2C run that reached the
    criterion and then held 10.7 ft off it; docs/agent.md, "A2C on every seed"). At 10 ft the
    same 3 ft are worth 4 times as much. Bounded, training only, like the progress term.
    """

    weight: float
    altitude_ft: float

    def __call__(
        self, previous: np.ndarray, current: np.ndarray, infos: dict[str, Any]
    ) -> np.ndarray:
        return self.weight * np.exp(-np.abs(current[:, ALTITUDE_ERROR]) / self.altitude_ft)


@dataclass(frozen=True)
class C172SeedTaskShaping:
    """The seed task's training-only terms (bench/train_c172.py): progress and precision."""

    progress: C172Progress
    precision: C172Precision

    def __call__(
        self, previous: np.ndarray, current: np.ndarray, infos: dict[str, Any]
    ) -> np.ndarray:
        return self.progress(previous, current, infos) + self.precision(previous, current, infos)


c172_seed_task_shaping = C172SeedTaskShaping(c172_progress, C172Precision(0.5, 10.0))


# The residual policy starts from the PID's flight (552 ft/min climbs, 564 ft/min descents,
# 3.95 deg/s turns), so its progress pays up to faster rates: a 1200 ft/min climb or descent
# (2 ft a step) earns 0.06 a step, a 6.75 deg/s turn 0.0675. A degree of heading pays as much
# as 3.3 ft of altitude: paid less, the policy learned to climb harder and barely to bank
# harder (docs/agent.md, runs p1-p12).
C172_RESIDUAL_PROGRESS = C172Progress(
    altitude_ft=2.0 / 0.06, heading_deg=10.0, altitude_cap=0.06, heading_cap=0.0675
)


@dataclass(frozen=True)
class AgentSim:
    """How to train a policy for one sim: which algorithms (agent.trainer.ALGORITHMS) learn
    it, with which of their settings changed for it (``settings[algo]``, under any
    ``--set``)."""

    name: str
    train_variant: str
    make_envs: Callable[[str, int], gym.vector.VectorEnv]
    observation_bounds: tuple[tuple[float, float], ...] | None = None
    magnitudes: tuple[tuple[int, int], ...] = ()
    shaping: Shaping | None = None
    # Policies fly behind this governor, in training and after (saved with the policy).
    governor: GovernorConfig | None = None
    # Or as a residual on the PID baseline, in training and after (saved with the policy).
    residual: ResidualConfig | None = None
    bridge_sim: str = ""  # the sim the bridges serve, if not ``name``
    algos: tuple[str, ...] = ("a2c", "ppo")
    settings: dict[str, dict[str, Any]] = field(default_factory=dict)
    variants: tuple[str, ...] = ()  # empty: make_envs checks the variant itself
    steps: dict[str, int] = field(default_factory=dict)  # training budget per algo


def _c172_envs(variant: str, num_envs: int) -> gym.vector.VectorEnv:
    return gym.make_vec(sim.C172_ENV_ID, num_envs, vectorization_mode="sync", task=variant)


def _drone_envs(variant: str, num_envs: int) -> gym.vector.VectorEnv:
    return gym.make_vec(sim.DRONE_ENV_ID, num_envs, **DRONE_VARIANTS[variant])


# The drone learns from the numpy batch: many drones a step, small Bernoulli networks. The
# TD(0) actor-critic updates on every step of 64 drones (seed 000's per-step updates, batched):
# it needs many small updates, as the critic's one-step targets carry a landing back one step
# per update (with 256 drones a step it settles on hovering within the same budget).
_DRONE_NETWORK = {"distribution": "bernoulli", "hidden": [64, 64]}
_DRONE_COMMON = {
    "network": _DRONE_NETWORK,
    "temporal_smoothness": 0.0,
    "spatial_smoothness": 0.0,
    "ent_coef": 0.01,
}
DRONE_SETTINGS: dict[str, dict[str, Any]] = {
    "ppo": {
        **_DRONE_COMMON,
        "num_envs": 256,
        "n_steps": 64,
        "minibatch_size": 4096,
        "epochs": 4,
        "learning_rate": 1e-3,
    },
    "gae": {**_DRONE_COMMON, "num_envs": 256, "n_steps": 32, "learning_rate": 1e-3},
    "ac": {**_DRONE_COMMON, "num_envs": 64, "learning_rate": 1e-3},
    "reinforce": {**_DRONE_COMMON, "num_envs": 32, "learning_rate": 1e-3},
}

# Both on-policy learners on the C172 (docs/agent.md, "A2C on every seed"): the shaped return
# scaled, one std per action (the state-dependent head collapsed) and the learning rate annealed
# to 0 over the run (at a constant rate a steady altitude offset kept drifting across the band).
C172_ON_POLICY_SETTINGS: dict[str, Any] = {
    "scale_returns": True,
    "anneal_lr": True,
    "network": {"state_dependent_std": False},
}
# A2C clips each network apart (one joint clip let the critic's growing error set the clipped
# norm) and steps at a constant 1e-3: annealed, 5 of 10 seeds stopped below the criterion. At a
# constant rate all 10 met it, and the deterministic policy kept jumping in and out of it from
# one check to the next (4 of 10 ended out). The policy delivered is the average of the actor's
# weights over about the last 500 updates (64 k steps), which smooths the jumps, and once an
# evaluation meets the criterion the rate falls tenfold, which stops the slow drift away.
C172_A2C_SETTINGS: dict[str, Any] = {
    **C172_ON_POLICY_SETTINGS,
    "anneal_lr": False,
    "learning_rate": 1e-3,
    "clip_each_network": True,
    "actor_ema_decay": 0.998,
    "criterion_lr_factor": 0.1,
}

# Each drone algorithm's training budget (`make drone-policies`, bench/drone.py).
DRONE_STEPS = {"reinforce": 8_000_000, "ac": 7_000_000, "gae": 8_000_000, "ppo": 3_000_000}

AGENT_SIMS: dict[str, AgentSim] = {
    "c172": AgentSim(
        name="c172",
        train_variant="steps-short",
        make_envs=_c172_envs,
        observation_bounds=C172_OBSERVATION_BOUNDS,
        magnitudes=C172_MAGNITUDES,
        shaping=C172Shaping(c172_progress),
        governor=GovernorConfig(),
        settings={"a2c": C172_A2C_SETTINGS, "ppo": C172_ON_POLICY_SETTINGS},
    ),
    "c172-residual": AgentSim(
        name="c172-residual",
        train_variant="steps-short",
        make_envs=_c172_envs,
        observation_bounds=C172_OBSERVATION_BOUNDS,
        magnitudes=C172_MAGNITUDES,
        shaping=C172Shaping(C172_RESIDUAL_PROGRESS),
        residual=ResidualConfig(),
        bridge_sim="c172",
        # CAPS by absolute change keeps the residual as smooth as the PID (docs/agent.md).
        settings={
            algo: {"smoothness_norm": "l1", "temporal_smoothness": 1.0, "spatial_smoothness": 0.3}
            for algo in ("a2c", "ppo")
        },
    ),
    "drone": AgentSim(
        name="drone",
        train_variant="random",
        make_envs=_drone_envs,
        algos=("reinforce", "ac", "gae", "ppo"),
        settings=DRONE_SETTINGS,
        variants=tuple(DRONE_VARIANTS),
        steps=DRONE_STEPS,
    ),
}


def parse_agent_sim(text: str) -> tuple[AgentSim, str]:
    """``"c172"`` or ``"c172:VARIANT"`` -> the sim and the variant to train on."""
    name, _, variant = text.partition(":")
    if name not in AGENT_SIMS:
        raise ValueError(f"unknown sim {name!r}; agents learn {sorted(AGENT_SIMS)}")
    agent_sim = AGENT_SIMS[name]
    if variant and agent_sim.variants and variant not in agent_sim.variants:
        raise ValueError(
            f"unknown {name} variant {variant!r}; expected one of {list(agent_sim.variants)}"
        )
    return agent_sim, variant or agent_sim.train_variant
