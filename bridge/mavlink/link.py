"""The MAVLink connection every vehicle shares, and what each service module is handed: the
link speaks as one vehicle or another (:meth:`Link.send`), signs what it sends when it has a
key, and keeps the counters the services share (:meth:`Link.reject` counts what could not be
used). The services' handler types live here too: a service exposes a table of
:data:`MessageHandler` by message id, and may add :data:`CommandHandler` by command id to the
commands'.
"""

from __future__ import annotations

import contextlib
import hashlib
import hmac
import logging
import select
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from bridge.mavlink.dialect import DIALECT, mav, mavutil
from bridge.mavlink.fleet import Vehicle
from bridge.mavlink.udpin import GroundStations

DEFAULT_OUT = "udpout:127.0.0.1:14550"
UNSIGNED_ALLOWED = frozenset({mav.MAVLINK_MSG_ID_HEARTBEAT, mav.MAVLINK_MSG_ID_RADIO_STATUS})
LISTEN_KINDS = ("udpin", "udp")  # pymavlink's notations of a UDP port that waits for a GCS
# Every other link pymavlink opens; a serial device is a path under /dev/. Anything else it
# would take for a log file to read, which is no link to a ground station.
LINK_KINDS = (*LISTEN_KINDS, "udpout", "udpbcast", "tcp", "tcpin")
LOGGED_MAX = 100  # what is logged once each: bounded, as a peer can make up bridge names
SIGNATURE_LEN = 6

log = logging.getLogger(__name__)

# A received message, handled for one vehicle it is addressed to.
MessageHandler = Callable[[Vehicle, Any], None]


@dataclass(frozen=True)
class Outcome:
    """What a command comes to: its ``MAV_RESULT``, and what to send once it is acknowledged."""

    result: int
    then: Callable[[], None] | None = None


# A COMMAND_LONG / COMMAND_INT for one vehicle: its seven parameters (a COMMAND_INT's x and y
# as degrees, NaN where unset) and the COMMAND_INT's frame (None for a COMMAND_LONG).
CommandHandler = Callable[[Vehicle, tuple[float, ...], int | None], Outcome]


def read_signing_key(path: Path) -> bytes:
    """A 32-byte MAVLink 2 signing key from ``path``: raw bytes, or 64 hex digits."""
    data = path.read_bytes()
    if len(data) == 32:
        return data
    text = data.decode("ascii", errors="replace").strip()
    try:
        key = bytes.fromhex(text)
    except ValueError:
        key = b""
    if len(key) != 32:
        raise ValueError(f"{path}: a signing key is 32 bytes or 64 hex digits")
    return key


def allow_unsigned(_mav: Any, msg_id: int) -> bool:
    """Signing callback: only a GCS's heartbeat and radio status may come unsigned."""
    return msg_id in UNSIGNED_ALLOWED


class Link:
    """The MAVLink connection ``out`` (pymavlink's notation), signed with ``signing_key`` if
    given. pymavlink's ``send`` is not thread-safe: one thread owns the link.
    """

    def __init__(self, out: str = DEFAULT_OUT, signing_key: bytes | None = None) -> None:
        kind, _, address = out.partition(":")
        if kind not in LINK_KINDS and not out.startswith("/dev/"):
            raise ValueError(
                f"MAVLink connection {out!r} is not a link: give udpout:HOST:PORT, "
                "udpin:HOST:PORT, udpbcast:, tcp:, tcpin: or a serial device /dev/..."
            )
        try:
            if kind in LISTEN_KINDS:
                self.conn = GroundStations(address, source_system=1, source_component=1)
            else:
                self.conn = mavutil.mavlink_connection(
                    out, source_system=1, source_component=1, dialect=DIALECT
                )
        except Exception as exc:  # pymavlink raises whatever its transport raises
            raise ValueError(f"cannot open MAVLink connection {out!r}: {exc}") from None
        if signing_key is not None:
            self.conn.setup_signing(signing_key, True, allow_unsigned)
            self._check_timestamp = self.conn.mav.check_signature
            self.conn.mav.check_signature = self._check_signature
        self.signing = signing_key is not None
        self._speaker: Vehicle | None = None  # the vehicle the encoder last spoke as
        # Commands by result, and input that could not be used (a sample, message or telemetry).
        self.counts = {"commands": 0, "accepted": 0, "denied": 0, "unsupported": 0, "bad": 0}
        self._logged: set[str] = set()

    @property
    def sent(self) -> int:
        """MAVLink messages sent, over every vehicle."""
        return self.conn.mav.total_packets_sent

    @property
    def rejected_signatures(self) -> int:
        """Messages refused for a missing or bad signature."""
        return self.conn.mav.signing.reject_count if self.signing else 0

    def close(self) -> None:
        self.conn.close()

    def reject(self, what: str, exc: Exception) -> None:
        """Count input (or an encoder's output) that could not be used, in ``counts["bad"]``;
        log the first of each ``what`` (a key expression, a message type), not every one."""
        self.counts["bad"] += 1
        if what not in self._logged and len(self._logged) < LOGGED_MAX:
            self._logged.add(what)
            log.warning(
                "%s: dropped (%s: %.200s); later ones only counted", what, type(exc).__name__, exc
            )

    def _check_signature(self, msgbuf: bytearray, src_system: int, src_component: int) -> bool:
        """pymavlink's check of a received signature, for a genuine one only: pymavlink records
        a stream's timestamp before it verifies the signature, so one forged frame with a
        far-future timestamp would make every later genuine frame of that stream too old."""
        # MAVLink 2: the first 6 bytes of SHA-256(key + the frame up to the signature).
        frame, signature = bytes(msgbuf[:-SIGNATURE_LEN]), bytes(msgbuf[-SIGNATURE_LEN:])
        digest = hashlib.sha256(self.conn.mav.signing.secret_key + frame).digest()
        if not hmac.compare_digest(digest[:SIGNATURE_LEN], signature):
            return False
        return self._check_timestamp(msgbuf, src_system, src_component)

    def send(self, vehicle: Vehicle) -> Any:
        """The MAVLink encoder, speaking as ``vehicle`` (with its own sequence numbers, from
        which a GCS counts lost messages)."""
        encoder = self.conn.mav
        if self._speaker is not vehicle:
            if self._speaker is not None:
                self._speaker.seq = encoder.seq
            encoder.seq, self._speaker = vehicle.seq, vehicle
        encoder.srcSystem, encoder.srcComponent = vehicle.sysid, 1
        return encoder

    def statustext(self, vehicle: Vehicle, severity: int, text: str) -> None:
        self.send(vehicle).statustext_send(severity, text.encode()[:50])

    def receive(self) -> Iterator[Any]:
        """The messages received and not yet read."""
        while True:
            try:
                msg = self.conn.recv_msg()
            except mav.MAVError:
                continue  # a bad signature or a broken frame: counted by pymavlink
            if msg is None:
                return
            yield msg

    def wait(self, timeout: float) -> None:
        """Wait up to ``timeout`` seconds for a message to arrive."""
        with contextlib.suppress(OSError, ValueError):
            select.select([self.conn.port], [], [], timeout)
