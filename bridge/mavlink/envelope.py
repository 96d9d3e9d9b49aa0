"""The target values a ground station may command, shared by the commands and the parameters
that set an autopilot's target."""

from __future__ import annotations

import math
from dataclasses import dataclass


@dataclass(frozen=True)
class Envelope:
    """Target values a GCS may command; anything else is ``DENIED``."""

    min_altitude_ft: float = 1000.0
    max_altitude_ft: float = 12_000.0

    def check_altitude(self, altitude_ft: float) -> str | None:
        """The reason ``altitude_ft`` is refused, or ``None``."""
        if not math.isfinite(altitude_ft):
            return "altitude is not a number"
        if not self.min_altitude_ft <= altitude_ft <= self.max_altitude_ft:
            return (
                f"altitude {altitude_ft:.0f} ft outside "
                f"{self.min_altitude_ft:.0f}-{self.max_altitude_ft:.0f} ft"
            )
        return None

    @staticmethod
    def check_heading(heading_deg: float) -> str | None:
        if not math.isfinite(heading_deg) or not 0.0 <= heading_deg <= 360.0:
            return f"heading {heading_deg} outside 0-360 deg"
        return None
