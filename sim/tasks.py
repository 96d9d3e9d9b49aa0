"""What the C172 is asked to do: targets, initial conditions, weather, reward and limits.

Every task is one frozen :class:`C172Task` built from small typed dataclasses. Named presets live
in :data:`TASKS`; :func:`make_task` takes a preset (or a task) and overrides, nested as plain
dicts, so the same call serves Python users, ``gymnasium.make`` keyword arguments and, later, JSON
options arriving over the bus::

    make_task("hold", weather={"turbulence": "moderate", "wind_speed_kts": 15})

Bad input (an unknown key, a wrong type, NaN or a value out of range) raises ``ValueError``.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any, Literal, get_args

from sim.units import FPS_PER_KT

Turbulence = Literal["none", "light", "moderate", "severe", "extreme"]
TURBULENCE_LEVELS: tuple[str, ...] = get_args(Turbulence)


def is_finite_number(value: Any) -> bool:
    """An int or float (not a bool) that is neither NaN nor infinite."""
    return not isinstance(value, bool) and isinstance(value, int | float) and math.isfinite(value)


def _check_range(obj: Any, name: str, low: float, high: float) -> None:
    """Require field ``name`` (a number, or a tuple of numbers) to be finite and in [low, high]."""
    value = getattr(obj, name)
    for v in value if isinstance(value, tuple) else (value,):
        if not is_finite_number(v):
            raise ValueError(f"{type(obj).__name__}.{name} must be finite numbers, got {value!r}")
        if not low <= v <= high:
            raise ValueError(
                f"{type(obj).__name__}.{name} must lie in [{low}, {high}], got {value!r}"
            )


def _check_interval(obj: Any, name: str, low: float, high: float) -> None:
    """Require field ``name`` to be a ``(min, max)`` pair inside [low, high]."""
    value = getattr(obj, name)
    if not isinstance(value, tuple) or len(value) != 2:
        raise ValueError(f"{type(obj).__name__}.{name} must be a (min, max) pair, got {value!r}")
    _check_range(obj, name, low, high)
    if value[0] > value[1]:
        raise ValueError(f"{type(obj).__name__}.{name} must be a (min, max) pair, got {value!r}")


@dataclass(frozen=True)
class Target:
    """The commanded heading (degrees true) and altitude (feet above mean sea level)."""

    heading_deg: float = 164.0
    altitude_ft: float = 6000.0

    def __post_init__(self) -> None:
        _check_range(self, "heading_deg", 0.0, 360.0)
        _check_range(self, "altitude_ft", 0.0, 20_000.0)


@dataclass(frozen=True)
class Bands:
    """Tolerances for "on target": the seed paper's +-15 deg heading and +-10 ft altitude."""

    heading_deg: float = 15.0
    altitude_ft: float = 10.0

    def __post_init__(self) -> None:
        _check_range(self, "heading_deg", 0.0, 180.0)
        _check_range(self, "altitude_ft", 0.0, 10_000.0)


@dataclass(frozen=True)
class InitialConditions:
    """Where an episode starts, relative to the first target, with seeded uniform jitter.

    Each ``*_jitter`` value ``j`` draws uniformly from ``[-j, +j]`` around its base. The flight
    path starts level: the air-relative velocity is horizontal along the heading, so the initial
    angle of attack equals the initial pitch. ``trim=True`` runs JSBSim's full trim after the
    reset and moves the trimmed stick positions onto the trim tabs, so zero stick holds trimmed
    flight. ``info["trimmed"]`` says whether the trim converged and, if it did,
    ``info["trim_throttle"]`` holds the trimmed throttle in action units.
    ``terrain_elevation_ft`` is the ground's elevation (MSL), flat under the whole flight: the
    floor (:class:`Limits`), ``altitude_agl_ft`` and the turbulence's height stand on it. The
    start's KSEA field is 433 ft (FAA airport data); sea level is the default, where every
    figure in ``docs/`` was flown.
    """

    altitude_offset_ft: float = 0.0
    altitude_jitter_ft: float = 0.0
    heading_offset_deg: float = 0.0
    heading_jitter_deg: float = 0.0
    airspeed_kcas: float = 100.0
    airspeed_jitter_kts: float = 0.0
    roll_deg: float = 0.0
    roll_jitter_deg: float = 0.0
    pitch_deg: float = 2.0
    pitch_jitter_deg: float = 0.0
    latitude_deg: float = 47.4498
    longitude_deg: float = -122.3118
    trim: bool = False
    terrain_elevation_ft: float = 0.0

    def __post_init__(self) -> None:
        _check_range(self, "altitude_offset_ft", -5000.0, 5000.0)
        _check_range(self, "altitude_jitter_ft", 0.0, 5000.0)
        _check_range(self, "heading_offset_deg", -180.0, 180.0)
        _check_range(self, "heading_jitter_deg", 0.0, 180.0)
        _check_range(self, "airspeed_kcas", 50.0, 160.0)
        _check_range(self, "airspeed_jitter_kts", 0.0, 40.0)
        _check_range(self, "roll_deg", -60.0, 60.0)
        _check_range(self, "pitch_deg", -20.0, 20.0)
        _check_range(self, "roll_jitter_deg", 0.0, 30.0)
        _check_range(self, "pitch_jitter_deg", 0.0, 10.0)
        _check_range(self, "latitude_deg", -89.0, 89.0)
        _check_range(self, "longitude_deg", -180.0, 180.0)
        _check_range(self, "terrain_elevation_ft", -1500.0, 15_000.0)
        if not isinstance(self.trim, bool):
            raise ValueError(f"InitialConditions.trim must be a bool, got {self.trim!r}")


@dataclass(frozen=True)
class TargetSteps:
    """New targets commanded during an episode, ``count`` of them, roughly evenly spaced.

    Change ``k`` (0-based) comes at ``(k + 1 + u) * T / (count + 1)`` seconds with
    ``u ~ U(-0.25, 0.25)`` and episode length ``T``. Each change turns the heading by a random
    amount in ``heading_change_deg`` (random sign) and moves the altitude by a random amount in
    ``altitude_change_ft`` (random sign, reversed where it would leave ``altitude_limits_ft``).
    """

    count: int = 0
    heading_change_deg: tuple[float, float] = (10.0, 180.0)
    altitude_change_ft: tuple[float, float] = (200.0, 2000.0)
    altitude_limits_ft: tuple[float, float] = (3000.0, 9000.0)

    def __post_init__(self) -> None:
        if isinstance(self.count, bool) or not isinstance(self.count, int):
            raise ValueError(f"TargetSteps.count must be an int, got {self.count!r}")
        _check_range(self, "count", 0, 1000)
        _check_interval(self, "heading_change_deg", 0.0, 180.0)
        _check_interval(self, "altitude_change_ft", 0.0, 10_000.0)
        _check_interval(self, "altitude_limits_ft", 500.0, 20_000.0)


@dataclass(frozen=True)
class Microburst:
    """An axisymmetric microburst centred on the first target's track, ``distance_ft`` ahead of
    the start; ``downdraft_fps == outflow_kts == 0`` (the default) is none.

    The wind it adds at horizontal distance ``r`` from its centre is Vicroy's analytical shape
    (NASA TM-104053, 1991, with its shaping exponent 2) at one height: a downdraft
    ``w(r) = W exp(-(r/R)^2)`` and a radial outflow ``u(r) = k U (R/r) (1 - exp(-(r/R)^2))``,
    with ``k`` such that the outflow peaks at ``U`` (at ``r = 1.12 R``). Crossing the centre,
    the wind thus turns from a headwind of ``U`` to a tailwind of ``U``.
    """

    downdraft_fps: float = 0.0
    outflow_kts: float = 0.0
    radius_ft: float = 3000.0
    distance_ft: float = 15_000.0

    def __post_init__(self) -> None:
        _check_range(self, "downdraft_fps", 0.0, 100.0)
        _check_range(self, "outflow_kts", 0.0, 60.0)
        _check_range(self, "radius_ft", 100.0, 50_000.0)
        _check_range(self, "distance_ft", 0.0, 500_000.0)

    @property
    def active(self) -> bool:
        return self.downdraft_fps > 0.0 or self.outflow_kts > 0.0

    def wind_fps(self, north_ft: float, east_ft: float) -> tuple[float, float, float]:
        """The wind (north, east, down; ft/s) at ``north_ft``, ``east_ft`` from the centre."""
        r = math.hypot(north_ft, east_ft)
        x2 = (r / self.radius_ft) ** 2
        down = self.downdraft_fps * math.exp(-x2)
        if r < 1e-9:
            return 0.0, 0.0, down
        outflow = _VICROY_PEAK * self.outflow_kts * FPS_PER_KT * (self.radius_ft / r)
        outflow *= 1.0 - math.exp(-x2)
        return outflow * north_ft / r, outflow * east_ft / r, down


# 1 / max over x of (1 - exp(-x^2)) / x, reached at x = 1.1209.
_VICROY_PEAK = 1.0 / 0.6381726863


@dataclass(frozen=True)
class Weather:
    """Steady wind plus JSBSim's MIL-F-8785C / MIL-HDBK-1797 ("Milspec") turbulence, and a
    microburst. The levels are JSBSim's probability-of-exceedance curves (FGWinds.h and
    MIL-F-8785C figure 7): light 1e-2, moderate 1e-3, severe 1e-5 and extreme 1e-6."""

    wind_speed_kts: float = 0.0
    wind_from_deg: float = 270.0
    turbulence: Turbulence = "none"
    microburst: Microburst = field(default_factory=Microburst)

    def __post_init__(self) -> None:
        _check_range(self, "wind_speed_kts", 0.0, 60.0)
        _check_range(self, "wind_from_deg", 0.0, 360.0)
        if self.turbulence not in TURBULENCE_LEVELS:
            raise ValueError(
                f"Weather.turbulence must be one of {TURBULENCE_LEVELS}, got {self.turbulence!r}"
            )


@dataclass(frozen=True)
class Airframe:
    """An off-nominal aircraft; the defaults are the c172p as loaded (1,880 lb, CG 42.1 in).

    * ``elevator_effectiveness``, ``aileron_effectiveness``: the fraction of the commanded
      deflection the surface reaches (icing, a jammed tab); the trim tabs are not scaled.
    * ``power_fraction``: the engine's power at every throttle, as a fraction of its own
      (JSBSim's piston model scales it with the volumetric efficiency).
    * ``weight_lbs``, ``cg_x_in``: the gross weight and the CG's arm (inches aft of the
      datum, the firewall, as in the POH) that ballast at the baggage point mass reaches;
      ``None`` keeps the loaded value. Both may only add weight.
    """

    elevator_effectiveness: float = 1.0
    aileron_effectiveness: float = 1.0
    power_fraction: float = 1.0
    weight_lbs: float | None = None
    cg_x_in: float | None = None

    def __post_init__(self) -> None:
        _check_range(self, "elevator_effectiveness", 0.05, 1.0)
        _check_range(self, "aileron_effectiveness", 0.05, 1.0)
        _check_range(self, "power_fraction", 0.1, 1.0)
        if self.weight_lbs is not None:
            _check_range(self, "weight_lbs", 1000.0, 4000.0)
        if self.cg_x_in is not None:
            _check_range(self, "cg_x_in", 20.0, 60.0)


@dataclass(frozen=True)
class Sensors:
    """What the policy sees: the observation with noise and delay (the reward, the failure
    checks and the figures use the true state, given in ``info["true_observation"]``).

    ``noise`` scales the per-column standard deviations of :data:`sim.c172.SENSOR_NOISE_STD`
    (0: none, 1: the sensor model documented there); ``delay_steps`` returns the observation
    of that many agent steps ago (the first one repeated at an episode's start).
    """

    noise: float = 0.0
    delay_steps: int = 0

    def __post_init__(self) -> None:
        _check_range(self, "noise", 0.0, 10.0)
        if isinstance(self.delay_steps, bool) or not isinstance(self.delay_steps, int):
            raise ValueError(f"Sensors.delay_steps must be an int, got {self.delay_steps!r}")
        _check_range(self, "delay_steps", 0, 50)

    @property
    def active(self) -> bool:
        return self.noise > 0.0 or self.delay_steps > 0


@dataclass(frozen=True)
class RewardConfig:
    """Weights and scales of the bounded per-step reward (see :func:`reward`)."""

    altitude_weight: float = 0.5
    heading_weight: float = 0.5
    altitude_scale_ft: float = 100.0
    heading_scale_deg: float = 20.0
    failure_reward: float = -1.0

    def __post_init__(self) -> None:
        _check_range(self, "altitude_weight", 0.0, 1.0)
        _check_range(self, "heading_weight", 0.0, 1.0)
        if self.altitude_weight + self.heading_weight > 1.0:
            raise ValueError("RewardConfig weights must sum to at most 1")
        _check_range(self, "altitude_scale_ft", 1e-3, 1e5)
        _check_range(self, "heading_scale_deg", 1e-3, 180.0)
        _check_range(self, "failure_reward", -1.0, 0.0)


@dataclass(frozen=True)
class Limits:
    """When an episode fails: below the floor, on the ground, or beyond the attitude limits."""

    floor_agl_ft: float = 100.0
    max_roll_deg: float = 90.0
    max_pitch_deg: float = 45.0

    def __post_init__(self) -> None:
        _check_range(self, "floor_agl_ft", 0.0, 10_000.0)
        _check_range(self, "max_roll_deg", 10.0, 180.0)
        _check_range(self, "max_pitch_deg", 10.0, 90.0)


@dataclass(frozen=True)
class Randomization:
    """Domain randomisation, for training: each factor of an episode is off-nominal with
    probability ``factor_probability``, then drawn uniformly from its range (``turbulence`` from
    its levels, the wind from any direction, the delay from ``0..delay_steps``), from the env's
    own generator before the start's draws; the task's own values fly otherwise. A CG is drawn
    only at ``cg_min_weight_lbs`` or more (less ballast would sit at absurd arms).
    ``factor_probability = 0`` (the default) draws nothing."""

    factor_probability: float = 0.0
    turbulence: tuple[Turbulence, ...] = ("light", "moderate", "severe")
    wind_speed_kts: tuple[float, float] = (5.0, 30.0)
    downdraft_fps: tuple[float, float] = (4.0, 15.0)
    outflow_kts: tuple[float, float] = (5.0, 20.0)
    elevator_effectiveness: tuple[float, float] = (0.3, 1.0)
    aileron_effectiveness: tuple[float, float] = (0.4, 1.0)
    power_fraction: tuple[float, float] = (0.6, 1.0)
    weight_lbs: tuple[float, float] = (1900.0, 2400.0)
    cg_x_in: tuple[float, float] = (38.5, 47.3)
    cg_min_weight_lbs: float = 2200.0
    sensor_noise: tuple[float, float] = (0.5, 1.5)
    delay_steps: int = 2

    def __post_init__(self) -> None:
        _check_range(self, "factor_probability", 0.0, 1.0)
        if not self.turbulence or any(t not in TURBULENCE_LEVELS for t in self.turbulence):
            raise ValueError(
                f"Randomization.turbulence must be levels of {TURBULENCE_LEVELS}, "
                f"got {self.turbulence!r}"
            )
        _check_interval(self, "wind_speed_kts", 0.0, 60.0)
        _check_interval(self, "downdraft_fps", 0.0, 100.0)
        _check_interval(self, "outflow_kts", 0.0, 60.0)
        _check_interval(self, "elevator_effectiveness", 0.05, 1.0)
        _check_interval(self, "aileron_effectiveness", 0.05, 1.0)
        _check_interval(self, "power_fraction", 0.1, 1.0)
        _check_interval(self, "weight_lbs", 1000.0, 4000.0)
        _check_interval(self, "cg_x_in", 20.0, 60.0)
        _check_range(self, "cg_min_weight_lbs", 1000.0, 4000.0)
        _check_interval(self, "sensor_noise", 0.0, 10.0)
        if isinstance(self.delay_steps, bool) or not isinstance(self.delay_steps, int):
            raise ValueError(f"Randomization.delay_steps must be an int, got {self.delay_steps!r}")
        _check_range(self, "delay_steps", 0, 50)


@dataclass(frozen=True)
class C172Task:
    """A whole C172 task. ``episode_s`` is a time limit: reaching it truncates, never terminates."""

    target: Target = field(default_factory=Target)
    bands: Bands = field(default_factory=Bands)
    initial: InitialConditions = field(default_factory=InitialConditions)
    target_steps: TargetSteps = field(default_factory=TargetSteps)
    weather: Weather = field(default_factory=Weather)
    reward: RewardConfig = field(default_factory=RewardConfig)
    limits: Limits = field(default_factory=Limits)
    airframe: Airframe = field(default_factory=Airframe)
    sensors: Sensors = field(default_factory=Sensors)
    randomization: Randomization = field(default_factory=Randomization)
    episode_s: float = 300.0
    agent_hz: float = 10.0
    sim_hz: float = 120.0

    def __post_init__(self) -> None:
        _check_range(self, "episode_s", 0.1, 86_400.0)
        _check_range(self, "agent_hz", 0.1, 1000.0)
        _check_range(self, "sim_hz", 10.0, 2000.0)
        ratio = self.sim_hz / self.agent_hz
        if abs(ratio - round(ratio)) > 1e-9 or round(ratio) < 1:
            raise ValueError(
                f"sim_hz ({self.sim_hz}) must be a whole multiple of agent_hz ({self.agent_hz})"
            )

    @property
    def substeps(self) -> int:
        """JSBSim integration steps per agent step."""
        return round(self.sim_hz / self.agent_hz)

    @property
    def max_steps(self) -> int:
        """Agent steps before the time limit truncates the episode."""
        return max(1, round(self.episode_s * self.agent_hz))


# The seed task's start: random offsets of +-300 ft and +-45 deg, with some speed and attitude.
_SEED_TASK_START = InitialConditions(
    altitude_jitter_ft=300.0,
    heading_jitter_deg=45.0,
    airspeed_jitter_kts=10.0,
    roll_jitter_deg=5.0,
    pitch_jitter_deg=2.0,
)

# S3's weather: moderate Milspec turbulence with a 15 kt wind.
_S3_WEATHER = Weather(wind_speed_kts=15.0, turbulence="moderate")

TASKS: dict[str, C172Task] = {
    # The seed paper's task: hold 164 deg / 6000 ft, from random offsets, calm air.
    "hold": C172Task(initial=_SEED_TASK_START),
    # The same target from a clean, trimmed start on target.
    "hold-trimmed": C172Task(initial=InitialConditions(pitch_deg=0.0, trim=True), episode_s=180.0),
    # Eight commanded changes in ten minutes, calm air.
    "steps": C172Task(
        initial=InitialConditions(altitude_jitter_ft=300.0, heading_jitter_deg=45.0),
        target_steps=TargetSteps(count=8),
        episode_s=600.0,
    ),
    # The same in moderate turbulence with a 15 kt wind.
    "steps-turbulent": C172Task(
        initial=InitialConditions(altitude_jitter_ft=300.0, heading_jitter_deg=45.0),
        target_steps=TargetSteps(count=8),
        weather=_S3_WEATHER,
        episode_s=600.0,
    ),
    # The seed task in one-minute episodes: more starts per step of experience, for learning.
    "hold-short": C172Task(initial=_SEED_TASK_START, episode_s=60.0),
    # Three target steps in four-minute episodes from the seed task's start, for learning.
    "steps-short": C172Task(
        initial=_SEED_TASK_START, target_steps=TargetSteps(count=3), episode_s=240.0
    ),
    # The same in S3's weather, for learning to fly through gusts.
    "steps-short-turbulent": C172Task(
        initial=_SEED_TASK_START,
        target_steps=TargetSteps(count=3),
        weather=_S3_WEATHER,
        episode_s=240.0,
    ),
}


# The robustness suite: the seed task's start and target, five minutes, with one off-nominal
# factor each. The sources of each strength:
ROBUST_TASKS: dict[str, C172Task] = {
    # JSBSim's Milspec turbulence at its "severe" curve (probability of exceedance 1e-5,
    # MIL-F-8785C fig. 7; FGWinds.h's reference values) in a 25 kt wind.
    "turbulence-severe": C172Task(
        initial=_SEED_TASK_START, weather=Weather(wind_speed_kts=25.0, turbulence="severe")
    ),
    # The milspec's last curve (1e-6, "extreme", severity 7) in a 30 kt wind.
    "turbulence-extreme": C172Task(
        initial=_SEED_TASK_START, weather=Weather(wind_speed_kts=30.0, turbulence="extreme")
    ),
    # A microburst on the track about 80 s after the start: a 30 kt head-to-tail change and a
    # 720 fpm downdraft across 6,000 ft, inside the AIM's envelope (7-1-24: under a mile across,
    # downdrafts to 6,000 fpm, shear to 90 kt). Its F-factor averaged over 1 km peaks at 0.125,
    # above the 0.105 at which airborne wind-shear warning systems alert (FAA AC 25-12); the
    # c172p's excess climb at 100 KCAS is about 0.07.
    "microburst": C172Task(
        initial=_SEED_TASK_START,
        weather=Weather(
            microburst=Microburst(downdraft_fps=12.0, outflow_kts=15.0, radius_ft=3000.0)
        ),
    ),
    # Reduced authority, as LMXIX/cessna172-RL-control's 40 % elevator: icing or a jammed tab.
    "elevator-40": C172Task(
        initial=_SEED_TASK_START, airframe=Airframe(elevator_effectiveness=0.4)
    ),
    "aileron-50": C172Task(initial=_SEED_TASK_START, airframe=Airframe(aileron_effectiveness=0.5)),
    # +20 % over the weight flown (1,880 lb), the CG where it is.
    "heavy": C172Task(initial=_SEED_TASK_START, airframe=Airframe(weight_lbs=2256.0)),
    # The Cessna 172P Information Manual's CG limits at its 2,400 lb maximum (normal category):
    # forward 38.5 in aft of the datum, aft 47.3 in.
    "cg-forward": C172Task(
        initial=_SEED_TASK_START, airframe=Airframe(weight_lbs=2400.0, cg_x_in=38.5)
    ),
    "cg-aft": C172Task(
        initial=_SEED_TASK_START, airframe=Airframe(weight_lbs=2400.0, cg_x_in=47.3)
    ),
    # An engine giving 70 % of its full-throttle power.
    "power-70": C172Task(initial=_SEED_TASK_START, airframe=Airframe(power_fraction=0.7)),
    # Sensor noise at the levels of sim.c172.SENSOR_NOISE_STD, and two steps (0.2 s) of delay.
    "sensors": C172Task(initial=_SEED_TASK_START, sensors=Sensors(noise=1.0, delay_steps=2)),
    # Larger and faster target changes than S2's: 12 in 10 minutes, heading 45-180 deg and
    # altitude 1,000-2,500 ft each, between 2,000 and 10,000 ft.
    "targets-unseen": C172Task(
        initial=InitialConditions(altitude_jitter_ft=300.0, heading_jitter_deg=45.0),
        target_steps=TargetSteps(
            count=12,
            heading_change_deg=(45.0, 180.0),
            altitude_change_ft=(1000.0, 2500.0),
            altitude_limits_ft=(2000.0, 10_000.0),
        ),
        episode_s=600.0,
    ),
}
TASKS.update({f"robust-{name}": task for name, task in ROBUST_TASKS.items()})
# For learning to fly the robustness suite: steps-short with every factor off-nominal in half
# of the episodes (the suite's own scenarios are flown on its evaluation seeds only).
TASKS["steps-short-randomized"] = dataclasses.replace(
    TASKS["steps-short"], randomization=Randomization(factor_probability=0.5)
)


def replace_nested(obj: Any, overrides: Mapping[str, Any]) -> Any:
    """Return a copy of dataclass ``obj`` with ``overrides`` applied, recursing into dicts.

    A nested dataclass field takes either an instance or a dict of its own fields. Lists are
    accepted where a tuple is expected (JSON has no tuples). Unknown keys raise ``ValueError``.
    """
    if not isinstance(overrides, Mapping):
        raise ValueError(f"{type(obj).__name__} options must be a mapping, got {overrides!r}")
    names = {f.name for f in dataclasses.fields(obj)}
    changes: dict[str, Any] = {}
    for key, value in overrides.items():
        if key not in names:
            raise ValueError(
                f"unknown option {key!r} for {type(obj).__name__}; expected one of {sorted(names)}"
            )
        current = getattr(obj, key)
        if dataclasses.is_dataclass(current) and isinstance(value, Mapping):
            value = replace_nested(current, value)
        elif dataclasses.is_dataclass(current) and not isinstance(value, type(current)):
            raise ValueError(
                f"{type(obj).__name__}.{key} must be a {type(current).__name__} or a dict"
            )
        elif isinstance(current, tuple) and isinstance(value, list):
            value = tuple(value)
        changes[key] = value
    try:
        return dataclasses.replace(obj, **changes)
    except TypeError as exc:  # e.g. comparing a str with a float inside a range check
        raise ValueError(
            f"invalid {type(obj).__name__} options {dict(overrides)!r}: {exc}"
        ) from exc


def make_task(task: str | C172Task = "hold", **overrides: Any) -> C172Task:
    """A preset from :data:`TASKS` (or a given task) with nested ``overrides`` applied."""
    if isinstance(task, str):
        if task not in TASKS:
            raise ValueError(f"unknown task {task!r}; expected one of {sorted(TASKS)}")
        task = TASKS[task]
    elif not isinstance(task, C172Task):
        raise ValueError(f"task must be a preset name or a C172Task, got {task!r}")
    return replace_nested(task, overrides) if overrides else task


def wrap_degrees(angle: float) -> float:
    """Wrap an angle in degrees to [-180, 180)."""
    return (angle + 180.0) % 360.0 - 180.0


def reward(altitude_error_ft: float, heading_error_deg: float, config: RewardConfig) -> float:
    """Bounded per-step reward for a flying (not failed) aircraft.

    ``r = w_h * exp(-|e_h| / s_h) + w_psi * exp(-|e_psi| / s_psi)``

    with altitude error ``e_h`` (ft), heading error ``e_psi`` (deg), weights ``w`` and scales
    ``s`` from ``config``. Each term decays from its weight at zero error towards 0, so
    ``0 <= r <= w_h + w_psi <= 1``: no unbounded logarithms, and a large error cannot swamp the
    return. A failed step (crash, loss of control, non-finite state) instead earns
    ``config.failure_reward`` in ``[-1, 0]``, so every step's reward lies in ``[-1, 1]``.
    """
    return config.altitude_weight * math.exp(
        -abs(altitude_error_ft) / config.altitude_scale_ft
    ) + config.heading_weight * math.exp(-abs(heading_error_deg) / config.heading_scale_deg)
