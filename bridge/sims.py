"""The sims a bridge can host, by name. A new sim registers a :class:`SimSpec` here and the
server, the clients and the protocol need no change.

A sim is named on the command line as ``NAME[:VARIANT]`` (``c172:steps``); the variant is the
sim's own choice of configuration (for the C172, a task preset).
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import gymnasium as gym
import numpy as np

from sim import swarm
from sim.c172 import POSE_FIELDS, C172Env, action_to_controls
from sim.drone import VARIANTS as DRONE_VARIANTS
from sim.drone import DroneEnv
from sim.tasks import TASKS


@dataclass(frozen=True)
class SimSpec:
    """How to host one sim on a bridge."""

    name: str
    variants: tuple[str, ...]
    default_variant: str
    # A gymnasium.Env, or a PettingZoo ParallelEnv for a multi-agent sim (see ``agents``).
    make: Callable[[str], Any]
    agent_hz: Callable[[gym.Env], float]
    telemetry: Callable[[gym.Env], dict[str, Any]]
    # Raises ValueError for an action the sim would refuse, before anything moves.
    validate_action: Callable[[gym.Env, list[float]], None]
    # The action held in real time until the first ctrl put arrives.
    neutral_action: tuple[float, ...]
    pose_fields: tuple[str, ...] = ()
    target_fields: tuple[str, ...] = ()
    # A multi-agent sim names its agents; its instances step with ``step_agents``.
    agents: Callable[[Any], list[str]] | None = None
    # ``make`` with overrides of the variant's task (nested dicts, as sim.tasks.make_task takes
    # them), for a sim made from typed tasks.
    make_with_task: Callable[[str, dict[str, Any]], Any] | None = None

    def with_task(self, what: str, **overrides: Any) -> SimSpec:
        """This sim with every env's task overridden; ValueError naming ``what`` (the setting
        asked for) if its envs have no task (the values are checked when an env is made)."""
        if self.make_with_task is None:
            raise ValueError(f"sim {self.name!r} has no {what} to set")
        earlier = self.make_with_task

        def make_with_task(variant: str, more: dict[str, Any]) -> Any:
            return earlier(variant, {**overrides, **more})  # distinct fields: the callers'

        return dataclasses.replace(
            self,
            make=lambda variant: make_with_task(variant, {}),
            make_with_task=make_with_task,
        )

    def set_pose(self, env: gym.Env, pose: dict[str, float]) -> None:
        if not self.pose_fields:
            raise ValueError(f"sim {self.name!r} has no pose to set")
        env.set_pose(**pose)

    def set_target(self, env: gym.Env, target: dict[str, float]) -> dict[str, float]:
        """Command ``target`` on ``env``; return the whole target now commanded."""
        if not self.target_fields:
            raise ValueError(f"sim {self.name!r} takes no target")
        env.set_target(**target)
        return self.target(env)

    def target(self, env: gym.Env) -> dict[str, float]:
        return {name: getattr(env.target, name) for name in self.target_fields}


def _c172(variant: str) -> gym.Env:
    return C172Env(variant)


def _c172_with_task(variant: str, overrides: dict[str, Any]) -> gym.Env:
    return C172Env(variant, **overrides)


def _validate_c172_action(env: gym.Env, action: list[float]) -> None:
    action_to_controls(action)


def _swarm_telemetry(env: swarm.SwarmParallelEnv) -> dict[str, Any]:
    """The whole world: the leader (row 0) and the followers, the landmarks."""
    world = env.world
    return {
        "step": world.t,
        "positions": world.positions[0].tolist(),
        "velocities": world.velocities[0].tolist(),
        "landmarks": world.landmarks[0].tolist(),
        "landmarks_active": world.active()[0].tolist(),
    }


class ThrusterBits(gym.ActionWrapper):
    """The drone's ``MultiBinary(3)`` thrusters as the ``Box`` the bus carries: three floats,
    each 0.0 or 1.0 (``_validate_drone_action`` refuses anything else)."""

    def __init__(self, env: DroneEnv) -> None:
        super().__init__(env)
        self.action_space = gym.spaces.Box(0.0, 1.0, shape=(3,), dtype=np.float32)

    def action(self, action: Any) -> np.ndarray:
        return np.asarray(action, dtype=np.int64)


def _drone(variant: str) -> gym.Env:
    return ThrusterBits(DroneEnv(**DRONE_VARIANTS[variant]))


def _validate_drone_action(env: gym.Env, action: list[float]) -> None:
    if any(value not in (0.0, 1.0) for value in action):
        raise ValueError(f"drone thrusters are bits (0.0 or 1.0), got {action}")


SIMS: dict[str, SimSpec] = {
    "c172": SimSpec(
        name="c172",
        variants=tuple(sorted(TASKS)),
        default_variant="hold",
        make=_c172,
        agent_hz=lambda env: env.task.agent_hz,
        telemetry=lambda env: env.telemetry(),
        validate_action=_validate_c172_action,
        neutral_action=(0.0, 0.0, 0.0, 0.0),
        pose_fields=POSE_FIELDS,
        target_fields=("heading_deg", "altitude_ft"),
        make_with_task=_c172_with_task,
    ),
    "swarm": SimSpec(
        name="swarm",
        variants=tuple(swarm.EXPERIMENTS),
        default_variant="exp9",
        make=swarm.parallel_env,
        agent_hz=lambda env: 1.0 / swarm.DT,
        telemetry=_swarm_telemetry,
        validate_action=lambda env, action: None,  # any finite soft action: the env clips
        neutral_action=(1.0, 0.0, 0.0, 0.0, 0.0),  # no-op
        agents=lambda env: list(env.possible_agents),
    ),
    "drone": SimSpec(
        name="drone",
        variants=tuple(DRONE_VARIANTS),
        default_variant="random",
        make=_drone,
        agent_hz=lambda env: 60.0,  # one step is one frame of the seed's 60 FPS game
        telemetry=lambda env: env.unwrapped.telemetry(),
        validate_action=_validate_drone_action,
        neutral_action=(0.0, 0.0, 0.0),
    ),
}


def parse_sim(text: str) -> tuple[SimSpec, str]:
    """``"c172:steps"`` -> (the C172's spec, ``"steps"``); unknown names raise ``ValueError``."""
    name, _, variant = text.partition(":")
    spec = SIMS.get(name)
    if spec is None:
        raise ValueError(f"unknown sim {name!r}; expected one of {sorted(SIMS)}")
    variant = variant or spec.default_variant
    if variant not in spec.variants:
        raise ValueError(
            f"unknown {name} variant {variant!r}; expected one of {list(spec.variants)}"
        )
    return spec, variant
