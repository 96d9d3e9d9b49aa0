"""How well a drone policy lands: seeded episodes flown all at once on the numpy batch, and one
episode drawn as frames.

Episode ``k`` of an evaluation is drone ``k`` of one :class:`sim.drone.DroneVectorEnv` reset
with seed ``first_seed``, i.e. the lone drone ``gymnasium.make("skybridge/Drone-v0")`` reset
with seed ``first_seed + k``: the same seeds give the same platforms and spawns to every
policy. Each drone flies its first episode only (until landed, crashed or the time limit).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import asdict, dataclass
from typing import Any

import numpy as np

from sim.drone import REASONS, DroneEnv, DroneVectorEnv, render_frame


@dataclass(frozen=True)
class LandingReport:
    """Outcome of ``episodes`` seeded episodes: how many ended each way, in %, and the mean
    length and fuel left of the landings."""

    episodes: int
    first_seed: int
    landed_pct: float
    crashed_pct: float
    out_of_fuel_pct: float
    out_of_bounds_pct: float
    time_limit_pct: float
    mean_landing_steps: float | None
    mean_landing_fuel_pct: float | None

    def to_json(self) -> dict[str, Any]:
        return asdict(self)


def evaluate_landing(
    policy: Any,
    episodes: int = 1000,
    first_seed: int = 0,
    deterministic: bool = True,
    on_progress: Callable[[int, int], None] | None = None,
    **options: Any,
) -> LandingReport:
    """Fly ``policy`` (anything with ``act(obs_batch, deterministic)``) for ``episodes`` seeded
    episodes; ``options`` go to the env (``random_spawn``, ``max_steps``). ``on_progress(ended,
    episodes)`` hears of the start and of every step that ended some."""
    if episodes < 1:
        raise ValueError(f"episodes must be >= 1, got {episodes}")
    envs = DroneVectorEnv(episodes, **options)
    obs, _ = envs.reset(seed=first_seed)
    reason = np.zeros(episodes, dtype=np.int64)
    steps = np.zeros(episodes, dtype=np.int64)
    fuel = np.zeros(episodes)
    flying = np.ones(episodes, dtype=bool)
    if on_progress is not None:
        on_progress(0, episodes)
    while flying.any():
        actions = np.asarray(policy.act(obs, deterministic=deterministic))
        obs, _, terminated, truncated, _ = envs.step(actions)
        ended = flying & (terminated | truncated)
        reason[ended] = envs.batch.reason[ended]
        steps[ended] = envs.batch.steps[ended]
        fuel[ended] = envs.batch.fuel[ended]
        flying &= ~ended
        if on_progress is not None and ended.any():
            on_progress(episodes - int(flying.sum()), episodes)
    landed = reason == REASONS.index("landed")

    def pct(name: str) -> float:
        return 100.0 * float(np.mean(reason == REASONS.index(name)))

    return LandingReport(
        episodes=episodes,
        first_seed=first_seed,
        landed_pct=pct("landed"),
        crashed_pct=pct("crashed"),
        out_of_fuel_pct=pct("out_of_fuel"),
        out_of_bounds_pct=pct("out_of_bounds"),
        time_limit_pct=pct("time_limit"),
        mean_landing_steps=float(steps[landed].mean()) if landed.any() else None,
        mean_landing_fuel_pct=float(fuel[landed].mean() / 10.0) if landed.any() else None,
    )


def episode_frames(
    policy: Any, seed: int, every: int = 2, **options: Any
) -> tuple[list[np.ndarray], str]:
    """Frames of one seeded episode (every ``every``-th step, and the last) and how it ended."""
    env = DroneEnv(render_mode="rgb_array", **options)
    obs, _ = env.reset(seed=seed)
    frames = [env.render()]
    info: dict[str, Any] = {}
    step, done = 0, False
    while not done:
        obs, _, terminated, truncated, info = env.step(policy.act(obs, deterministic=True))
        step, done = step + 1, terminated or truncated
        if step % every == 0 or done:
            frames.append(render_frame(env.batch))
    return frames, info.get("termination_reason") or info.get("truncation_reason", "")
