"""Each vehicle's streams (:data:`STREAMS`) and their encoders, and the requests that change
them or ask for one message: ``SET_MESSAGE_INTERVAL`` / ``GET_MESSAGE_INTERVAL``,
``REQUEST_DATA_STREAM``, ``REQUEST_MESSAGE`` (and the older ``REQUEST_AUTOPILOT_CAPABILITIES``
and ``GET_HOME_POSITION``).
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from typing import Any

from bridge.mavlink.dialect import mav
from bridge.mavlink.fleet import MODE_MANUAL, MODE_PAUSED, Fleet, Vehicle
from bridge.mavlink.link import CommandHandler, Link, MessageHandler, Outcome
from sim.units import M_PER_FT, MPS_PER_KT

# Default stream intervals in seconds, by message id.
STREAMS: dict[int, float] = {
    mav.MAVLINK_MSG_ID_HEARTBEAT: 1.0,
    mav.MAVLINK_MSG_ID_SYS_STATUS: 1.0,
    mav.MAVLINK_MSG_ID_ATTITUDE: 1.0 / 20,
    mav.MAVLINK_MSG_ID_GLOBAL_POSITION_INT: 1.0 / 5,
    mav.MAVLINK_MSG_ID_GPS_RAW_INT: 1.0 / 5,
    mav.MAVLINK_MSG_ID_VFR_HUD: 1.0 / 4,
    mav.MAVLINK_MSG_ID_HOME_POSITION: 2.0,
    mav.MAVLINK_MSG_ID_MISSION_CURRENT: 1.0,
    mav.MAVLINK_MSG_ID_NAV_CONTROLLER_OUTPUT: 1.0,
}
# REQUEST_DATA_STREAM groups (ArduPilot's tables, restricted to what this vehicle sends).
DATA_STREAMS: dict[int, tuple[int, ...]] = {
    mav.MAV_DATA_STREAM_EXTENDED_STATUS: (
        mav.MAVLINK_MSG_ID_SYS_STATUS,
        mav.MAVLINK_MSG_ID_GPS_RAW_INT,
        mav.MAVLINK_MSG_ID_MISSION_CURRENT,
        mav.MAVLINK_MSG_ID_NAV_CONTROLLER_OUTPUT,
    ),
    mav.MAV_DATA_STREAM_POSITION: (mav.MAVLINK_MSG_ID_GLOBAL_POSITION_INT,),
    mav.MAV_DATA_STREAM_EXTRA1: (mav.MAVLINK_MSG_ID_ATTITUDE,),
    mav.MAV_DATA_STREAM_EXTRA2: (mav.MAVLINK_MSG_ID_VFR_HUD,),
}
DATA_STREAMS[mav.MAV_DATA_STREAM_ALL] = tuple(m for ms in DATA_STREAMS.values() for m in ms)
CAPABILITIES = (
    mav.MAV_PROTOCOL_CAPABILITY_MAVLINK2
    | mav.MAV_PROTOCOL_CAPABILITY_COMMAND_INT
    | mav.MAV_PROTOCOL_CAPABILITY_PARAM_FLOAT
)
MIN_INTERVAL_S = 0.01  # streams run at most at 100 Hz


class Streams:
    """Sends each vehicle's streams when due (:meth:`send_due`), and what a GCS asks for."""

    def __init__(self, link: Link, fleet: Fleet) -> None:
        self.link, self.fleet = link, fleet
        self._started = time.monotonic()
        self._encoders: dict[int, Callable[[Vehicle], None]] = {
            mav.MAVLINK_MSG_ID_HEARTBEAT: self._heartbeat,
            mav.MAVLINK_MSG_ID_SYS_STATUS: self._sys_status,
            mav.MAVLINK_MSG_ID_ATTITUDE: self._attitude,
            mav.MAVLINK_MSG_ID_GLOBAL_POSITION_INT: self._global_position,
            mav.MAVLINK_MSG_ID_GPS_RAW_INT: self._gps_raw,
            mav.MAVLINK_MSG_ID_VFR_HUD: self._vfr_hud,
            mav.MAVLINK_MSG_ID_HOME_POSITION: self._home_position,
            mav.MAVLINK_MSG_ID_AUTOPILOT_VERSION: self._autopilot_version,
            mav.MAVLINK_MSG_ID_MISSION_CURRENT: self._mission_current,
            mav.MAVLINK_MSG_ID_NAV_CONTROLLER_OUTPUT: self._nav_controller_output,
        }

    def messages(self) -> dict[int, MessageHandler]:
        return {mav.MAVLINK_MSG_ID_REQUEST_DATA_STREAM: self.request_data_stream}

    def commands(self) -> dict[int, CommandHandler]:
        return {
            mav.MAV_CMD_SET_MESSAGE_INTERVAL: self.set_message_interval,
            mav.MAV_CMD_GET_MESSAGE_INTERVAL: self.get_message_interval,
            mav.MAV_CMD_REQUEST_MESSAGE: self.request_message,
            mav.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES: self.request_autopilot_capabilities,
            mav.MAV_CMD_GET_HOME_POSITION: self.get_home_position,
        }

    # -- sending --------------------------------------------------------------------------------

    def send_due(self, vehicle: Vehicle, now: float) -> float:
        """Send the streams that are due; return when the next one is."""
        wake = math.inf
        for msg_id, interval in vehicle.intervals.items():
            if interval <= 0:
                continue
            due = vehicle.due.get(msg_id, now)
            if due <= now:
                self.send_message(vehicle, msg_id)
                due += interval
                if due < now:  # fell behind (a slow query): restart the schedule
                    due = now + interval
                vehicle.due[msg_id] = due
            wake = min(wake, due)
        return wake

    def send_message(self, vehicle: Vehicle, msg_id: int) -> bool:
        """Send one message of a stream (or one asked for); False if this vehicle has none."""
        encoder = self._encoders.get(msg_id)
        if encoder is None or (msg_id != mav.MAVLINK_MSG_ID_HEARTBEAT and not vehicle.telemetry):
            return False
        try:
            encoder(vehicle)
        except Exception as exc:  # the last line of defence: the other messages still go
            self.link.reject(mav.mavlink_map[msg_id].msgname, exc)
            return False
        return True

    # -- the requests ---------------------------------------------------------------------------

    def request_data_stream(self, vehicle: Vehicle, msg: Any) -> None:
        for msg_id in DATA_STREAMS.get(msg.req_stream_id, ()):
            on = msg.start_stop and msg.req_message_rate > 0
            rate = min(msg.req_message_rate, 1.0 / MIN_INTERVAL_S)
            vehicle.intervals[msg_id] = 1.0 / rate if on else -1.0
            vehicle.due[msg_id] = time.monotonic()

    def set_message_interval(
        self, vehicle: Vehicle, p: tuple[float, ...], frame: int | None
    ) -> Outcome:
        msg_id, interval_us = int(p[0]), p[1]
        if msg_id not in STREAMS:
            return Outcome(mav.MAV_RESULT_UNSUPPORTED)
        if 0 < interval_us < MIN_INTERVAL_S * 1e6 or not math.isfinite(interval_us):
            return Outcome(mav.MAV_RESULT_DENIED)
        if interval_us == 0:
            vehicle.intervals[msg_id] = STREAMS[msg_id]
        else:
            vehicle.intervals[msg_id] = -1.0 if interval_us < 0 else interval_us / 1e6
        vehicle.due[msg_id] = time.monotonic()
        return Outcome(mav.MAV_RESULT_ACCEPTED)

    def get_message_interval(
        self, vehicle: Vehicle, p: tuple[float, ...], frame: int | None
    ) -> Outcome:
        msg_id = int(p[0])
        interval = vehicle.intervals.get(msg_id)
        if interval is None:
            return Outcome(mav.MAV_RESULT_UNSUPPORTED)
        us = -1 if interval <= 0 else round(interval * 1e6)
        return Outcome(
            mav.MAV_RESULT_ACCEPTED,
            lambda: self.link.send(vehicle).message_interval_send(msg_id, us),
        )

    def request_message(self, vehicle: Vehicle, p: tuple[float, ...], frame: int | None) -> Outcome:
        return self._once(vehicle, int(p[0]))

    def request_autopilot_capabilities(
        self, vehicle: Vehicle, p: tuple[float, ...], frame: int | None
    ) -> Outcome:
        return self._once(vehicle, mav.MAVLINK_MSG_ID_AUTOPILOT_VERSION)

    def get_home_position(
        self, vehicle: Vehicle, p: tuple[float, ...], frame: int | None
    ) -> Outcome:
        return self._once(vehicle, mav.MAVLINK_MSG_ID_HOME_POSITION)

    def _once(self, vehicle: Vehicle, msg_id: int) -> Outcome:
        """Send message ``msg_id`` once, after the acknowledgement."""
        if msg_id not in self._encoders or not vehicle.telemetry:
            return Outcome(mav.MAV_RESULT_UNSUPPORTED)
        return Outcome(mav.MAV_RESULT_ACCEPTED, lambda: self.send_message(vehicle, msg_id))

    # -- the encoders ---------------------------------------------------------------------------

    def _boot_ms(self) -> int:
        return int((time.monotonic() - self._started) * 1000) & 0xFFFFFFFF

    def _heartbeat(self, vehicle: Vehicle) -> None:
        mode = self.fleet.mode_of(vehicle)
        airborne = bool(vehicle.telemetry) and not vehicle.telemetry.get("on_ground", True)
        base = mav.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
        if airborne:
            base |= mav.MAV_MODE_FLAG_SAFETY_ARMED
        if mode not in (MODE_MANUAL, MODE_PAUSED):  # the autopilot flies: ArduPlane's flags
            base |= mav.MAV_MODE_FLAG_GUIDED_ENABLED | mav.MAV_MODE_FLAG_STABILIZE_ENABLED
        status = mav.MAV_STATE_ACTIVE if airborne and mode != MODE_PAUSED else mav.MAV_STATE_STANDBY
        self.link.send(vehicle).heartbeat_send(
            mav.MAV_TYPE_FIXED_WING, mav.MAV_AUTOPILOT_GENERIC, base, mode, status
        )

    def _sys_status(self, vehicle: Vehicle) -> None:
        sensors = (
            mav.MAV_SYS_STATUS_SENSOR_3D_GYRO
            | mav.MAV_SYS_STATUS_SENSOR_3D_ACCEL
            | mav.MAV_SYS_STATUS_SENSOR_ABSOLUTE_PRESSURE
            | mav.MAV_SYS_STATUS_SENSOR_DIFFERENTIAL_PRESSURE
            | mav.MAV_SYS_STATUS_SENSOR_GPS
        )
        # The geofence health bit is set without a fence, as ArduPilot does: "no breach".
        health = sensors | mav.MAV_SYS_STATUS_GEOFENCE
        # No battery on a simulated fuel engine: UINT16_MAX / -1 mean "not measured".
        self.link.send(vehicle).sys_status_send(
            sensors, sensors, health, 0, 0xFFFF, -1, -1, 0, 0, 0, 0, 0, 0
        )

    def _attitude(self, vehicle: Vehicle) -> None:
        t = vehicle.telemetry
        yaw = math.radians((t["heading_true_deg"] + 180.0) % 360.0 - 180.0)
        self.link.send(vehicle).attitude_send(
            self._boot_ms(),
            math.radians(t["roll_deg"]),
            math.radians(t["pitch_deg"]),
            yaw,
            math.radians(t["roll_rate_dps"]),
            math.radians(t["pitch_rate_dps"]),
            math.radians(t["yaw_rate_dps"]),
        )

    def _global_position(self, vehicle: Vehicle) -> None:
        t = vehicle.telemetry
        home_ft = vehicle.home[2] if vehicle.home else t["altitude_ft"]
        self.link.send(vehicle).global_position_int_send(
            self._boot_ms(),
            round(t["latitude_deg"] * 1e7),
            round(t["longitude_deg"] * 1e7),
            round(t["altitude_ft"] * M_PER_FT * 1000),
            round((t["altitude_ft"] - home_ft) * M_PER_FT * 1000),
            _cm_s(t["velocity_north_fps"] * M_PER_FT),
            _cm_s(t["velocity_east_fps"] * M_PER_FT),
            _cm_s(t["velocity_down_fps"] * M_PER_FT),
            round(t["heading_true_deg"] * 100) % 36000,
        )

    def _gps_raw(self, vehicle: Vehicle) -> None:
        t = vehicle.telemetry
        track = math.degrees(math.atan2(t["velocity_east_fps"], t["velocity_north_fps"])) % 360
        self.link.send(vehicle).gps_raw_int_send(
            int(time.time() * 1e6),
            mav.GPS_FIX_TYPE_3D_FIX,
            round(t["latitude_deg"] * 1e7),
            round(t["longitude_deg"] * 1e7),
            round(t["altitude_ft"] * M_PER_FT * 1000),
            100,  # HDOP 1.0
            100,
            min(0xFFFE, round(t["groundspeed_kts"] * MPS_PER_KT * 100)),
            round(track * 100) % 36000,
            12,
        )

    def _vfr_hud(self, vehicle: Vehicle) -> None:
        t = vehicle.telemetry
        self.link.send(vehicle).vfr_hud_send(
            t["airspeed_kcas"] * MPS_PER_KT,
            t["groundspeed_kts"] * MPS_PER_KT,
            round(t["heading_true_deg"]) % 360,
            round(100 * min(1.0, max(0.0, t["throttle"]))),
            t["altitude_ft"] * M_PER_FT,
            t["vertical_speed_fpm"] * M_PER_FT / 60.0,
        )

    def _home_position(self, vehicle: Vehicle) -> None:
        lat, lon, alt_ft = vehicle.home or (0.0, 0.0, 0.0)
        altitude_mm = round(alt_ft * M_PER_FT * 1000)
        self.link.send(vehicle).home_position_send(
            round(lat * 1e7), round(lon * 1e7), altitude_mm, 0, 0, 0, [1, 0, 0, 0], 0, 0, 0
        )

    def _autopilot_version(self, vehicle: Vehicle) -> None:
        agent = self.fleet.agent_of(vehicle)
        policy = (agent.policy if agent else "").encode()[:8].ljust(8, b"\0")
        self.link.send(vehicle).autopilot_version_send(
            CAPABILITIES, 1, 0, 0, 0, list(policy), [0] * 8, [0] * 8, 0, 0, vehicle.sysid
        )

    def _mission_current(self, vehicle: Vehicle) -> None:
        """The item flown (MAVLink's numbering: 0 is home), and the mission's length."""
        agent = self.fleet.agent_of(vehicle)
        seq = 0 if agent is None else max(0, agent.mission_current + 1)
        total = 0 if agent is None else agent.mission_items
        self.link.send(vehicle).mission_current_send(seq, total)

    def _nav_controller_output(self, vehicle: Vehicle) -> None:
        """The guidance's distance to its point and cross-track error (0 while it has none);
        the bearings are the targets the policy flies."""
        agent = self.fleet.agent_of(vehicle)
        t = vehicle.telemetry
        heading = round(t.get("target_heading_deg", t["heading_true_deg"]))
        altitude_error_m = 0.0 if agent is None else -agent.altitude_error_ft * M_PER_FT
        distance = 0 if agent is None or agent.distance_m is None else agent.distance_m
        crosstrack = 0.0 if agent is None or agent.crosstrack_m is None else agent.crosstrack_m
        self.link.send(vehicle).nav_controller_output_send(
            t["roll_deg"],
            t["pitch_deg"],
            heading,
            heading,
            min(0xFFFF, round(distance)),
            altitude_error_m,
            0.0,
            crosstrack,
        )


def _cm_s(metres_per_s: float) -> int:
    return max(-32768, min(32767, round(metres_per_s * 100)))
