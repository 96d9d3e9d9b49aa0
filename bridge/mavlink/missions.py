"""The mission protocol: a vehicle has no mission, so ``MISSION_REQUEST_LIST`` (of any mission
type) is answered with ``MISSION_COUNT`` 0 and a GCS's download ends there."""

from __future__ import annotations

from typing import Any

from bridge.mavlink.dialect import mav
from bridge.mavlink.fleet import Vehicle
from bridge.mavlink.link import Link, MessageHandler


class Missions:
    """Answers ``MISSION_REQUEST_LIST``."""

    def __init__(self, link: Link) -> None:
        self.link = link

    def messages(self) -> dict[int, MessageHandler]:
        return {mav.MAVLINK_MSG_ID_MISSION_REQUEST_LIST: self.mission_request_list}

    def mission_request_list(self, vehicle: Vehicle, msg: Any) -> None:
        self.link.send(vehicle).mission_count_send(
            msg.get_srcSystem(), msg.get_srcComponent(), 0, msg.mission_type
        )
