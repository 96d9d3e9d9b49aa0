"""The Cessna 172 (JSBSim ``c172p``) as a Gymnasium env: 11 states out, 4 controls in.

Observation: ``Box(11,)`` float32, in this order (the X-Plane gym env's intent, with its
off-by-one fixed: the three velocities really are the local north, east and down velocities):

====  ======================  ======  =====================================================
 idx  name                    unit    meaning
====  ======================  ======  =====================================================
  0   roll_rate               deg/s   body roll rate P, positive right wing down
  1   pitch_rate              deg/s   body pitch rate Q, positive nose up
  2   yaw_rate                deg/s   body yaw rate R, positive nose right
  3   altitude                ft      altitude above mean sea level
  4   pitch                   deg     pitch attitude theta, positive nose up
  5   roll                    deg     roll attitude phi, positive right wing down
  6   velocity_north          ft/s    local (NED) velocity, north
  7   velocity_east           ft/s    local (NED) velocity, east
  8   velocity_down           ft/s    local (NED) velocity, down (climbing is negative)
  9   altitude_error          ft      target altitude - altitude (positive: climb needed)
 10   heading_error           deg     target heading - true heading, wrapped to [-180, 180)
                                      (positive: turn right)
====  ======================  ======  =====================================================

The target enters through the two error terms, so one policy can fly any target.

Action: ``Box(-1, 1, (4,))`` float32, the seed's order, in pilot conventions:

====  ==================  =====================================================================
 idx  control             mapping onto JSBSim
====  ==================  =====================================================================
  0   lateral stick       aileron, +1 = full right roll  -> ``fcs/aileron-cmd-norm = a``
  1   longitudinal stick  elevator, +1 = full aft (nose up) -> ``fcs/elevator-cmd-norm = -a``
  2   rudder pedals       rudder, +1 = full right (nose right) -> ``fcs/rudder-cmd-norm = -a``
  3   throttle            -1 = idle, +1 = full -> ``fcs/throttle-cmd-norm = (a + 1) / 2``
====  ==================  =====================================================================

Out-of-range actions are clipped to [-1, 1]; NaN, Inf or a wrong shape raise ``ValueError``
before the aircraft moves. The aircraft only moves inside :meth:`C172Env.step`: each step runs
``sim_hz / agent_hz`` JSBSim integration steps (default 120 Hz / 10 Hz = 12) and nothing
happens between steps. Reset reloads the initial conditions into the same JSBSim model.

Episodes terminate on failure (``info["termination_reason"]``: ``"altitude_floor"``,
``"ground_contact"``, ``"loss_of_control"`` or ``"non_finite_state"``) and are truncated, never
terminated, at the task's time limit (``info["truncation_reason"] = "time_limit"``).
"""

from __future__ import annotations

import dataclasses
import math
from collections import deque
from collections.abc import Mapping
from typing import Any

import gymnasium as gym
import numpy as np

from sim.fdm import FlightDynamics, InitialState
from sim.tasks import (
    Airframe,
    C172Task,
    Target,
    is_finite_number,
    make_task,
    replace_nested,
    reward,
    wrap_degrees,
)
from sim.units import FPS_PER_KT, M_PER_FT, north_east_m

OBSERVATION_FIELDS: tuple[str, ...] = (
    "roll_rate",
    "pitch_rate",
    "yaw_rate",
    "altitude",
    "pitch",
    "roll",
    "velocity_north",
    "velocity_east",
    "velocity_down",
    "altitude_error",
    "heading_error",
)
OBSERVATION_INDEX: dict[str, int] = {name: i for i, name in enumerate(OBSERVATION_FIELDS)}
ACTION_FIELDS: tuple[str, ...] = ("aileron", "elevator", "rudder", "throttle")
AIRCRAFT: tuple[str, ...] = ("c172p", "c172x")
# A pose's velocity (ground-relative, ft/s) and rotation (body rates, deg/s): telemetry's names.
VELOCITY_FIELDS = ("velocity_north_fps", "velocity_east_fps", "velocity_down_fps")
BODY_RATE_FIELDS = ("roll_rate_dps", "pitch_rate_dps", "yaw_rate_dps")
POSE_FIELDS: tuple[str, ...] = (
    "latitude_deg",
    "longitude_deg",
    "altitude_ft",
    "heading_deg",
    "pitch_deg",
    "roll_deg",
    "airspeed_kcas",
    *VELOCITY_FIELDS,
    *BODY_RATE_FIELDS,
)

# JSBSim properties behind the controls (in ACTION_FIELDS order) and the observation.
CONTROL_PROPERTIES: tuple[str, ...] = (
    "fcs/aileron-cmd-norm",
    "fcs/elevator-cmd-norm",
    "fcs/rudder-cmd-norm",
    "fcs/throttle-cmd-norm",
)
STATE_PROPERTIES: tuple[str, ...] = (
    "velocities/p-rad_sec",
    "velocities/q-rad_sec",
    "velocities/r-rad_sec",
    "position/h-sl-ft",
    "attitude/theta-rad",
    "attitude/phi-rad",
    "velocities/v-north-fps",
    "velocities/v-east-fps",
    "velocities/v-down-fps",
    "attitude/psi-rad",
)
FAILURE_PROPERTIES: tuple[str, ...] = ("gear/wow", "position/h-agl-ft")
# The properties behind :meth:`C172Env.telemetry`, in the order it unpacks them.
TELEMETRY_PROPERTIES: tuple[str, ...] = (
    "simulation/sim-time-sec",
    "position/lat-geod-deg",
    "position/long-gc-deg",
    "position/h-sl-ft",
    "position/h-agl-ft",
    "attitude/psi-deg",
    "attitude/theta-deg",
    "attitude/phi-deg",
    "velocities/p-rad_sec",
    "velocities/q-rad_sec",
    "velocities/r-rad_sec",
    "velocities/vc-kts",
    "velocities/vtrue-kts",
    "velocities/vg-fps",
    "velocities/h-dot-fps",
    "velocities/v-north-fps",
    "velocities/v-east-fps",
    "velocities/v-down-fps",
    "forces/load-factor",
    "aero/alpha-deg",
    "aero/beta-deg",
    "fcs/left-aileron-pos-deg",
    "fcs/elevator-pos-deg",
    "fcs/rudder-pos-deg",
    "fcs/throttle-pos-norm",
    "propulsion/engine/engine-rpm",
    "gear/wow",
    *CONTROL_PROPERTIES[:3],  # the commands flying the aircraft, whoever gave them
)

# The sensor model of ``Sensors(noise=1)``: one standard deviation per observation column
# (columns 9 and 10 follow the altitude's and a heading's noise), after Beard & McLain, "Small
# Unmanned Aircraft" (2012), ch. 7: rate gyros 0.13 deg/s, a static-pressure altimeter 0.01 kPa
# (2.8 ft), GNSS velocity 0.05 m/s (0.16 ft/s); attitude 0.5 deg and heading 1 deg as an AHRS
# estimates them.
SENSOR_NOISE_STD = np.array([0.13, 0.13, 0.13, 2.8, 0.5, 0.5, 0.16, 0.16, 0.16], dtype=np.float64)
HEADING_NOISE_STD_DEG = 1.0

_OBS_LIMIT = np.array(
    [720.0, 720.0, 720.0, 60_000.0, 90.0, 180.0, 1000.0, 1000.0, 1000.0, 60_000.0, 180.0],
    dtype=np.float32,
)
_RAD2DEG = 180.0 / math.pi
# Reset options that may change per episode; the rates fix what one observation means.
_EPISODE_OPTIONS = frozenset(
    {
        "target", "bands", "initial", "target_steps", "weather", "reward", "limits",
        "airframe", "sensors", "episode_s",
    }
)  # fmt: skip


def action_to_controls(action: Any) -> tuple[float, float, float, float]:
    """Validate an action and map it to JSBSim's aileron, elevator, rudder and throttle commands.

    Raises ``ValueError`` for a wrong shape or a non-finite value; clips the rest to [-1, 1].
    """
    if type(action) is not np.ndarray or action.dtype.kind != "f":
        try:
            action = np.asarray(action, dtype=np.float64)
        except (TypeError, ValueError) as exc:
            raise ValueError(f"action must be 4 numbers, got {action!r}") from exc
    if action.shape != (4,):
        raise ValueError(f"action must have shape (4,), got shape {action.shape}")
    ail, ele, rud, thr = action.tolist()
    # Every step passes here: one isfinite on the sum (a NaN or an infinity makes it
    # non-finite), and the values only looked at one by one when it is not.
    if not math.isfinite(ail + ele + rud + thr) and not all(
        map(math.isfinite, (ail, ele, rud, thr))
    ):
        raise ValueError(f"action must be finite, got {[ail, ele, rud, thr]}")
    ail = -1.0 if ail < -1.0 else 1.0 if ail > 1.0 else ail
    ele = -1.0 if ele < -1.0 else 1.0 if ele > 1.0 else ele
    rud = -1.0 if rud < -1.0 else 1.0 if rud > 1.0 else rud
    thr = -1.0 if thr < -1.0 else 1.0 if thr > 1.0 else thr
    return ail, -ele, -rud, 0.5 * (thr + 1.0)


def observation_from_telemetry(record: Mapping[str, Any]) -> np.ndarray:
    """The observation :meth:`C172Env.step` returns, rebuilt from a :meth:`C172Env.telemetry`
    record: what an agent flying a free-running bridge has, from its state publications."""
    altitude = record["altitude_ft"]
    return np.array(
        [
            record["roll_rate_dps"],
            record["pitch_rate_dps"],
            record["yaw_rate_dps"],
            altitude,
            record["pitch_deg"],
            record["roll_deg"],
            record["velocity_north_fps"],
            record["velocity_east_fps"],
            record["velocity_down_fps"],
            record["target_altitude_ft"] - altitude,
            wrap_degrees(record["target_heading_deg"] - record["heading_true_deg"]),
        ],
        dtype=np.float32,
    )


def _vector(record: Mapping[str, Any], fields: tuple[str, str, str]) -> tuple[float, float, float]:
    x, y, z = (float(record[name]) for name in fields)
    return x, y, z


def randomized(task: C172Task, rng: np.random.Generator) -> C172Task:
    """``task`` with its weather, airframe and sensors drawn as its
    :class:`~sim.tasks.Randomization` says (``task`` itself when it draws nothing)."""
    spec = task.randomization
    if spec.factor_probability == 0.0:
        return task

    def off_nominal() -> bool:
        return bool(rng.random() < spec.factor_probability)

    def uniform(bounds: tuple[float, float]) -> float:
        return float(rng.uniform(*bounds))

    weather, airframe, sensors = {}, {}, {}
    if off_nominal():
        weather["turbulence"] = spec.turbulence[int(rng.integers(len(spec.turbulence)))]
    if off_nominal():
        weather["wind_speed_kts"] = uniform(spec.wind_speed_kts)
        weather["wind_from_deg"] = uniform((0.0, 360.0))
    if off_nominal():
        weather["microburst"] = dataclasses.replace(
            task.weather.microburst,
            downdraft_fps=uniform(spec.downdraft_fps),
            outflow_kts=uniform(spec.outflow_kts),
            distance_ft=uniform((5_000.0, 30_000.0)),
        )
    for name in ("elevator_effectiveness", "aileron_effectiveness", "power_fraction"):
        if off_nominal():
            airframe[name] = uniform(getattr(spec, name))
    if off_nominal():
        airframe["weight_lbs"] = uniform(spec.weight_lbs)
        if airframe["weight_lbs"] >= spec.cg_min_weight_lbs and off_nominal():
            airframe["cg_x_in"] = uniform(spec.cg_x_in)
    if off_nominal():
        sensors["noise"] = uniform(spec.sensor_noise)
    if off_nominal():
        sensors["delay_steps"] = int(rng.integers(spec.delay_steps + 1))
    return dataclasses.replace(
        task,
        weather=dataclasses.replace(task.weather, **weather),
        airframe=dataclasses.replace(task.airframe, **airframe),
        sensors=dataclasses.replace(task.sensors, **sensors),
    )


class C172Env(gym.Env[np.ndarray, np.ndarray]):
    """Cessna 172 heading and altitude tasks on JSBSim. See the module docstring for spaces.

    Args:
        task: a preset name from :data:`sim.tasks.TASKS` or a :class:`~sim.tasks.C172Task`.
        render_mode: only ``None``; the bus, MCAP and MAVLink show the flight instead.
        aircraft: the JSBSim model, ``"c172p"`` (no autopilot) or ``"c172x"`` (carries JSBSim's
            own autopilot, whose outputs add to the agent's commands; used as a reference).
        **overrides: nested task overrides, e.g. ``weather={"turbulence": "light"}``.
    """

    metadata = {"render_modes": []}  # noqa: RUF012  (Gymnasium's class attribute)

    def __init__(
        self,
        task: str | C172Task = "hold",
        render_mode: str | None = None,
        aircraft: str = "c172p",
        **overrides: Any,
    ) -> None:
        if render_mode is not None:
            raise ValueError(
                f"C172Env renders nothing; render_mode must be None, got {render_mode!r}"
            )
        if aircraft not in AIRCRAFT:
            raise ValueError(f"aircraft must be one of {AIRCRAFT}, got {aircraft!r}")
        self.task = make_task(task, **overrides)
        self.observation_space = gym.spaces.Box(-_OBS_LIMIT, _OBS_LIMIT, dtype=np.float32)
        self.action_space = gym.spaces.Box(-1.0, 1.0, shape=(4,), dtype=np.float32)
        self.sim = FlightDynamics(aircraft, self.task.sim_hz)
        # Bound node accessors: the hot path pays no property-name lookups.
        self._control_setters = tuple(self.sim.node(n).set_double_value for n in CONTROL_PROPERTIES)
        self._state_getters = tuple(self.sim.node(n).get_double_value for n in STATE_PROPERTIES)
        self._wow, self._agl = (self.sim.node(n).get_double_value for n in FAILURE_PROPERTIES)
        self._telemetry_getters = tuple(
            self.sim.node(n).get_double_value for n in TELEMETRY_PROPERTIES
        )
        self._episode = self.task
        self._target = self.task.target
        self._schedule: list[tuple[int, Target]] = []
        self._steps = 0
        self._substeps, self._max_steps = self.task.substeps, self.task.max_steps
        self._needs_reset = True
        self._position = tuple(
            self.sim.node(n).get_double_value
            for n in ("position/lat-geod-deg", "position/long-gc-deg")
        )
        self._wind_setters = tuple(
            self.sim.node(f"atmosphere/wind-{axis}-fps").set_double_value
            for axis in ("north", "east", "down")
        )
        self._effectiveness = (1.0, 1.0)  # aileron, elevator
        self._microburst: tuple[float, float, float, float, float, float] | None = None
        self._sensor_rng: np.random.Generator | None = None
        self._sensed: deque[np.ndarray] = deque()
        try:
            self._check_mass(self.task)  # fail at construction, not at the first reset
        except ValueError:
            self.sim.close()
            raise

    # -- Gymnasium API -------------------------------------------------------------------------

    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[np.ndarray, dict[str, Any]]:
        """Start an episode. ``options`` override the task for this episode only (nested dicts)."""
        episode = self._episode_task(options)  # validate before touching any state
        super().reset(seed=seed)
        rng = self.np_random
        episode = randomized(episode, rng)
        self._episode = episode
        self._substeps, self._max_steps = episode.substeps, episode.max_steps
        ic = episode.initial
        target = episode.target

        def jitter(width: float) -> float:
            return float(rng.uniform(-width, width)) if width > 0 else 0.0

        state = InitialState(
            latitude_deg=ic.latitude_deg,
            longitude_deg=ic.longitude_deg,
            altitude_ft=target.altitude_ft + ic.altitude_offset_ft + jitter(ic.altitude_jitter_ft),
            heading_deg=(target.heading_deg + ic.heading_offset_deg + jitter(ic.heading_jitter_deg))
            % 360.0,
            pitch_deg=ic.pitch_deg + jitter(ic.pitch_jitter_deg),
            roll_deg=ic.roll_deg + jitter(ic.roll_jitter_deg),
            airspeed_kcas=ic.airspeed_kcas + jitter(ic.airspeed_jitter_kts),
            wind_speed_kts=episode.weather.wind_speed_kts,
            wind_from_deg=episode.weather.wind_from_deg,
            terrain_elevation_ft=ic.terrain_elevation_ft,
        )
        self._set_airframe(episode)
        self.sim.reset(
            state,
            random_seed=int(rng.integers(0, 2**31 - 1)),
            turbulence=episode.weather.turbulence,
        )
        self._microburst = self._place_microburst(episode, state)
        info: dict[str, Any] = {}
        if ic.trim:
            self.sim["fcs/throttle-cmd-norm"] = 0.7  # the trim's starting guess
            info["trimmed"] = self.sim.trim()
            if info["trimmed"]:
                info["trim_throttle"] = 2.0 * self.sim["fcs/throttle-cmd-norm"] - 1.0
        self._target = target
        self._schedule = self._target_schedule(rng)
        self._steps = 0
        self._needs_reset = False
        info.update(self._target_info())
        sensors = episode.sensors
        # Only a faulty sensor draws from the episode's generator: nominal episodes keep theirs.
        self._sensor_rng = np.random.default_rng(rng.integers(2**63)) if sensors.active else None
        obs = np.array(self._read_state(), dtype=np.float32)
        if self._sensor_rng is None:
            return obs, info
        sensed = self._sense(obs)
        self._sensed = deque([sensed] * sensors.delay_steps)
        info["true_observation"] = obs.tolist()
        return sensed.copy(), info

    def step(self, action: Any) -> tuple[np.ndarray, float, bool, bool, dict[str, Any]]:
        if self._needs_reset:
            raise RuntimeError("call reset() before step(), and after an episode ends")
        set_aileron, set_elevator, set_rudder, set_throttle = self._control_setters
        aileron, elevator, rudder, throttle = action_to_controls(action)
        aileron_effectiveness, elevator_effectiveness = self._effectiveness
        set_aileron(aileron * aileron_effectiveness)
        set_elevator(elevator * elevator_effectiveness)
        set_rudder(rudder)
        set_throttle(throttle)
        if self._microburst is not None:
            self._blow_microburst()
        run = self.sim.fdm.run
        for _ in range(self._substeps):
            run()
        self._steps += 1

        changed = False
        while self._schedule and self._schedule[0][0] <= self._steps:
            self._target = self._schedule.pop(0)[1]
            changed = True
        info = self._target_info()
        if changed:
            info["target_changed"] = True
        state = self._read_state()

        failure = self._failure(state)
        if failure:
            info["termination_reason"] = failure
            step_reward = self._episode.reward.failure_reward
        else:
            altitude_error, heading_error = state[9], state[10]
            step_reward = reward(altitude_error, heading_error, self._episode.reward)
            bands = self._episode.bands
            info["in_band"] = (
                abs(altitude_error) <= bands.altitude_ft and abs(heading_error) <= bands.heading_deg
            )
        truncated = not failure and self._steps >= self._max_steps
        if truncated:
            info["truncation_reason"] = "time_limit"
        self._needs_reset = bool(failure) or truncated
        obs = np.array(state, dtype=np.float32)
        if self._sensor_rng is not None:
            info["true_observation"] = obs.tolist()
            self._sensed.append(self._sense(obs))
            obs = self._sensed.popleft().copy()  # a delayed one may have been returned before
        return obs, step_reward, bool(failure), truncated, info

    def close(self) -> None:
        self.sim.close()

    # -- for the bridge, the autopilot service and scripts ------------------------------------

    @property
    def target(self) -> Target:
        """The target currently commanded."""
        return self._target

    def set_target(
        self, heading_deg: float | None = None, altitude_ft: float | None = None
    ) -> None:
        """Command a new target now (validated; the observation's errors follow it)."""
        self._target = replace_nested(
            self._target,
            {
                k: v
                for k, v in (("heading_deg", heading_deg), ("altitude_ft", altitude_ft))
                if v is not None
            },
        )

    def set_pose(self, **pose: float) -> None:
        """Place the aircraft, as X-Plane Connect's POSI: the given fields change, others stay.

        Fields: ``latitude_deg``, ``longitude_deg``, ``altitude_ft``, ``heading_deg``,
        ``pitch_deg``, ``roll_deg``, ``airspeed_kcas``, and the velocity and rotation
        (:data:`VELOCITY_FIELDS`, :data:`BODY_RATE_FIELDS`, as X-Plane's velocity and rate
        datarefs). The flight re-initialises at the new pose with the episode's weather: flying
        level at its airspeed without rotation, unless a velocity or rate field is given, and
        then with the current velocity (rates) but for the fields given. The airspeed and a
        velocity exclude each other. The episode, its step count and its target carry on. Bad
        fields or values raise ``ValueError`` untouched.
        """
        unknown = set(pose) - set(POSE_FIELDS)
        if unknown:
            raise ValueError(f"unknown pose fields {sorted(unknown)}; expected {POSE_FIELDS}")
        for name, value in pose.items():
            if not is_finite_number(value):
                raise ValueError(f"pose field {name} must be a finite number, got {value!r}")
        velocity_given = not set(pose).isdisjoint(VELOCITY_FIELDS)
        if velocity_given and "airspeed_kcas" in pose:
            raise ValueError("give airspeed_kcas or the velocity fields, not both")
        now = self.telemetry()
        current = {
            "latitude_deg": now["latitude_deg"],
            "longitude_deg": now["longitude_deg"],
            "altitude_ft": now["altitude_ft"],
            "heading_deg": now["heading_true_deg"] % 360.0,
            "pitch_deg": now["pitch_deg"],
            "roll_deg": now["roll_deg"],
            "airspeed_kcas": now["airspeed_kcas"],
        }
        given = {k: float(v) for k, v in pose.items()}
        moving = {**now, **given}
        rates_given = not set(pose).isdisjoint(BODY_RATE_FIELDS)
        weather = self._episode.weather
        state = InitialState(
            **{k: given.get(k, v) for k, v in current.items()},
            wind_speed_kts=weather.wind_speed_kts,
            wind_from_deg=weather.wind_from_deg,
            ground_velocity_fps=_vector(moving, VELOCITY_FIELDS) if velocity_given else None,
            body_rates_dps=_vector(moving, BODY_RATE_FIELDS) if rates_given else None,
            terrain_elevation_ft=self._episode.initial.terrain_elevation_ft,
        )
        self.sim.reset(
            state,
            random_seed=int(self.np_random.integers(0, 2**31 - 1)),
            turbulence=weather.turbulence,
            sea_level_altitude=True,  # reads back as placed, as X-Plane's POSI does
        )

    def telemetry(self) -> dict[str, float | bool]:
        """The full state record for the bus, MCAP and MAVLink (SI-free aviation units).

        The bridge builds one after every step for each instance anyone subscribes to, so the
        properties are read through the node accessors bound in ``__init__``
        (:data:`TELEMETRY_PROPERTIES` order): the same doubles ``fdm[name]`` returns, without
        its per-call property-name lookup.
        """
        (
            time_s,
            latitude,
            longitude,
            altitude,
            altitude_agl,
            psi,
            theta,
            phi,
            p,
            q,
            r,
            kcas,
            ktas,
            groundspeed_fps,
            h_dot_fps,
            v_north,
            v_east,
            v_down,
            load_factor,
            alpha,
            beta,
            aileron,
            elevator,
            rudder,
            throttle,
            rpm,
            wow,
            aileron_cmd,
            elevator_cmd,
            rudder_cmd,
        ) = [get() for get in self._telemetry_getters]
        return {
            "time_s": time_s,
            "latitude_deg": latitude,
            "longitude_deg": longitude,
            "altitude_ft": altitude,
            "altitude_agl_ft": altitude_agl,
            "heading_true_deg": psi,
            "pitch_deg": theta,
            "roll_deg": phi,
            "roll_rate_dps": p * _RAD2DEG,
            "pitch_rate_dps": q * _RAD2DEG,
            "yaw_rate_dps": r * _RAD2DEG,
            "airspeed_kcas": kcas,
            "airspeed_ktas": ktas,
            "groundspeed_kts": groundspeed_fps / FPS_PER_KT,
            "vertical_speed_fpm": h_dot_fps * 60.0,
            "velocity_north_fps": v_north,
            "velocity_east_fps": v_east,
            "velocity_down_fps": v_down,
            "load_factor": load_factor,
            "alpha_deg": alpha,
            "beta_deg": beta,
            "aileron_deg": aileron,
            "elevator_deg": elevator,
            "rudder_deg": rudder,
            "throttle": throttle,
            # JSBSim's command signs: elevator + pushes (nose down), rudder + yaws left.
            "aileron_cmd_norm": aileron_cmd,
            "elevator_cmd_norm": elevator_cmd,
            "rudder_cmd_norm": rudder_cmd,
            "engine_rpm": rpm,
            "on_ground": wow > 0.0,
            "target_heading_deg": self._target.heading_deg,
            "target_altitude_ft": self._target.altitude_ft,
        }

    # -- internals ------------------------------------------------------------------------------

    def _ballast(self, airframe: Airframe) -> tuple[float, float | None]:
        """The ballast (lb, and its arm in inches, ``None`` for none) that gives ``airframe``'s
        weight and CG; ``ValueError`` if it would have to be negative."""
        loaded_weight, loaded_cg = self.sim.loaded_weight_lbs, self.sim.loaded_cg_x_in
        weight = loaded_weight if airframe.weight_lbs is None else airframe.weight_lbs
        cg = loaded_cg if airframe.cg_x_in is None else airframe.cg_x_in
        ballast, moment = weight - loaded_weight, weight * cg - loaded_weight * loaded_cg
        if ballast < 0.0 or (ballast == 0.0 and abs(moment) > 1e-6):
            raise ValueError(
                f"Airframe: {weight:g} lb with the CG at {cg:g} in needs {ballast:g} lb of "
                f"ballast; only weight above the loaded {loaded_weight:g} lb can move the CG"
            )
        return ballast, (moment / ballast if ballast > 0.0 else None)

    def _set_airframe(self, episode: C172Task) -> None:
        """Apply the episode's airframe (every reset, so that none outlives its episode)."""
        airframe = episode.airframe
        ballast_lbs, ballast_x_in = self._ballast(airframe)
        self.sim.set_airframe(airframe.power_fraction, ballast_lbs, ballast_x_in)
        self._effectiveness = (airframe.aileron_effectiveness, airframe.elevator_effectiveness)

    def _place_microburst(
        self, episode: C172Task, start: InitialState
    ) -> tuple[float, float, float, float, float, float] | None:
        """(start latitude, start longitude, the centre's north and east offsets from the
        start in ft, and the steady wind north and east in ft/s), or ``None`` without one."""
        burst = episode.weather.microburst
        if not burst.active:
            return None
        track = math.radians(episode.target.heading_deg)
        return (
            start.latitude_deg,
            start.longitude_deg,
            burst.distance_ft * math.cos(track),
            burst.distance_ft * math.sin(track),
            *start.wind_north_east_fps(),
        )

    def _blow_microburst(self) -> None:
        """Set the wind to the steady wind plus the microburst's where the aircraft is now."""
        lat0, lon0, centre_north, centre_east, steady_north, steady_east = self._microburst
        latitude, longitude = (get() for get in self._position)
        north_m, east_m = north_east_m(lat0, lon0, latitude, longitude)
        burst_north, burst_east, burst_down = self._episode.weather.microburst.wind_fps(
            north_m / M_PER_FT - centre_north, east_m / M_PER_FT - centre_east
        )
        set_north, set_east, set_down = self._wind_setters
        set_north(steady_north + burst_north)
        set_east(steady_east + burst_east)
        set_down(burst_down)

    def _sense(self, obs: np.ndarray) -> np.ndarray:
        """What the sensors report of the true observation ``obs`` (see ``Sensors``)."""
        scale = self._episode.sensors.noise
        noise = self._sensor_rng.standard_normal(10) * scale
        sensed = obs.astype(np.float64)
        sensed[:9] += noise[:9] * SENSOR_NOISE_STD
        sensed[9] -= noise[3] * SENSOR_NOISE_STD[3]  # the altitude error sees the altimeter
        sensed[10] = wrap_degrees(sensed[10] - noise[9] * HEADING_NOISE_STD_DEG)
        return sensed.astype(np.float32)

    def _episode_task(self, options: dict[str, Any] | None) -> C172Task:
        if not options:
            return self.task
        fixed = set(options) - _EPISODE_OPTIONS
        if fixed:
            raise ValueError(
                f"reset options {sorted(fixed)} cannot change per episode; "
                f"allowed: {sorted(_EPISODE_OPTIONS)}"
            )
        episode = replace_nested(self.task, options)
        self._check_mass(episode)
        return episode

    def _check_mass(self, task: C172Task) -> None:
        """``ValueError`` unless the task's airframe, and any its randomisation draws, can be
        ballasted from the loaded aircraft."""
        self._ballast(task.airframe)
        spec = task.randomization
        if spec.factor_probability > 0.0:
            lightest = spec.weight_lbs[0]
            self._ballast(dataclasses.replace(task.airframe, weight_lbs=lightest, cg_x_in=None))
            # a CG is drawn from cg_min_weight_lbs up: the lightest such draw needs ballast
            lightest_with_cg = max(lightest, spec.cg_min_weight_lbs)
            if lightest_with_cg <= spec.weight_lbs[1]:
                for cg in spec.cg_x_in:
                    self._ballast(Airframe(weight_lbs=lightest_with_cg, cg_x_in=cg))

    def _target_schedule(self, rng: np.random.Generator) -> list[tuple[int, Target]]:
        steps = self._episode.target_steps
        if steps.count == 0:
            return []
        interval = self._episode.max_steps / (steps.count + 1)
        schedule = []
        heading, altitude = self._target.heading_deg, self._target.altitude_ft
        low, high = steps.altitude_limits_ft
        for k in range(steps.count):
            at = round((k + 1 + rng.uniform(-0.25, 0.25)) * interval)
            heading = (
                heading + rng.choice((-1.0, 1.0)) * rng.uniform(*steps.heading_change_deg)
            ) % 360.0
            climb = rng.choice((-1.0, 1.0)) * rng.uniform(*steps.altitude_change_ft)
            if not low <= altitude + climb <= high:  # the other way, then inside the limits
                climb = -climb
            altitude = min(max(altitude + climb, low), high)
            schedule.append(
                (max(1, at), Target(heading_deg=float(heading), altitude_ft=float(altitude)))
            )
        return schedule

    def _read_state(self) -> tuple[float, ...]:
        """The 11 observed values, in :data:`OBSERVATION_FIELDS` order, as Python floats."""
        p, q, r, altitude, theta, phi, v_north, v_east, v_down, psi = (
            get() for get in self._state_getters
        )
        return (
            p * _RAD2DEG,
            q * _RAD2DEG,
            r * _RAD2DEG,
            altitude,
            theta * _RAD2DEG,
            phi * _RAD2DEG,
            v_north,
            v_east,
            v_down,
            self._target.altitude_ft - altitude,
            wrap_degrees(self._target.heading_deg - psi * _RAD2DEG),
        )

    def _failure(self, state: tuple[float, ...]) -> str:
        """The reason this state ends the episode, or ``""`` while it flies on."""
        if not math.isfinite(sum(state)):
            return "non_finite_state"
        limits = self._episode.limits
        if self._wow() > 0.0:
            return "ground_contact"
        if self._agl() < limits.floor_agl_ft:
            return "altitude_floor"
        if abs(state[5]) > limits.max_roll_deg or abs(state[4]) > limits.max_pitch_deg:
            return "loss_of_control"
        return ""

    def _target_info(self) -> dict[str, Any]:
        return {
            "target_heading_deg": self._target.heading_deg,
            "target_altitude_ft": self._target.altitude_ft,
        }
