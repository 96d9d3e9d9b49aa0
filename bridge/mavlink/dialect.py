"""The MAVLink every module of the adapter, and the monitor, speaks: MAVLink 2 in ArduPilot's
``ardupilotmega`` dialect (``common`` and the ``GUIDED_CHANGE_*`` commands).

pymavlink picks the wire version when it is first imported and the module behind
``mavutil.mavlink`` when the dialect is set, so both happen here, in one place: import
``mav`` and ``mavutil`` from this module, not from pymavlink.
"""

from __future__ import annotations

import os

os.environ.setdefault("MAVLINK20", "1")  # pymavlink picks the wire version at import
from pymavlink import mavutil

DIALECT = "ardupilotmega"  # common + the GUIDED_CHANGE_* commands
mavutil.set_dialect(DIALECT)
mav = mavutil.mavlink
