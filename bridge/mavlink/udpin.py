"""``udpin``: the adapter listens, and streams to the ground stations that talk to it.

pymavlink's ``mavudp`` in ``udpin`` mode sends every message to every address a datagram came
from: one junk byte (from any address, or a spoofed one) buys the whole stream of every
vehicle, a reflected flood. :class:`GroundStations` streams only to an address that sent a
valid MAVLink message in the last :data:`SUBSCRIPTION_S` seconds; when the link signs, a
validly signed one (an unsigned ``HEARTBEAT`` is still read, but subscribes nobody).
"""

from __future__ import annotations

import contextlib
import time
from collections import deque
from typing import Any

from bridge.mavlink.dialect import mavutil

SUBSCRIPTION_S = 10.0  # a GCS heartbeats at 1 Hz: ten seconds without a valid message, it is gone
MAX_SUBSCRIBERS = 16  # spoofed valid (unsigned) heartbeats reflect to at most this many


class GroundStations(mavutil.mavudp):
    """A ``udpin`` connection on ``address`` (``host:port``) that sends only to its
    :attr:`subscribers`."""

    def __init__(self, address: str, source_system: int, source_component: int) -> None:
        super().__init__(
            address, input=True, source_system=source_system, source_component=source_component
        )
        # Junk comes back as one BAD_DATA message, not an exception per byte.
        self.mav.robust_parsing = True
        self.subscribers: dict[tuple[str, int], float] = {}  # address -> when last heard
        self._pending: deque[Any] = deque()

    def recv_msg(self) -> Any:
        """The next valid message of the last datagram read, else of one more datagram; None
        when none is waiting or it held no valid message."""
        if not self._pending:
            try:
                data, sender = self.port.recvfrom(mavutil.UDP_MAX_PACKET_LEN)
            except (BlockingIOError, ConnectionRefusedError):  # as mavudp: nothing waiting
                return None
            self._pending.extend(self._parse(data, sender))
            if not self._pending:
                return None
        msg = self._pending.popleft()
        self.post_message(msg)
        return msg

    def write(self, buf: bytes) -> None:
        """Send ``buf`` to every subscriber (pymavlink's ``send`` writes each message here)."""
        self._forget_silent()
        for address in self.subscribers:
            with contextlib.suppress(OSError):  # as mavudp: a lost datagram, not an error
                self.port.sendto(buf, address)

    def _forget_silent(self) -> None:
        now = time.monotonic()
        for address, heard in list(self.subscribers.items()):
            if now - heard > SUBSCRIPTION_S:
                del self.subscribers[address]

    def _parse(self, data: bytes, sender: tuple[str, int]) -> list[Any]:
        """The valid messages of one datagram; if there are any (one validly signed, when the
        link signs), ``sender`` is subscribed. A datagram holds whole frames, so what an
        earlier one left unparsed is dropped: it can neither delay this one's messages nor be
        taken for ``sender``'s."""
        parser = self.mav
        parser.buf, parser.buf_index = bytearray(), 0
        messages = []
        msg = parser.parse_char(data)
        while msg is not None:
            if msg.get_type() != "BAD_DATA":
                messages.append(msg)
            msg = parser.parse_char(b"")
        self._forget_silent()
        signed = parser.signing.secret_key is None or any(m.get_signed() for m in messages)
        room = sender in self.subscribers or len(self.subscribers) < MAX_SUBSCRIBERS
        if messages and signed and room:
            self.subscribers[sender] = time.monotonic()
        return messages
