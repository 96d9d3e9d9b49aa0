"""The MAVLink adapter: the link, the fleet and the services wired together, and the loop that
serves them.

The package is split by service, as MAVProxy's modules are: :mod:`~bridge.mavlink.dialect`
(the dialect, set up once), :mod:`~bridge.mavlink.link` (the connection, signing and the
handler types), :mod:`~bridge.mavlink.udpin` (the ``udpin`` transport, which streams to the
ground stations that talk to it), :mod:`~bridge.mavlink.fleet` (the vehicles and the bus),
:mod:`~bridge.mavlink.streams`, :mod:`~bridge.mavlink.commands`,
:mod:`~bridge.mavlink.params`, :mod:`~bridge.mavlink.missions` and :mod:`~bridge.mavlink.ftp`.
Each service takes the link (and the fleet, if it needs the bus) and exposes its table of
message handlers; the streams add their command handlers to the commands' table. Nothing a
peer sends stops :meth:`MavlinkAdapter.run`: a sample, message or encoding that fails is
counted in ``counts["bad"]`` (and logged once per key) and the loop goes on.
"""

from __future__ import annotations

import threading
import time
from typing import Any

import zenoh

from bridge.mavlink.commands import Commands
from bridge.mavlink.dialect import mav
from bridge.mavlink.envelope import Envelope
from bridge.mavlink.fleet import Fleet, Vehicle
from bridge.mavlink.ftp import Ftp
from bridge.mavlink.link import DEFAULT_OUT, Link, MessageHandler
from bridge.mavlink.missions import Missions
from bridge.mavlink.params import Params
from bridge.mavlink.streams import STREAMS, Streams
from bridge.protocol import DEFAULT_PREFIX


class MavlinkAdapter:
    """Presents the aircraft on ``session`` as MAVLink vehicles on ``out``; call :meth:`run`.

    Zenoh callbacks only queue what they receive; one thread (:meth:`run`) owns the MAVLink
    connection (pymavlink's ``send`` is not thread-safe) and the vehicles.
    """

    def __init__(
        self,
        session: zenoh.Session,
        out: str = DEFAULT_OUT,
        signing_key: bytes | None = None,
        sim: str = "c172",
        prefix: str = DEFAULT_PREFIX,
        envelope: Envelope | None = None,
    ) -> None:
        self.link = Link(out, signing_key)
        self.fleet = Fleet(session, sim, prefix, STREAMS, self.link.reject)
        envelope = envelope or Envelope()
        self.streams = Streams(self.link, self.fleet)
        commands = Commands(self.link, self.fleet, envelope, self.streams.commands())
        self.missions = Missions(self.link, self.fleet)
        # Every message a vehicle answers, by message id, to its service's handler.
        self.handlers: dict[int, MessageHandler] = {
            **self.streams.messages(),
            **commands.messages(),
            **Params(self.link, self.fleet, envelope).messages(),
            **self.missions.messages(),
            **Ftp(self.link).messages(),
        }
        self.ground_stations: set[tuple[int, int]] = set()  # (system, component) heard from
        self.stop = threading.Event()

    @property
    def conn(self) -> Any:
        """The pymavlink connection."""
        return self.link.conn

    @property
    def vehicles(self) -> dict[tuple[str, int], Vehicle]:
        """The vehicles, by (bridge, instance)."""
        return self.fleet.vehicles

    @property
    def counts(self) -> dict[str, int]:
        """Commands by result, and bad input (samples, messages, telemetry)."""
        return self.link.counts

    @property
    def sent(self) -> int:
        """MAVLink messages sent, over every vehicle."""
        return self.link.sent

    @property
    def rejected_signatures(self) -> int:
        """Messages refused for a missing or bad signature."""
        return self.link.rejected_signatures

    def close(self) -> None:
        self.fleet.close()
        self.link.close()

    def run(self) -> None:
        """Serve until :attr:`stop` is set."""
        while not self.stop.is_set():
            self.fleet.drain()
            self.fleet.fetch_missing_telemetry()
            self._receive()
            now = time.monotonic()
            wake = now + 0.05
            for vehicle in list(self.fleet.vehicles.values()):
                self._tell(vehicle, now)
                wake = min(wake, self.streams.send_due(vehicle, now))
            self.link.wait(max(0.0, wake - time.monotonic()))

    def _tell(self, vehicle: Vehicle, now: float) -> None:
        """What the bus says a GCS should hear at once: episode ends, items reached, uploads
        given up."""
        for severity, text in vehicle.notices:
            self.link.statustext(vehicle, severity, text)
        vehicle.notices.clear()
        if self.missions.announce(vehicle):
            self.streams.send_message(vehicle, mav.MAVLINK_MSG_ID_MISSION_CURRENT)
        self.missions.expire_uploads(vehicle, now)

    def _receive(self) -> None:
        for msg in self.link.receive():
            msg_id = msg.get_msgId()
            if msg_id == mav.MAVLINK_MSG_ID_HEARTBEAT:
                self.ground_stations.add((msg.get_srcSystem(), msg.get_srcComponent()))
            handler = self.handlers.get(msg_id)
            if handler is None:
                continue
            target = getattr(msg, "target_system", 0)
            for vehicle in list(self.fleet.vehicles.values()):
                if target in (0, vehicle.sysid):
                    try:
                        handler(vehicle, msg)
                    except Exception as exc:  # a message no handler can use must not stop us
                        self.link.reject(msg.get_type(), exc)
