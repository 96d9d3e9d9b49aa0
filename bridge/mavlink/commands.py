"""``COMMAND_LONG`` and ``COMMAND_INT``: each goes to the handler of its command in one table
(this module's and those the other services add), and is acknowledged with a ``COMMAND_ACK``;
a command no handler knows is ``UNSUPPORTED``.

This module's commands: the modes (``DO_SET_MODE``, and the ``SET_MODE`` message, answered
with the ``COMMAND_ACK`` of ``DO_SET_MODE`` as ArduPilot does): PAUSED pauses the aircraft on
its bridge, the others release it and put the navigation mode on the autopilot flying it
(AUTO the mission, GUIDED a point, LOITER, RTL, AUTOPILOT its targets, MANUAL nothing: the
policy stops flying); ``NAV_RETURN_TO_LAUNCH``, ``MISSION_START``, ``DO_SET_MISSION_CURRENT``,
``NAV_LOITER_UNLIM``, ``DO_REPOSITION`` (a point: GUIDED; altitude and yaw: targets) and the
``SET_POSITION_TARGET_GLOBAL_INT`` message (GUIDED, answered with the
``POSITION_TARGET_GLOBAL_INT`` taken); the target commands, which put an ``AgentTarget`` on
the autopilot; ``TIMESYNC``, answered as its protocol says; and the commands an airborne
simulation refuses with a reason (disarm, land, take off, airspeed). Every refusal is
``DENIED`` with the reason in a ``STATUSTEXT``.
"""

from __future__ import annotations

import math
import time
from collections.abc import Mapping
from typing import Any

from bridge.mavlink.dialect import mav
from bridge.mavlink.envelope import Envelope
from bridge.mavlink.fleet import (
    MODE_AUTO,
    MODE_GUIDED,
    MODE_MANUAL,
    MODE_NAMES,
    MODE_PAUSED,
    NAVIGATION_MODES,
    Fleet,
    Vehicle,
    guided_command,
)
from bridge.mavlink.link import CommandHandler, Link, MessageHandler, Outcome
from bridge.protocol import AgentNavigate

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
            mav.MAV_CMD_NAV_RETURN_TO_LAUNCH: self.return_to_launch,
            mav.MAV_CMD_MISSION_START: self.mission_start,
            mav.MAV_CMD_DO_SET_MISSION_CURRENT: self.set_mission_current,
            mav.MAV_CMD_NAV_LOITER_UNLIM: self.loiter,
            mav.MAV_CMD_COMPONENT_ARM_DISARM: self.arm_disarm,
            mav.MAV_CMD_NAV_LAND: self._refuse("no landing: the simulated aircraft stays aloft"),
            mav.MAV_CMD_NAV_TAKEOFF: self._refuse("no take-off: the aircraft starts in the air"),
            **others,
        }

    def messages(self) -> dict[int, MessageHandler]:
        return {
            mav.MAVLINK_MSG_ID_COMMAND_LONG: self.command_long,
            mav.MAVLINK_MSG_ID_COMMAND_INT: self.command_int,
            mav.MAVLINK_MSG_ID_SET_MODE: self.set_mode,
            mav.MAVLINK_MSG_ID_SET_POSITION_TARGET_GLOBAL_INT: self.set_position_target,
            mav.MAVLINK_MSG_ID_TIMESYNC: self.timesync,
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

    def set_mode(self, vehicle: Vehicle, msg: Any) -> None:
        params = (float(msg.base_mode), float(msg.custom_mode), 0, 0, 0, 0, 0)
        self._command(vehicle, msg, mav.MAV_CMD_DO_SET_MODE, params, None)

    def set_position_target(self, vehicle: Vehicle, msg: Any) -> None:
        """GUIDED to the message's point (its velocity and acceleration fields are ignored),
        echoed as the ``POSITION_TARGET_GLOBAL_INT`` taken; a refusal in a ``STATUSTEXT``."""
        lat, lon = msg.lat_int / 1e7, msg.lon_int / 1e7
        target: dict[str, float] = {}
        reason = self._altitude_target(vehicle, msg.alt, msg.coordinate_frame, target)
        if reason is None:
            reason = self._guided(vehicle, lat, lon, target.get("altitude_ft"))
        if reason is not None:
            self.link.statustext(vehicle, mav.MAV_SEVERITY_WARNING, reason)
            return
        self.link.send(vehicle).position_target_global_int_send(
            msg.time_boot_ms,
            msg.coordinate_frame,
            msg.type_mask,
            msg.lat_int,
            msg.lon_int,
            msg.alt,
            0,
            0,
            0,
            0,
            0,
            0,
            0,
            0,
        )

    def timesync(self, vehicle: Vehicle, msg: Any) -> None:
        """A request (``tc1`` 0) is answered with our clock in ``tc1`` and its ``ts1``."""
        if msg.tc1 == 0:
            self.link.send(vehicle).timesync_send(time.monotonic_ns(), msg.ts1)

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
        """PAUSED pauses the aircraft on its bridge; the others release it and put their
        navigation mode on its autopilot (MANUAL without one is what it already is)."""
        mode = int(p[1])
        if mode not in MODE_NAMES:
            known = ", ".join(f"{number} {name}" for number, name in MODE_NAMES.items())
            return self._denied(vehicle, f"mode {mode}: use {known}")
        flown = self.fleet.agent_of(vehicle) is not None
        if mode not in (MODE_PAUSED, MODE_MANUAL) and not flown:
            return self._denied(vehicle, f"{MODE_NAMES[mode]}: no autopilot flies this aircraft")
        if vehicle.paused != (mode == MODE_PAUSED) and not self.fleet.pause(
            vehicle, mode == MODE_PAUSED
        ):
            return Outcome(mav.MAV_RESULT_FAILED)
        if mode == MODE_PAUSED or not flown:
            return Outcome(mav.MAV_RESULT_ACCEPTED)
        if mode == MODE_AUTO and not self.fleet.mission_of(vehicle):
            return self._denied(vehicle, "auto: no mission, upload one first")
        if mode == MODE_GUIDED:  # no point given: where it is
            t = vehicle.telemetry
            return self._outcome(
                vehicle, self._guided(vehicle, t["latitude_deg"], t["longitude_deg"])
            )
        return self._navigate(vehicle, AgentNavigate(mode=NAVIGATION_MODES[mode]))

    def return_to_launch(
        self, vehicle: Vehicle, p: tuple[float, ...], frame: int | None
    ) -> Outcome:
        return self._navigate(vehicle, AgentNavigate(mode="rtl"))

    def mission_start(self, vehicle: Vehicle, p: tuple[float, ...], frame: int | None) -> Outcome:
        if not self.fleet.mission_of(vehicle):
            return self._denied(vehicle, "mission start: no mission, upload one first")
        first = int(p[0])
        command = AgentNavigate(mode="auto", current=max(0, first - 1) if first > 0 else None)
        return self._navigate(vehicle, command)

    def set_mission_current(
        self, vehicle: Vehicle, p: tuple[float, ...], frame: int | None
    ) -> Outcome:
        return self._outcome(vehicle, self.fleet.set_mission_current(vehicle, int(p[0])))

    def loiter(self, vehicle: Vehicle, p: tuple[float, ...], frame: int | None) -> Outcome:
        radius = abs(p[2]) if math.isfinite(p[2]) and p[2] != 0 else None
        return self._navigate(vehicle, AgentNavigate(mode="loiter", radius_m=radius))

    def arm_disarm(self, vehicle: Vehicle, p: tuple[float, ...], frame: int | None) -> Outcome:
        if p[0] == 1:
            return Outcome(mav.MAV_RESULT_ACCEPTED)  # airborne: armed already
        return self._denied(vehicle, "no disarming: the aircraft is in the air")

    def _refuse(self, reason: str) -> CommandHandler:
        return lambda vehicle, p, frame: self._denied(vehicle, reason)

    def _guided(
        self, vehicle: Vehicle, lat: float, lon: float, altitude_ft: float | None = None
    ) -> str | None:
        """GUIDED to a point, then circling it: the reason it cannot be, or ``None``."""
        try:
            command = guided_command(lat, lon, altitude_ft)
        except ValueError as exc:
            return f"guided: {exc}"
        return self.fleet.navigate(vehicle, command)

    def _navigate(self, vehicle: Vehicle, command: AgentNavigate) -> Outcome:
        return self._outcome(vehicle, self.fleet.navigate(vehicle, command))

    def _outcome(self, vehicle: Vehicle, reason: str | None) -> Outcome:
        return Outcome(mav.MAV_RESULT_ACCEPTED) if reason is None else self._denied(vehicle, reason)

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
        """A point: GUIDED to it (at param 7's altitude, if given); without one, the altitude
        and yaw as targets."""
        target: dict[str, float] = {}
        reason: str | None = None
        if math.isfinite(p[4]) and math.isfinite(p[5]):
            if math.isfinite(p[6]):
                reason = self._altitude_target(vehicle, p[6], _amsl_unless(frame), target)
            if reason is None:
                reason = self._guided(vehicle, p[4], p[5], target.get("altitude_ft"))
            return self._outcome(vehicle, reason)
        if math.isfinite(p[4]) or math.isfinite(p[5]):
            reason = "reposition: give both latitude and longitude, or neither"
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
        try:
            altitude_ft = vehicle.altitude_ft(altitude_m, frame)
        except ValueError as exc:
            return str(exc)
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
