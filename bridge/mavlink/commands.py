"""``COMMAND_LONG`` and ``COMMAND_INT``: each goes to the handler of its command in one table
(this module's and those the other services add), and is acknowledged with a ``COMMAND_ACK``;
a command no handler knows is ``UNSUPPORTED``.

This module's commands: ``DO_SET_MODE`` (custom mode PAUSED pauses the aircraft on its bridge,
MANUAL or AUTOPILOT release it), and the target commands, which put an ``AgentTarget`` on the
autopilot flying the aircraft or are ``DENIED`` with the reason in a ``STATUSTEXT``.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from typing import Any

from bridge.mavlink.dialect import mav
from bridge.mavlink.envelope import Envelope
from bridge.mavlink.fleet import MODE_NAMES, MODE_PAUSED, Fleet, Vehicle
from bridge.mavlink.link import CommandHandler, Link, MessageHandler, Outcome
from sim.units import M_PER_FT

# Frames of a target altitude: relative to home, or above mean sea level.
_RELATIVE_FRAMES = {mav.MAV_FRAME_GLOBAL_RELATIVE_ALT, mav.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT}
_AMSL_FRAMES = {mav.MAV_FRAME_GLOBAL, mav.MAV_FRAME_GLOBAL_INT}
# The results counted in Link.counts.
_COUNTED = {
    mav.MAV_RESULT_ACCEPTED: "accepted",
    mav.MAV_RESULT_DENIED: "denied",
    mav.MAV_RESULT_UNSUPPORTED: "unsupported",
}


class Commands:
    """Serves the commands: its own, and ``others`` (command id -> handler)."""

    def __init__(
        self,
        link: Link,
        fleet: Fleet,
        envelope: Envelope,
        others: Mapping[int, CommandHandler],
    ) -> None:
        self.link, self.fleet, self.envelope = link, fleet, envelope
        self._handlers: dict[int, CommandHandler] = {
            mav.MAV_CMD_DO_SET_MODE: self.do_set_mode,
            mav.MAV_CMD_DO_CHANGE_ALTITUDE: self.do_change_altitude,
            mav.MAV_CMD_GUIDED_CHANGE_ALTITUDE: self.guided_change_altitude,
            mav.MAV_CMD_DO_REPOSITION: self.do_reposition,
            mav.MAV_CMD_GUIDED_CHANGE_HEADING: self.guided_change_heading,
            mav.MAV_CMD_DO_CHANGE_SPEED: self.change_speed,
            mav.MAV_CMD_GUIDED_CHANGE_SPEED: self.change_speed,
            **others,
        }

    def messages(self) -> dict[int, MessageHandler]:
        return {
            mav.MAVLINK_MSG_ID_COMMAND_LONG: self.command_long,
            mav.MAVLINK_MSG_ID_COMMAND_INT: self.command_int,
        }

    # -- the messages ---------------------------------------------------------------------------

    def command_long(self, vehicle: Vehicle, msg: Any) -> None:
        params = (msg.param1, msg.param2, msg.param3, msg.param4, msg.param5, msg.param6)
        self._command(vehicle, msg, msg.command, (*params, msg.param7), None)

    def command_int(self, vehicle: Vehicle, msg: Any) -> None:
        lat = math.nan if msg.x == 0x7FFFFFFF else msg.x / 1e7
        lon = math.nan if msg.y == 0x7FFFFFFF else msg.y / 1e7
        params = (msg.param1, msg.param2, msg.param3, msg.param4, lat, lon, msg.z)
        self._command(vehicle, msg, msg.command, params, msg.frame)

    def _command(
        self, vehicle: Vehicle, msg: Any, command: int, p: tuple[float, ...], frame: int | None
    ) -> None:
        self.link.counts["commands"] += 1
        handler = self._handlers.get(command, _unsupported)
        try:
            self._ack(vehicle, msg, command, handler(vehicle, p, frame))
        except (ValueError, OverflowError):  # a NaN or infinite parameter where a number is due
            self._ack(vehicle, msg, command, Outcome(mav.MAV_RESULT_DENIED))

    def _ack(self, vehicle: Vehicle, msg: Any, command: int, outcome: Outcome) -> None:
        key = _COUNTED.get(outcome.result)
        if key:
            self.link.counts[key] += 1
        self.link.send(vehicle).command_ack_send(
            command, outcome.result, 0, 0, msg.get_srcSystem(), msg.get_srcComponent()
        )
        if outcome.then is not None:
            outcome.then()

    # -- the commands ---------------------------------------------------------------------------

    def do_set_mode(self, vehicle: Vehicle, p: tuple[float, ...], frame: int | None) -> Outcome:
        """PAUSED pauses the aircraft on its bridge; the others release it (what flies it
        then is whoever flies it: the mode follows)."""
        mode = int(p[1])
        if mode not in MODE_NAMES:
            return Outcome(mav.MAV_RESULT_DENIED)
        if not self.fleet.pause(vehicle, mode == MODE_PAUSED):
            return Outcome(mav.MAV_RESULT_FAILED)
        return Outcome(mav.MAV_RESULT_ACCEPTED)

    def do_change_altitude(
        self, vehicle: Vehicle, p: tuple[float, ...], frame: int | None
    ) -> Outcome:
        target: dict[str, float] = {}
        reason = self._altitude_target(vehicle, p[0], int(p[1]), target)
        return self._retarget(vehicle, target, reason)

    def guided_change_altitude(
        self, vehicle: Vehicle, p: tuple[float, ...], frame: int | None
    ) -> Outcome:
        target: dict[str, float] = {}
        reason = self._altitude_target(vehicle, p[6], _amsl_unless(frame), target)
        return self._retarget(vehicle, target, reason)

    def do_reposition(self, vehicle: Vehicle, p: tuple[float, ...], frame: int | None) -> Outcome:
        target: dict[str, float] = {}
        reason: str | None = None
        if math.isfinite(p[4]) or math.isfinite(p[5]):
            reason = "reposition: altitude and yaw only, NaN lat/lon"
        if reason is None and math.isfinite(p[3]):
            reason = self.envelope.check_heading(p[3] % 360.0)
            target["heading_deg"] = p[3] % 360.0
        if reason is None and math.isfinite(p[6]):
            reason = self._altitude_target(vehicle, p[6], _amsl_unless(frame), target)
        if reason is None and not target:
            reason = "nothing to change"
        return self._retarget(vehicle, target, reason)

    def guided_change_heading(
        self, vehicle: Vehicle, p: tuple[float, ...], frame: int | None
    ) -> Outcome:
        reason = self.envelope.check_heading(p[1])
        return self._retarget(vehicle, {"heading_deg": p[1] % 360.0}, reason)

    def change_speed(self, vehicle: Vehicle, p: tuple[float, ...], frame: int | None) -> Outcome:
        return self._denied(vehicle, "airspeed is not a target the policy flies")

    def _altitude_target(
        self, vehicle: Vehicle, altitude_m: float, frame: int, target: dict[str, float]
    ) -> str | None:
        if frame in _RELATIVE_FRAMES:
            if vehicle.home is None:
                return "no home position yet"
            altitude_ft = altitude_m / M_PER_FT + vehicle.home[2]
        elif frame in _AMSL_FRAMES:
            altitude_ft = altitude_m / M_PER_FT
        else:
            return f"altitude frame {frame}: use 0 (AMSL) or 3 (relative)"
        target["altitude_ft"] = altitude_ft
        return self.envelope.check_altitude(altitude_ft)

    def _retarget(self, vehicle: Vehicle, target: dict[str, float], reason: str | None) -> Outcome:
        """``target`` put on the autopilot flying ``vehicle``, unless ``reason`` refuses it."""
        if reason is None:
            reason = self.fleet.retarget(vehicle, target)
        if reason is not None:
            return self._denied(vehicle, reason)
        return Outcome(mav.MAV_RESULT_ACCEPTED)

    def _denied(self, vehicle: Vehicle, reason: str) -> Outcome:
        """``DENIED``, then ``reason`` in a ``STATUSTEXT``."""
        return Outcome(
            mav.MAV_RESULT_DENIED,
            lambda: self.link.statustext(vehicle, mav.MAV_SEVERITY_WARNING, reason),
        )


def _unsupported(vehicle: Vehicle, p: tuple[float, ...], frame: int | None) -> Outcome:
    return Outcome(mav.MAV_RESULT_UNSUPPORTED)


def _amsl_unless(frame: int | None) -> int:
    """A COMMAND_INT's frame; a COMMAND_LONG's altitude is above mean sea level."""
    return mav.MAV_FRAME_GLOBAL if frame is None else frame
