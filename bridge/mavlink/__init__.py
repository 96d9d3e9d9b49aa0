"""``skybridge mavlink``: every aircraft on the bus as a MAVLink 2 vehicle, as SITL presents one.

Each instance of every bridge (a liveliness token ``<prefix>/c172/B/i``) becomes one vehicle
with its own system id (1, 2, ... in order of appearance; component 1). Over one MAVLink
connection (``udpout:127.0.0.1:14550`` by default, where QGroundControl listens) the adapter
streams, per vehicle:

==================== ======== ==============================================================
message              default  from
==================== ======== ==============================================================
HEARTBEAT            1 Hz     fixed wing, generic autopilot; armed while airborne; custom mode
                              MANUAL (0, no autopilot flies), AUTOPILOT (1, a policy holds its
                              targets), PAUSED (2), and ArduPlane's AUTO (10), RTL (11),
                              LOITER (12), GUIDED (15)
SYS_STATUS           1 Hz     simulated sensors, all healthy
ATTITUDE             20 Hz    the last ``State`` telemetry
GLOBAL_POSITION_INT  5 Hz
GPS_RAW_INT          5 Hz     a perfect 3D fix
VFR_HUD              4 Hz
HOME_POSITION        0.5 Hz   the point under the episode's start, at the terrain's elevation
MISSION_CURRENT      1 Hz     the mission item flown (and on every item reached)
NAV_CONTROLLER_OUTPUT 1 Hz    the guidance's distance to its point and cross-track error
==================== ======== ==============================================================

The telemetry comes from the bridges' ``States`` publications (and a ``get`` query when a
vehicle appears, asked again every second until one is answered: a bridge too busy to answer
in time must not leave an idle aircraft mute); a paused or idle aircraft keeps streaming its
last state. A GCS changes the rates with ``MAV_CMD_SET_MESSAGE_INTERVAL`` or
``REQUEST_DATA_STREAM``.

QGroundControl's connect sequence is answered without timeouts: ``AUTOPILOT_VERSION``, the
parameter protocol over :data:`PARAMETERS`, the mission protocol (:mod:`~bridge.mavlink.missions`:
upload, download, clear, set current, ``MISSION_ITEM_REACHED``), ``TIMESYNC``, a NAK to every
MAVLink FTP request (there are no files) and ``COMMAND_ACK UNSUPPORTED`` for what the vehicle
does not know. ``DO_SET_MODE`` (or ``SET_MODE``) to PAUSED (2) pauses the aircraft on its
bridge; the other modes release it and put their navigation mode (``AgentNavigate``) on the
autopilot flying it, which :mod:`agent.navigation` flies: AUTO the uploaded mission, GUIDED a
point (``DO_REPOSITION``, ``SET_POSITION_TARGET_GLOBAL_INT``, MAVProxy's ``guided``) then a
circle around it, LOITER a circle where it is, RTL home and a circle over it, MANUAL nothing
(the policy stops flying). An episode's end is announced in a ``STATUSTEXT``.

Target commands (``DO_CHANGE_ALTITUDE``,
``DO_REPOSITION`` altitude and yaw, ``GUIDED_CHANGE_HEADING`` / ``_ALTITUDE``, and writes of
the ``TGT_*`` parameters) become an ``AgentTarget`` put on the target key of the agent flying
that aircraft (found from its ``AgentStatus``), acknowledged ``ACCEPTED``; values outside
:class:`Envelope`, or an aircraft no autopilot flies, are ``DENIED`` with the reason in a
``STATUSTEXT``. The policy flies heading and altitude only, so speed commands
(``DO_CHANGE_SPEED``, ``GUIDED_CHANGE_SPEED``) are denied too, as are disarming, landing and
taking off, each with its reason.

With ``--out udpin:HOST:PORT`` the adapter waits for ground stations instead, and streams to
each address that sent it a valid MAVLink message in the last 10 s (not to whatever sends a
datagram, as pymavlink's ``udpin`` does: that would reflect the stream to any forged address).

With ``--signing-key FILE`` (32 bytes, or 64 hex digits) every message sent is signed, and
every received message but a GCS ``HEARTBEAT`` or ``RADIO_STATUS`` must carry a valid
signature: the others are rejected and counted (:attr:`MavlinkAdapter.rejected_signatures`).
A stream's timestamp is taken from a genuinely signed message only, so a forged one cannot
make the GCS's later messages look replayed. In ``udpin`` mode only a signed message
subscribes its sender: an unsigned ``HEARTBEAT`` is read, but gets nothing streamed back.

Telemetry that is not a number where a streamed message needs one, or is outside what its
field carries (a latitude beyond 90 degrees), is counted and dropped: the vehicle keeps its
last good telemetry. Nothing a peer puts on the bus or sends over MAVLink stops the adapter.
"""

from bridge.mavlink.adapter import MavlinkAdapter
from bridge.mavlink.dialect import DIALECT, mav, mavutil
from bridge.mavlink.envelope import Envelope
from bridge.mavlink.fleet import MODE_AUTOPILOT, MODE_MANUAL, MODE_NAMES, MODE_PAUSED, Vehicle
from bridge.mavlink.link import DEFAULT_OUT, read_signing_key
from bridge.mavlink.params import PARAMETERS
from bridge.mavlink.streams import DATA_STREAMS, STREAMS

__all__ = [
    "DATA_STREAMS",
    "DEFAULT_OUT",
    "DIALECT",
    "MODE_AUTOPILOT",
    "MODE_MANUAL",
    "MODE_NAMES",
    "MODE_PAUSED",
    "PARAMETERS",
    "STREAMS",
    "Envelope",
    "MavlinkAdapter",
    "Vehicle",
    "mav",
    "mavutil",
    "read_signing_key",
]
