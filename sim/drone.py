"""The 2-D delivery drone of seed 000 (vedant-jumle/reinforcement-learning-101,
``delivery_drone/game``), over numpy arrays: one :class:`DroneBatch` steps N drones at once.

:class:`DroneVectorEnv` is the batch as a Gymnasium vector env (next-step autoreset, the
``vector_entry_point`` of ``skybridge/Drone-v0``) and :class:`DroneEnv` is the same batch with
N = 1 as a plain Gymnasium env, so the two step bit-identically from the same seeds.

Physics, per frame (dt = 1), in the seed's order and screen coordinates (y grows downwards,
angles in degrees, positive clockwise):

1. thrusters, each only while fuel is left, in the order main, left, right: main adds
   ``MAIN_THRUST`` along the body's up axis, ``(0.6 sin a, -0.6 cos a)``, to the velocity and
   burns 2 fuel; left / right change the angular velocity by -/+ ``SIDE_THRUST`` deg/frame and
   burn 1 each (side thrusters only rotate, they do not push); fuel never goes below 0;
2. ``vy += GRAVITY``; ``v *= DRAG``; ``p += v``; ``angle += omega``; ``omega *= ANGULAR_DRAG``;
   angle wrapped to [-180, 180];
3. checks, first match wins: *landed* when the rotated bottom-centre point lies inside the
   100 x 20 platform rectangle, speed <= 3 px/frame and |angle| <= 20 deg; *crashed* when the
   centre is below the ground line (y > 550) without landing; *out of fuel*; *out of bounds*
   (more than 50 px outside the 800 x 600 window). Each ends the episode (``terminated``).
   ``max_steps`` frames without an ending *truncate* it: the seed's notebooks mark that step
   done with a -500 penalty, which teaches the critic that running out of time is a crash.

The observation is the seed's 15 values (``OBSERVATION_NAMES``), scaled as the seed scales them.
The action is three independent thruster bits, ``MultiBinary(3)``: (main, left, right).

The reward is a function of the transition, r(s, s') (seed 000's fix #3: reward progress, not
proximity, so hovering near the platform earns nothing)::

    r = phi(s') - phi(s) - 0.05 + (+10 landed | -10 crashed, out of fuel or out of bounds)
    phi(s) = -(d / 100 + speed / 5 + |angle| / 45)

with ``d`` the distance in px from the drone's bottom centre to the platform's centre. The
potential difference telescopes: over an episode it sums to ``phi(end) - phi(start)``, so no
loop of states can farm it, and each step's shaping is bounded by how far one frame can move
the drone (|r| < 1 besides the +-10 at the end). ``phi`` pays for slowing down and levelling
off as the drone arrives, which the landing rule needs.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium.utils import seeding

WIDTH, HEIGHT = 800.0, 600.0
GRAVITY = 0.3
DRAG = 0.99
ANGULAR_DRAG = 0.95
MAIN_THRUST = 0.6
SIDE_THRUST = 0.3
MAX_FUEL = 1000.0
FUEL_MAIN, FUEL_SIDE = 2.0, 1.0
DRONE_WIDTH, DRONE_HEIGHT = 40.0, 20.0
PLATFORM_WIDTH, PLATFORM_HEIGHT = 100.0, 20.0
GROUND_Y = HEIGHT - 50.0
BOUNDS_MARGIN = 50.0
MAX_LANDING_SPEED = 3.0
MAX_LANDING_ANGLE = 20.0
# Integer draws, as the seed's np.random.randint(low, high) (high exclusive).
PLATFORM_X_RANGE = (100, 700)
PLATFORM_Y_RANGE = (100, 550)
SPAWN_X_RANGE = (100, 701)
SPAWN_Y_RANGE = (50, 251)
FIXED_SPAWN = (400.0, 100.0)
FIXED_PLATFORM = (400.0, 500.0)
MAX_STEPS = 500

LANDING_REWARD, FAILURE_REWARD, STEP_COST = 10.0, -10.0, 0.05
# The potential's scales: px of distance, px/frame of speed, deg of tilt per unit.
DISTANCE_SCALE, SPEED_SCALE, ANGLE_SCALE = 100.0, 5.0, 45.0

OBSERVATION_NAMES = (
    "x",
    "y",
    "vx",
    "vy",
    "angle",
    "angular_velocity",
    "fuel",
    "platform_x",
    "platform_y",
    "distance",
    "dx",
    "dy",
    "speed",
    "landed",
    "crashed",
)
# Every value stays well inside +-10: positions within the window's margin plus one frame,
# speeds below the terminal 29.7 px/frame (0.3 * 0.99 / 0.01), spin below 5.7 deg/frame.
OBSERVATION_SPACE = gym.spaces.Box(-10.0, 10.0, shape=(15,), dtype=np.float32)
ACTION_SPACE = gym.spaces.MultiBinary(3)

# The tasks, by name: seed 000's random platform with a random spawn (the harder task, the
# default) or with its fixed spawn at (400, 100). Options of DroneEnv and DroneVectorEnv.
VARIANTS: dict[str, dict[str, Any]] = {
    "random": {"random_spawn": True},
    "fixed-spawn": {"random_spawn": False},
}

# Why an episode ended, by code (0 = still flying).
REASONS = ("", "landed", "crashed", "out_of_fuel", "out_of_bounds", "time_limit")


class DroneBatch:
    """The state of ``n`` drones and their platforms, stepped together.

    Each drone draws its episodes from its own generator (``rngs[i]``), so drone ``i`` of a
    batch seeded ``s + i`` flies exactly as a lone drone seeded ``s + i``. With ``scalar=True``
    (one drone, the single env's fast path) every field is a Python number instead of an
    array: the same arithmetic, in the same order, through the same numpy ufuncs, without the
    per-call cost of tiny arrays.
    """

    FIELDS = ("x", "y", "vx", "vy", "angle", "omega", "fuel", "px", "py")

    def __init__(
        self,
        n: int,
        random_spawn: bool = True,
        random_platform: bool = True,
        max_steps: int = MAX_STEPS,
        scalar: bool = False,
    ) -> None:
        if n < 1 or max_steps < 1 or (scalar and n != 1):
            raise ValueError(f"need n >= 1 (1 if scalar) and max_steps >= 1, got {n}, {max_steps}")
        self.n, self.max_steps, self.scalar = n, max_steps, scalar
        self.random_spawn, self.random_platform = random_spawn, random_platform
        self.rngs = [seeding.np_random()[0] for _ in range(n)]
        for name in (*self.FIELDS, "sin", "cos", "potential"):
            setattr(self, name, 0.0 if scalar else np.zeros(n))
        self.steps = 0 if scalar else np.zeros(n, dtype=np.int64)
        self.reason = 0 if scalar else np.zeros(n, dtype=np.int64)
        self.main_fired = False if scalar else np.zeros(n, dtype=bool)

    def reset(self, indices: Sequence[int]) -> None:
        """Start new episodes for the drones at ``indices``, drawing from their generators."""
        for i in indices:
            rng = self.rngs[i]
            px, py = (
                (rng.integers(*PLATFORM_X_RANGE), rng.integers(*PLATFORM_Y_RANGE))
                if self.random_platform
                else FIXED_PLATFORM
            )
            x, y = (
                (rng.integers(*SPAWN_X_RANGE), rng.integers(*SPAWN_Y_RANGE))
                if self.random_spawn
                else FIXED_SPAWN
            )
            values = dict(x=x, y=y, vx=0, vy=0, angle=0, omega=0, fuel=MAX_FUEL, px=px, py=py)
            values.update(sin=0.0, cos=1.0, steps=0, reason=0, main_fired=False)
            for name, value in values.items():
                if self.scalar:
                    setattr(self, name, type(getattr(self, name))(value))
                else:
                    getattr(self, name)[i] = value
        if self.scalar:
            self.potential = self._potential(*self.bottom_centre(), self.speed())
        else:
            potential = self._potential(*self.bottom_centre(), self.speed())
            self.potential[indices] = potential[indices]

    def step(self, main: Any, left: Any, right: Any) -> tuple[Any, Any, Any]:
        """Advance every drone one frame with the thruster bits given (bools, or bool arrays);
        returns (reward, terminated, truncated)."""
        fuel = self.fuel
        fire = self.main_fired = main & (fuel > 0)
        # The body's up axis is (sin a, -cos a): sin and cos are the last frame's (see below).
        vx = self.vx + fire * (MAIN_THRUST * self.sin)
        vy = self.vy - fire * (MAIN_THRUST * self.cos)
        fuel = fuel - fire * FUEL_MAIN
        fire = left & (fuel > 0)
        omega = self.omega - fire * SIDE_THRUST
        fuel = fuel - fire * FUEL_SIDE
        fire = right & (fuel > 0)
        omega = omega + fire * SIDE_THRUST
        fuel = fuel - fire * FUEL_SIDE
        self.fuel = fuel = (fuel > 0) * fuel + 0.0  # at least 0 (and never -0.0)
        vy = vy + GRAVITY
        self.vx = vx = vx * DRAG
        self.vy = vy = vy * DRAG
        self.x = x = self.x + vx
        self.y = y = self.y + vy
        angle = self.angle + omega
        self.omega = omega * ANGULAR_DRAG
        # One frame turns by at most 5.7 deg, so one wrap is enough.
        self.angle = angle = angle - 360.0 * (angle > 180.0) + 360.0 * (angle < -180.0)
        rad = angle * (np.pi / 180.0)
        self.sin, self.cos = np.sin(rad), np.cos(rad)
        self.steps = self.steps + 1

        bx, by = self.bottom_centre()
        speed = self.speed()
        landed = (
            (abs(bx - self.px) <= PLATFORM_WIDTH / 2)
            & (abs(by - self.py) <= PLATFORM_HEIGHT / 2)
            & (speed <= MAX_LANDING_SPEED)
            & (abs(angle) <= MAX_LANDING_ANGLE)
        )
        out = (
            (x < -BOUNDS_MARGIN)
            | (x > WIDTH + BOUNDS_MARGIN)
            | (y < -BOUNDS_MARGIN)
            | (y > HEIGHT + BOUNDS_MARGIN)
        )
        # The first rule that matches names the ending: landed, crashed, out of fuel, out of
        # bounds (written so that it runs on bools and on bool arrays alike).
        reason = out * 4
        reason = reason + (fuel <= 0) * (3 - reason)
        reason = reason + (y > GROUND_Y) * (2 - reason)
        reason = reason + landed * (1 - reason)
        truncated = (reason == 0) & (self.steps >= self.max_steps)
        self.reason = reason + truncated * 5
        terminated = reason > 0
        potential = self._potential(bx, by, speed)
        reward = (
            potential
            - self.potential
            - STEP_COST
            + (reason == 1) * LANDING_REWARD
            + (reason > 1) * FAILURE_REWARD
        )
        self.potential = potential
        return reward, terminated, truncated

    def state(self, i: int = 0) -> dict[str, float]:
        """Drone ``i``'s fields (:attr:`FIELDS`) in the sim's units: px, px/frame, deg, fuel."""
        return {
            name: float(getattr(self, name) if self.scalar else getattr(self, name)[i])
            for name in self.FIELDS
        }

    def bottom_centre(self) -> tuple[Any, Any]:
        half = DRONE_HEIGHT / 2
        return self.x - half * self.sin, self.y + half * self.cos

    def speed(self) -> Any:
        return np.sqrt(self.vx * self.vx + self.vy * self.vy)

    def _potential(self, bx: Any, by: Any, speed: Any) -> Any:
        dx, dy = bx - self.px, by - self.py
        distance = np.sqrt(dx * dx + dy * dy)
        return -(distance / DISTANCE_SCALE + speed / SPEED_SCALE + abs(self.angle) / ANGLE_SCALE)

    def observations(self) -> np.ndarray:
        """The seed's 15 values per drone, float32: ``(n, 15)``, or ``(15,)`` if scalar."""
        dx, dy = self.px - self.x, self.py - self.y
        values = (
            self.x / WIDTH,
            self.y / HEIGHT,
            self.vx / 10.0,
            self.vy / 10.0,
            self.angle / 180.0,
            self.omega / 10.0,
            self.fuel / MAX_FUEL,
            self.px / WIDTH,
            self.py / HEIGHT,
            np.sqrt(dx * dx + dy * dy) / WIDTH,
            dx / WIDTH,
            dy / HEIGHT,
            self.speed() / 10.0,
            self.reason == 1,
            (self.reason > 1) & (self.reason < 5),
        )
        if self.scalar:
            return np.array(values, dtype=np.float32)
        return np.stack(values, axis=1, dtype=np.float32)


def check_actions(actions: Any, n: int) -> np.ndarray:
    """``actions`` as an ``(n, 3)`` array of thruster bits; ``ValueError`` for anything else."""
    message = f"actions must be {n} x 3 thruster bits (0 or 1), got {actions!r}"
    try:
        array = np.asarray(actions)
    except ValueError:  # ragged rows
        raise ValueError(message) from None
    if array.shape != (n, 3) or not ((array == 0) | (array == 1)).all():
        raise ValueError(message)
    return array


class DroneVectorEnv(gym.vector.VectorEnv):
    """``num_envs`` drones as one Gymnasium vector env with next-step autoreset: the step after
    an episode ends ignores that drone's action and returns its reset observation, reward 0.

    ``infos`` has ``is_success`` (landed) and ``reason`` (an index into :data:`REASONS`), each
    with its ``_`` mask of the drones whose episode ended on this step.
    """

    metadata = {  # noqa: RUF012  (Gymnasium's class attribute)
        "autoreset_mode": gym.vector.AutoresetMode.NEXT_STEP,
        "render_modes": [],
    }

    def __init__(self, num_envs: int = 1, **options: Any) -> None:
        self.num_envs = num_envs
        self.batch = DroneBatch(num_envs, **options)
        self.single_observation_space = OBSERVATION_SPACE
        self.single_action_space = ACTION_SPACE
        self.observation_space = gym.vector.utils.batch_space(OBSERVATION_SPACE, num_envs)
        self.action_space = gym.vector.utils.batch_space(ACTION_SPACE, num_envs)
        self._autoreset = np.zeros(num_envs, dtype=bool)
        self._all = np.arange(num_envs)

    def reset(
        self, *, seed: int | list[int | None] | None = None, options: dict[str, Any] | None = None
    ) -> tuple[np.ndarray, dict[str, Any]]:
        seeds = [seed + i for i in range(self.num_envs)] if isinstance(seed, int) else seed
        if seeds is not None:
            if len(seeds) != self.num_envs:
                raise ValueError(f"need {self.num_envs} seeds, got {len(seeds)}")
            for i, s in enumerate(seeds):
                if s is not None:
                    self.batch.rngs[i] = seeding.np_random(s)[0]
        self.batch.reset(self._all)
        self._autoreset[:] = False
        return self.batch.observations(), {}

    def step(
        self, actions: Any
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, dict[str, Any]]:
        bits = check_actions(actions, self.num_envs) != 0
        reward, terminated, truncated = self.batch.step(bits[:, 0], bits[:, 1], bits[:, 2])
        restart = np.flatnonzero(self._autoreset)
        if restart.size:
            self.batch.reset(restart)
            reward[restart] = 0.0
            terminated[restart] = truncated[restart] = False
        done = terminated | truncated
        self._autoreset = done
        infos = {
            "is_success": terminated & (self.batch.reason == 1),
            "_is_success": done,
            "reason": self.batch.reason.copy(),
            "_reason": done,
        }
        return self.batch.observations(), reward, terminated, truncated, infos


class DroneEnv(gym.Env):
    """One drone: the :class:`DroneBatch` of one, as a Gymnasium env.

    ``render_mode="rgb_array"`` draws frames without a window (:func:`render_frame`).
    ``info`` at the end of an episode has ``is_success`` (landed) and ``termination_reason`` or
    ``truncation_reason``.
    """

    metadata = {"render_modes": ["rgb_array"], "render_fps": 30}  # noqa: RUF012

    def __init__(self, render_mode: str | None = None, **options: Any) -> None:
        if render_mode not in (None, "rgb_array"):
            raise ValueError(f"render_mode must be None or 'rgb_array', got {render_mode!r}")
        self.render_mode = render_mode
        self.batch = DroneBatch(1, scalar=True, **options)
        self.observation_space = OBSERVATION_SPACE
        self.action_space = ACTION_SPACE

    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[np.ndarray, dict[str, Any]]:
        super().reset(seed=seed)
        self.batch.rngs[0] = self.np_random
        self.batch.reset((0,))
        return self.batch.observations(), {}

    def step(self, action: Any) -> tuple[np.ndarray, float, bool, bool, dict[str, Any]]:
        bits = np.asarray(action).tolist()
        if not (isinstance(bits, list) and len(bits) == 3 and all(b in (0, 1) for b in bits)):
            raise ValueError(f"an action is 3 thruster bits (0 or 1), got {bits}")
        batch = self.batch
        reward, terminated, truncated = batch.step(bits[0] != 0, bits[1] != 0, bits[2] != 0)
        info: dict[str, Any] = {}
        if terminated:
            info = {"is_success": batch.reason == 1, "termination_reason": REASONS[batch.reason]}
        elif truncated:
            info = {"is_success": False, "truncation_reason": REASONS[batch.reason]}
        return batch.observations(), float(reward), bool(terminated), bool(truncated), info

    def render(self) -> np.ndarray | None:
        return render_frame(self.batch) if self.render_mode == "rgb_array" else None

    def telemetry(self) -> dict[str, float]:
        """The drone's state in the sim's own units (px, px/frame, deg, fuel)."""
        return self.batch.state()


SKY, GROUND, PLATFORM, BODY, FLAME = (
    (135, 206, 235),
    (90, 160, 60),
    (60, 60, 60),
    (200, 40, 40),
    (255, 170, 0),
)


def render_frame(batch: DroneBatch, index: int = 0, scale: float = 0.5) -> np.ndarray:
    """Drone ``index`` of ``batch`` as an RGB frame, ``scale`` times the 800 x 600 world."""
    drone = batch.state(index)
    fired = batch.main_fired if batch.scalar else batch.main_fired[index]
    h, w = round(HEIGHT * scale), round(WIDTH * scale)
    frame = np.empty((h, w, 3), dtype=np.uint8)
    frame[:] = SKY
    frame[round(GROUND_Y * scale) :] = GROUND
    ys, xs = np.mgrid[0:h, 0:w]
    px, py = (xs + 0.5) / scale, (ys + 0.5) / scale  # pixel centres in world px
    platform = (np.abs(px - drone["px"]) <= PLATFORM_WIDTH / 2) & (
        np.abs(py - drone["py"]) <= PLATFORM_HEIGHT / 2
    )
    frame[platform] = PLATFORM
    rad = np.radians(drone["angle"])
    rx, ry = px - drone["x"], py - drone["y"]
    # Body coordinates: u along the body's right axis, v along its down axis.
    u, v = rx * np.cos(rad) + ry * np.sin(rad), -rx * np.sin(rad) + ry * np.cos(rad)
    frame[(np.abs(u) <= DRONE_WIDTH / 2) & (np.abs(v) <= DRONE_HEIGHT / 2)] = BODY
    if fired:
        below = v - DRONE_HEIGHT / 2
        frame[(np.abs(u) <= 6 - below / 2) & (below > 0) & (below <= 12)] = FLAME
    return frame
