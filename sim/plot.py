"""A PNG of one flight: altitude and heading against their targets, and the four controls."""

from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")  # headless: never needs a display
import matplotlib.pyplot as plt
import numpy as np

from sim.c172 import ACTION_FIELDS
from sim.flight import ALTITUDE, HEADING_ERROR, FlightLog


def plot_flight(log: FlightLog, path: str | Path, title: str = "") -> Path:
    """Write the flight's plot to ``path`` (parent folders are created) and return the path."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    t = log.time_s
    obs = np.asarray(log.observations, dtype=np.float64)
    targets = np.asarray(log.targets, dtype=np.float64)
    heading = _break_at_wraps((targets[:, 0] - obs[:, HEADING_ERROR]) % 360.0)

    fig, (ax_alt, ax_hdg, ax_ctl) = plt.subplots(3, 1, figsize=(10, 8), sharex=True)
    ax_alt.plot(t, obs[:, ALTITUDE], label="altitude")
    ax_alt.plot(t, targets[:, 1], "--", label="target")
    ax_alt.set_ylabel("altitude [ft MSL]")
    ax_alt.legend(loc="best")
    ax_hdg.plot(t, heading, label="heading")
    ax_hdg.plot(t, _break_at_wraps(targets[:, 0]), "--", label="target")
    ax_hdg.set_ylabel("true heading [deg]")
    ax_hdg.legend(loc="best")
    actions = np.asarray(log.actions, dtype=np.float64)
    for i, name in enumerate(ACTION_FIELDS):
        ax_ctl.plot(t, actions[:, i], label=name, linewidth=0.8)
    ax_ctl.set_ylim(-1.05, 1.05)
    ax_ctl.set_ylabel("action [-1, 1]")
    ax_ctl.set_xlabel("time [s]")
    ax_ctl.legend(loc="best", ncol=4)
    fig.suptitle(f"{title} ({log.outcome})" if title else log.outcome)
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)
    return path


def _break_at_wraps(heading_deg: np.ndarray) -> np.ndarray:
    """NaN where the heading wraps through north, so no line is drawn across the whole plot."""
    heading = heading_deg.astype(np.float64)
    heading[1:][np.abs(np.diff(heading)) > 180.0] = np.nan
    return heading
