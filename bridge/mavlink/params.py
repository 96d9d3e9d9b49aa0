"""The parameter protocol over :data:`PARAMETERS`: a vehicle's targets and airspeed, and
whether an autopilot flies it. Writing a ``TGT_*`` parameter sets the autopilot's target, as
the target commands do; every request and write is answered with the value in force."""

from __future__ import annotations

import math
from typing import Any

from bridge.mavlink.dialect import mav
from bridge.mavlink.envelope import Envelope
from bridge.mavlink.fleet import Fleet, Vehicle
from bridge.mavlink.link import Link, MessageHandler

# The parameters: (name, telemetry field, writable target field or None).
PARAMETERS: tuple[tuple[str, str, str | None], ...] = (
    ("TGT_HDG_DEG", "target_heading_deg", "heading_deg"),
    ("TGT_ALT_FT", "target_altitude_ft", "altitude_ft"),
    ("ARSPD_KCAS", "airspeed_kcas", None),
    ("AP_ENGAGED", "", None),
)


class Params:
    """Answers ``PARAM_REQUEST_LIST``, ``PARAM_REQUEST_READ`` and ``PARAM_SET``."""

    def __init__(self, link: Link, fleet: Fleet, envelope: Envelope) -> None:
        self.link, self.fleet, self.envelope = link, fleet, envelope

    def messages(self) -> dict[int, MessageHandler]:
        return {
            mav.MAVLINK_MSG_ID_PARAM_REQUEST_LIST: self.param_request_list,
            mav.MAVLINK_MSG_ID_PARAM_REQUEST_READ: self.param_request_read,
            mav.MAVLINK_MSG_ID_PARAM_SET: self.param_set,
        }

    def param_request_list(self, vehicle: Vehicle, msg: Any) -> None:
        agent = self.fleet.agent_of(vehicle)
        if agent is not None:
            self.link.statustext(vehicle, mav.MAV_SEVERITY_INFO, f"policy {agent.policy}")
        for index in range(len(PARAMETERS)):
            self._param_value(vehicle, index)

    def param_request_read(self, vehicle: Vehicle, msg: Any) -> None:
        index = _param_index(msg.param_id) if msg.param_index < 0 else msg.param_index
        if index is not None and 0 <= index < len(PARAMETERS):
            self._param_value(vehicle, index)

    def param_set(self, vehicle: Vehicle, msg: Any) -> None:
        index = _param_index(msg.param_id)
        if index is None:
            return
        name, _, writable = PARAMETERS[index]
        if writable is None:
            self.link.statustext(vehicle, mav.MAV_SEVERITY_WARNING, f"{name} is read-only")
        else:
            check = (
                self.envelope.check_heading
                if writable == "heading_deg"
                else self.envelope.check_altitude
            )
            reason = check(msg.param_value) or self.fleet.retarget(
                vehicle, {writable: msg.param_value}
            )
            if reason is not None:
                self.link.statustext(vehicle, mav.MAV_SEVERITY_WARNING, f"{name}: {reason}")
        self._param_value(vehicle, index)  # the value now in force, as the protocol asks

    def _param_value(self, vehicle: Vehicle, index: int) -> None:
        name, source, _ = PARAMETERS[index]
        if source:
            value = float(vehicle.telemetry.get(source, math.nan))
        else:
            value = 0.0 if self.fleet.agent_of(vehicle) is None else 1.0
        self.link.send(vehicle).param_value_send(
            name.encode(), value, mav.MAV_PARAM_TYPE_REAL32, len(PARAMETERS), index
        )


def _param_index(param_id: str | bytes) -> int | None:
    name = param_id.decode(errors="replace") if isinstance(param_id, bytes) else param_id
    name = name.rstrip("\0")
    return next((i for i, (n, _, _) in enumerate(PARAMETERS) if n == name), None)
