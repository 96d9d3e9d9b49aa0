"""MAVLink FTP: there are no files, so every request gets a NAK at once and a GCS that tries
FTP first (MAVProxy's parameter download) falls back without waiting for a timeout."""

from __future__ import annotations

import struct
from typing import Any

from bridge.mavlink.dialect import mav
from bridge.mavlink.fleet import Vehicle
from bridge.mavlink.link import Link, MessageHandler

FTP_NAK, FTP_ERR_FILE_NOT_FOUND = 129, 10  # MAVLink FTP opcode and error code


class Ftp:
    """Answers ``FILE_TRANSFER_PROTOCOL`` with a NAK, file not found."""

    def __init__(self, link: Link) -> None:
        self.link = link

    def messages(self) -> dict[int, MessageHandler]:
        return {mav.MAVLINK_MSG_ID_FILE_TRANSFER_PROTOCOL: self.file_transfer_protocol}

    def file_transfer_protocol(self, vehicle: Vehicle, msg: Any) -> None:
        seq, session, opcode = struct.unpack_from("<HBB", bytes(msg.payload))
        header = struct.pack("<HBBBBBBI", (seq + 1) & 0xFFFF, session, FTP_NAK, 1, opcode, 0, 0, 0)
        payload = (header + bytes([FTP_ERR_FILE_NOT_FOUND])).ljust(251, b"\0")
        self.link.send(vehicle).file_transfer_protocol_send(
            0, msg.get_srcSystem(), msg.get_srcComponent(), list(payload)
        )
