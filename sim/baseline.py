"""The classical baseline: a cascaded PID autopilot for the C172, behind a policy's interface.

Its structure and starting gains follow JSBSim's c172x autopilot (``aircraft/c172x/c172ap.xml``):

* heading hold: heading error -> bank command (1 deg of bank per deg of error, capped, through
  c172x's first-order lag with c1 = 0.5 /s), then a PID on the bank error -> aileron (c172x:
  kp 6, ki 0.13, kd 6 per radian);
* altitude hold: altitude error -> vertical-speed command (c172x: about 0.09 /s, capped), then
  vertical-speed error -> pitch command -> elevator. The c172x loop goes straight from
  vertical-speed error to elevator; the pitch loop in between damps the phugoid on c172p;
* airspeed -> throttle, which c172x only declares (``ap/airspeed_hold``) and never implements.

Unlike c172x it holds the altitude above mean sea level (c172x uses AGL) and needs no trim.
It sees only the 11-value observation, exactly what a learned policy sees: the speed it holds is
the inertial speed ``|v_NED|`` measured at the first observation of the episode (true airspeed
in calm air; in wind it drifts with the groundspeed, as a policy's view does too).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from sim.c172 import OBSERVATION_INDEX as _IDX


@dataclass(frozen=True)
class PIDGains:
    """Gains in the observation's units (deg, deg/s, ft, ft/s) and action units per unit."""

    bank_per_heading_error: float = 1.0  # deg of bank per deg of heading error (c172x)
    max_bank_deg: float = 25.0
    bank_lag_per_s: float = 0.5  # c172x's ap/hdg-roll-err-c1
    roll_kp: float = 0.04
    roll_ki: float = 0.004
    roll_kd: float = 0.02
    climb_per_altitude_error: float = 0.15  # ft/s per ft
    max_climb_fps: float = 10.0
    pitch_per_climb_error: float = 0.4  # deg per ft/s
    pitch_ki_per_climb_error: float = 0.08
    max_pitch_cmd_deg: float = 12.0
    elevator_kp: float = 0.04
    elevator_ki: float = 0.03
    elevator_kd: float = 0.01
    throttle_kp: float = 0.03  # throttle (0..1) per ft/s of speed error
    throttle_ki: float = 0.006
    cruise_throttle: float = 0.75


class _PI:
    """A proportional-integral term with a clamped integrator (anti-windup)."""

    def __init__(self, ki: float, limit: float, dt: float) -> None:
        self.ki, self.limit, self.dt = ki, limit, dt
        self.integral = 0.0

    def __call__(self, error: float) -> float:
        self.integral = min(max(self.integral + self.ki * error * self.dt, -self.limit), self.limit)
        return self.integral


class PIDAutopilot:
    """Cascaded PID heading / altitude / speed hold. ``act(obs)`` returns a C172 action.

    Call :meth:`reset` at the start of every episode: the integrators and the held speed are
    per-episode state.
    """

    name = "pid"  # what an autopilot flying it reports (skybridge.fly)

    def __init__(self, gains: PIDGains | None = None, agent_hz: float = 10.0) -> None:
        self.gains = gains or PIDGains()
        self.dt = 1.0 / agent_hz
        self.reset()

    def reset(self) -> None:
        g = self.gains
        self._roll_i = _PI(g.roll_ki, 0.3, self.dt)
        self._climb_i = _PI(g.pitch_ki_per_climb_error, 8.0, self.dt)
        self._elevator_i = _PI(g.elevator_ki, 0.5, self.dt)
        self._throttle_i = _PI(g.throttle_ki, 0.5, self.dt)
        self._speed_fps: float | None = None
        self._bank_cmd: float | None = None

    def act(
        self,
        obs: np.ndarray,
        deterministic: bool = True,
        bank_offset_deg: float = 0.0,
        climb_offset_fps: float = 0.0,
    ) -> np.ndarray:
        """The action for one observation (``deterministic`` is accepted for interface parity).

        The offsets move the inner loops' set-points: the bank command (after its lag) and the
        vertical-speed command (after its cap). An outer loop of its own, such as a learned
        residual (agent.residual), flies through them and the inner loops track it.
        """
        g = self.gains
        o = [float(v) for v in obs]
        p, q = o[_IDX["roll_rate"]], o[_IDX["pitch_rate"]]
        pitch, roll = o[_IDX["pitch"]], o[_IDX["roll"]]
        v_n, v_e, v_d = (
            o[_IDX["velocity_north"]],
            o[_IDX["velocity_east"]],
            o[_IDX["velocity_down"]],
        )
        altitude_error, heading_error = o[_IDX["altitude_error"]], o[_IDX["heading_error"]]

        bank_target = _clip(g.bank_per_heading_error * heading_error, g.max_bank_deg)
        if self._bank_cmd is None:
            self._bank_cmd = roll
        self._bank_cmd += (bank_target - self._bank_cmd) * (
            1.0 - math.exp(-g.bank_lag_per_s * self.dt)
        )
        bank_error = self._bank_cmd + bank_offset_deg - roll
        aileron = g.roll_kp * bank_error + self._roll_i(bank_error) - g.roll_kd * p

        climb_cmd = (
            _clip(g.climb_per_altitude_error * altitude_error, g.max_climb_fps) + climb_offset_fps
        )
        climb_error = climb_cmd - (-v_d)
        pitch_cmd = _clip(
            g.pitch_per_climb_error * climb_error + self._climb_i(climb_error), g.max_pitch_cmd_deg
        )
        pitch_error = pitch_cmd - pitch
        elevator = g.elevator_kp * pitch_error + self._elevator_i(pitch_error) - g.elevator_kd * q

        speed = math.sqrt(v_n * v_n + v_e * v_e + v_d * v_d)
        if self._speed_fps is None:
            self._speed_fps = speed
        speed_error = self._speed_fps - speed
        throttle = g.cruise_throttle + g.throttle_kp * speed_error + self._throttle_i(speed_error)

        return np.array(
            (
                _clip(aileron, 1.0),
                _clip(elevator, 1.0),
                0.0,
                2.0 * min(max(throttle, 0.0), 1.0) - 1.0,
            ),
            dtype=np.float32,
        )


def _clip(value: float, limit: float) -> float:
    return min(max(value, -limit), limit)
