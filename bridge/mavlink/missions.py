"""The mission protocol, whole: upload (``MISSION_COUNT``, then ``MISSION_REQUEST_INT`` for each
item, answered by ``MISSION_ITEM_INT`` or the legacy ``MISSION_ITEM``, then ``MISSION_ACK``),
download (``MISSION_REQUEST_LIST``, ``MISSION_COUNT``, ``MISSION_REQUEST_INT`` /
``MISSION_REQUEST``, items), ``MISSION_CLEAR_ALL``, ``MISSION_SET_CURRENT``, and the guided
"goto" MAVProxy and QGroundControl send as a ``MISSION_ITEM_INT`` with ``current`` 2.

As ArduPilot's, item 0 is home: an upload's item 0 is read and not flown, and a download's is
the vehicle's home. Items 1.. become the :class:`~bridge.protocol.MissionItem` list that goes,
in one ``AgentNavigate``, to the autopilot flying the vehicle (:mod:`agent.navigation` flies
it); the autopilot's status gives ``MISSION_CURRENT`` and ``MISSION_ITEM_REACHED``. Frames:
global (altitude above mean sea level) and global relative to home, in their float and int
forms; ``MAV_FRAME_MISSION`` for DO items. Commands flown: NAV_WAYPOINT (param 2 the
acceptance radius), NAV_LOITER_UNLIM / _TURNS / _TIME (param 3 the radius, negative
anticlockwise), NAV_RETURN_TO_LAUNCH, DO_JUMP, DO_CHANGE_ALTITUDE. Anything else, a frame not
listed or a value out of range ends the upload with the ``MISSION_ACK`` result that says so
and a ``STATUSTEXT`` saying why; the autopilot's mission is then unchanged. Fences and rally
points (other mission types) are empty: a download gets ``MISSION_COUNT`` 0, an upload is
refused as unsupported.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field
from typing import Any

import msgspec

from bridge.mavlink.dialect import mav
from bridge.mavlink.fleet import Fleet, FrameError, Vehicle, guided_command
from bridge.mavlink.link import Link, MessageHandler
from bridge.protocol import (
    MAX_MISSION_ITEMS,
    AgentNavigate,
    MissionItem,
    check_mission,
)
from sim.units import M_PER_FT

UPLOAD_TIMEOUT_S = 5.0  # an upload whose next item does not come in this long is dropped
_NAV_COMMANDS = {
    mav.MAV_CMD_NAV_WAYPOINT: "waypoint",
    mav.MAV_CMD_NAV_LOITER_UNLIM: "loiter_unlimited",
    mav.MAV_CMD_NAV_LOITER_TURNS: "loiter_turns",
    mav.MAV_CMD_NAV_LOITER_TIME: "loiter_time",
    mav.MAV_CMD_NAV_RETURN_TO_LAUNCH: "return_to_launch",
}
_COMMAND_IDS = {
    **{name: command for command, name in _NAV_COMMANDS.items()},
    "jump": mav.MAV_CMD_DO_JUMP,
    "change_altitude": mav.MAV_CMD_DO_CHANGE_ALTITUDE,
}
_REFUSED_COMMANDS = {
    mav.MAV_CMD_DO_CHANGE_SPEED: "DO_CHANGE_SPEED: the policy flies no airspeed target",
    mav.MAV_CMD_NAV_LAND: "NAV_LAND: the simulated aircraft does not land",
    mav.MAV_CMD_NAV_TAKEOFF: "NAV_TAKEOFF: the simulated aircraft starts in the air",
}


class MissionError(ValueError):
    """An item that cannot be flown, with the ``MAV_MISSION_RESULT`` that says so."""

    def __init__(self, result: int, reason: str) -> None:
        super().__init__(reason)
        self.result = result


@dataclass
class Upload:
    """A mission upload under way: from whom, how many items, and those received."""

    system: int
    component: int
    count: int
    items: list[MissionItem] = field(default_factory=list)
    expected: int = 0
    deadline: float = 0.0


class Missions:
    """Serves the mission protocol for every vehicle, and announces progress
    (:meth:`announce`: ``MISSION_ITEM_REACHED`` as the autopilot reaches items)."""

    def __init__(self, link: Link, fleet: Fleet) -> None:
        self.link, self.fleet = link, fleet

    def messages(self) -> dict[int, MessageHandler]:
        return {
            mav.MAVLINK_MSG_ID_MISSION_REQUEST_LIST: self.mission_request_list,
            mav.MAVLINK_MSG_ID_MISSION_REQUEST_INT: self.mission_request,
            mav.MAVLINK_MSG_ID_MISSION_REQUEST: self.mission_request,
            mav.MAVLINK_MSG_ID_MISSION_COUNT: self.mission_count,
            mav.MAVLINK_MSG_ID_MISSION_ITEM_INT: self.mission_item,
            mav.MAVLINK_MSG_ID_MISSION_ITEM: self.mission_item,
            mav.MAVLINK_MSG_ID_MISSION_CLEAR_ALL: self.mission_clear_all,
            mav.MAVLINK_MSG_ID_MISSION_SET_CURRENT: self.mission_set_current,
            mav.MAVLINK_MSG_ID_MISSION_ACK: _ignore,  # the end of a download: nothing to say
        }

    # -- download -------------------------------------------------------------------------------

    def mission_request_list(self, vehicle: Vehicle, msg: Any) -> None:
        count = 0
        if msg.mission_type == mav.MAV_MISSION_TYPE_MISSION:
            count = 1 + len(self.fleet.mission_of(vehicle))  # home, then the items
        self.link.send(vehicle).mission_count_send(
            msg.get_srcSystem(), msg.get_srcComponent(), count, msg.mission_type
        )

    def mission_request(self, vehicle: Vehicle, msg: Any) -> None:
        mission = self.fleet.mission_of(vehicle)
        if msg.mission_type != mav.MAV_MISSION_TYPE_MISSION or not 0 <= msg.seq <= len(mission):
            self._ack(vehicle, msg, mav.MAV_MISSION_INVALID_SEQUENCE, f"no item {msg.seq}")
            return
        frame, command, params, (lat, lon, alt_m) = self._download_item(vehicle, mission, msg.seq)
        send = self.link.send(vehicle)
        target = (msg.get_srcSystem(), msg.get_srcComponent())
        if msg.get_type() == "MISSION_REQUEST":  # legacy: float latitude and longitude
            send.mission_item_send(
                *target, msg.seq, frame, command, 0, 1, *params, lat, lon, alt_m, msg.mission_type
            )
        else:
            send.mission_item_int_send(
                *target,
                msg.seq,
                frame,
                command,
                0,
                1,
                *params,
                round(lat * 1e7),
                round(lon * 1e7),
                alt_m,
                msg.mission_type,
            )

    def _download_item(
        self, vehicle: Vehicle, mission: list[MissionItem], seq: int
    ) -> tuple[int, int, tuple[float, float, float, float], tuple[float, float, float]]:
        """A MAVLink item (frame, command, params 1-4, position) of the vehicle's mission."""
        if seq == 0:
            lat, lon, alt_ft = vehicle.home or (0.0, 0.0, 0.0)
            home = (lat, lon, alt_ft * M_PER_FT)
            return mav.MAV_FRAME_GLOBAL, mav.MAV_CMD_NAV_WAYPOINT, (0, 0, 0, 0), home
        item = mission[seq - 1]
        command = _COMMAND_IDS[item.command]
        if item.command == "jump":
            return mav.MAV_FRAME_MISSION, command, (item.jump_to + 1, item.repeat, 0, 0), (0, 0, 0)
        if item.command == "change_altitude":
            altitude = (item.altitude_ft * M_PER_FT, mav.MAV_FRAME_GLOBAL, 0, 0)
            return mav.MAV_FRAME_MISSION, command, altitude, (0, 0, 0)
        radius = item.radius_m or 0.0
        if item.command == "waypoint":
            params = (0.0, radius, 0.0, math.nan)
        else:
            first = item.turns or item.time_s or 0.0
            params = (first, 0.0, radius if item.clockwise else -radius, math.nan)
        alt_m = 0.0 if item.altitude_ft is None else item.altitude_ft * M_PER_FT
        position = (item.latitude_deg or 0.0, item.longitude_deg or 0.0, alt_m)
        return mav.MAV_FRAME_GLOBAL, command, params, position

    # -- upload ---------------------------------------------------------------------------------

    def mission_count(self, vehicle: Vehicle, msg: Any) -> None:
        if msg.mission_type != mav.MAV_MISSION_TYPE_MISSION:
            self._ack(vehicle, msg, mav.MAV_MISSION_UNSUPPORTED, "fences and rally points: none")
            return
        if msg.count > MAX_MISSION_ITEMS + 1:
            reason = f"at most {MAX_MISSION_ITEMS} items"
            self._ack(vehicle, msg, mav.MAV_MISSION_NO_SPACE, reason)
            return
        if self.fleet.agent_of(vehicle) is None:
            self._ack(vehicle, msg, mav.MAV_MISSION_DENIED, "no autopilot flies this aircraft")
            return
        if msg.count == 0:
            self._finish(vehicle, msg, [])
            return
        vehicle.upload = Upload(msg.get_srcSystem(), msg.get_srcComponent(), msg.count)
        self._request_next(vehicle)

    def mission_item(self, vehicle: Vehicle, msg: Any) -> None:
        if msg.current == 2 and vehicle.upload is None:  # a guided goto, not a mission item
            self._goto(vehicle, msg)
            return
        upload = vehicle.upload
        if upload is None or msg.mission_type != mav.MAV_MISSION_TYPE_MISSION:
            self._ack(vehicle, msg, mav.MAV_MISSION_OPERATION_CANCELLED, "no upload under way")
            return
        if msg.seq != upload.expected:
            self._request_next(vehicle)  # lost or repeated: ask again for the one we need
            return
        if msg.seq > 0:  # item 0 is home: read, not flown
            try:
                upload.items.append(self._mission_item(vehicle, msg))
            except MissionError as exc:
                vehicle.upload = None
                self._ack(vehicle, msg, exc.result, f"item {msg.seq}: {exc}")
                return
        upload.expected += 1
        if upload.expected < upload.count:
            self._request_next(vehicle)
            return
        vehicle.upload = None
        self._finish(vehicle, msg, upload.items)

    def expire_uploads(self, vehicle: Vehicle, now: float) -> None:
        """Drop an upload whose GCS stopped sending (its next request is re-sent until then)."""
        upload = vehicle.upload
        if upload is not None and now > upload.deadline:
            vehicle.upload = None
            self.link.statustext(vehicle, mav.MAV_SEVERITY_WARNING, "mission upload timed out")

    def _request_next(self, vehicle: Vehicle) -> None:
        upload = vehicle.upload
        upload.deadline = time.monotonic() + UPLOAD_TIMEOUT_S
        self.link.send(vehicle).mission_request_int_send(
            upload.system, upload.component, upload.expected, mav.MAV_MISSION_TYPE_MISSION
        )

    def _finish(self, vehicle: Vehicle, msg: Any, items: list[MissionItem]) -> None:
        reason = check_mission(items)
        if reason is None:
            reason = self.fleet.navigate(vehicle, AgentNavigate(mission=items))
        if reason is not None:
            self._ack(vehicle, msg, mav.MAV_MISSION_DENIED, reason)
            return
        self._ack(vehicle, msg, mav.MAV_MISSION_ACCEPTED, None)
        self.link.statustext(vehicle, mav.MAV_SEVERITY_INFO, f"mission of {len(items)} items")

    def _mission_item(self, vehicle: Vehicle, msg: Any) -> MissionItem:
        """The bus's item for a MAVLink one; :class:`MissionError` if it cannot be flown."""
        name = _NAV_COMMANDS.get(msg.command)
        if msg.command in _REFUSED_COMMANDS:
            raise MissionError(mav.MAV_MISSION_UNSUPPORTED, _REFUSED_COMMANDS[msg.command])
        if msg.command == mav.MAV_CMD_DO_JUMP:
            return _item(command="jump", jump_to=int(msg.param1) - 1, repeat=int(msg.param2))
        if msg.command == mav.MAV_CMD_DO_CHANGE_ALTITUDE:
            frame = int(msg.param2)
            altitude = _altitude_ft(vehicle, msg.param1, frame)
            return _item(command="change_altitude", altitude_ft=altitude)
        if name is None:
            raise MissionError(mav.MAV_MISSION_UNSUPPORTED, f"command {msg.command} is not flown")
        if name == "return_to_launch":
            return _item(command=name)
        lat, lon = _position(msg)
        fields: dict[str, Any] = {"latitude_deg": lat, "longitude_deg": lon}
        if math.isfinite(msg.z):
            fields["altitude_ft"] = _altitude_ft(vehicle, msg.z, msg.frame)
        if name == "waypoint":
            if msg.param2 > 0:
                fields["radius_m"] = msg.param2
        else:
            if msg.param3 != 0:
                fields["radius_m"] = abs(msg.param3)
            fields["clockwise"] = msg.param3 >= 0
            if name == "loiter_turns":
                fields["turns"] = msg.param1
            elif name == "loiter_time":
                fields["time_s"] = msg.param1
        return _item(command=name, **fields)

    def _goto(self, vehicle: Vehicle, msg: Any) -> None:
        try:
            command = guided_command(*_position(msg), _altitude_ft(vehicle, msg.z, msg.frame))
        except MissionError as exc:
            self._ack(vehicle, msg, exc.result, f"guided: {exc}")
            return
        except ValueError as exc:  # out of range
            self._ack(vehicle, msg, mav.MAV_MISSION_INVALID, f"guided: {exc}")
            return
        reason = self.fleet.navigate(vehicle, command)
        if reason is not None:
            self._ack(vehicle, msg, mav.MAV_MISSION_DENIED, reason)
            return
        self._ack(vehicle, msg, mav.MAV_MISSION_ACCEPTED, None)

    # -- the rest -------------------------------------------------------------------------------

    def mission_clear_all(self, vehicle: Vehicle, msg: Any) -> None:
        if msg.mission_type != mav.MAV_MISSION_TYPE_MISSION:
            self._ack(vehicle, msg, mav.MAV_MISSION_ACCEPTED, None)  # nothing there to clear
            return
        vehicle.upload = None
        self._finish(vehicle, msg, [])

    def mission_set_current(self, vehicle: Vehicle, msg: Any) -> None:
        reason = self.fleet.set_mission_current(vehicle, msg.seq)
        if reason is not None:
            self.link.statustext(vehicle, mav.MAV_SEVERITY_WARNING, reason)
            return
        self.link.send(vehicle).mission_current_send(msg.seq)

    def announce(self, vehicle: Vehicle) -> bool:
        """``MISSION_ITEM_REACHED`` for each item the autopilot reached since the last call,
        in order; True if there were any (the item flown has changed)."""
        for index in vehicle.reached:
            self.link.send(vehicle).mission_item_reached_send(index + 1)
        announced = bool(vehicle.reached)
        vehicle.reached.clear()
        return announced

    def _ack(self, vehicle: Vehicle, msg: Any, result: int, reason: str | None) -> None:
        self.link.send(vehicle).mission_ack_send(
            msg.get_srcSystem(), msg.get_srcComponent(), result, msg.mission_type
        )
        if reason is not None:
            self.link.statustext(vehicle, mav.MAV_SEVERITY_WARNING, reason)


def _altitude_ft(vehicle: Vehicle, altitude_m: float, frame: int) -> float:
    """:meth:`Vehicle.altitude_ft`, its refusals as :class:`MissionError`."""
    try:
        return vehicle.altitude_ft(altitude_m, frame)
    except FrameError as exc:
        raise MissionError(mav.MAV_MISSION_UNSUPPORTED_FRAME, str(exc)) from None
    except ValueError as exc:
        raise MissionError(mav.MAV_MISSION_DENIED, str(exc)) from None


def _position(msg: Any) -> tuple[float, float]:
    """A MISSION_ITEM(_INT)'s latitude and longitude; :class:`MissionError` for none."""
    scale = 1e7 if msg.get_type() == "MISSION_ITEM_INT" else 1.0
    lat, lon = msg.x / scale, msg.y / scale
    if not (math.isfinite(lat) and math.isfinite(lon)) or (lat == 0 and lon == 0):
        raise MissionError(mav.MAV_MISSION_INVALID_PARAM5_X, "a position is needed")
    return lat, lon


def _item(**fields: Any) -> MissionItem:
    """A :class:`MissionItem` checked as the bus checks it (ranges), or :class:`MissionError`."""
    try:
        return msgspec.convert(fields, MissionItem)
    except msgspec.ValidationError as exc:
        raise MissionError(mav.MAV_MISSION_INVALID, str(exc)) from None


def _ignore(vehicle: Vehicle, msg: Any) -> None:
    return None
