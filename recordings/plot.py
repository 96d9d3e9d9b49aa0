"""A PNG of one aircraft in a recording: altitude and heading against their targets, airspeed,
and the four controls (aileron, elevator and rudder deflection, throttle) against time since
the recording began, with every episode start and end (and its reason) marked.

The telemetry has no airspeed target, so airspeed is drawn alone.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import matplotlib

matplotlib.use("Agg")  # headless: never needs a display
import matplotlib.pyplot as plt
import numpy as np

from bridge.protocol import Event, ProtocolError, State, decode
from recordings.foxglove import aircraft_of
from recordings.reader import RecordingError, is_bus, iter_messages, open_recording, summary

SERIES = (
    "altitude_ft",
    "target_altitude_ft",
    "heading_true_deg",
    "target_heading_deg",
    "airspeed_kcas",
    "aileron_deg",
    "elevator_deg",
    "rudder_deg",
    "throttle",
)
MAX_POINTS = 20_000


@dataclass
class Track:
    """One aircraft's telemetry from a recording, against seconds since the recording began."""

    aircraft: str
    time_s: list[float] = field(default_factory=list)
    values: dict[str, list[float]] = field(default_factory=lambda: {k: [] for k in SERIES})
    starts: list[float] = field(default_factory=list)
    ends: list[tuple[float, str]] = field(default_factory=list)


def aircraft_in(path: str | Path) -> list[str]:
    """The aircraft (``sim/bridge/instance``) with ``State`` channels in a recording."""
    with open_recording(path) as reader:
        return sorted(
            aircraft_of(channel.topic)
            for channel in summary(reader).channels.values()
            if is_bus(channel) and channel.metadata.get("schema") == "State"
        )


def read_track(path: str | Path, aircraft: str | None = None) -> Track:
    """The telemetry and episode events of ``aircraft`` (by default the first one)."""
    with open_recording(path) as reader:
        found = summary(reader)
        states = {
            aircraft_of(c.topic): c.topic
            for c in found.channels.values()
            if is_bus(c) and c.metadata.get("schema") == "State"
        }
        if not states:
            raise RecordingError(f"{path}: no State channel to plot")
        name = aircraft or min(states)
        if name not in states:
            raise RecordingError(f"{path}: no aircraft {name!r}; it has {sorted(states)}")
        state_topic = states[name]
        event_topic = state_topic.rsplit("/", 1)[0] + "/event"
        start = found.statistics.message_start_time if found.statistics else 0
        track = Track(name)
        for _, channel, message in iter_messages(reader, [state_topic, event_topic]):
            at = (message.log_time - start) / 1e9
            if channel.topic == state_topic:
                _add_state(track, at, message.data)
            else:
                _add_event(track, at, message.data)
    if not track.time_s:
        raise RecordingError(f"{path}: no valid State message for {name}")
    return track


def _add_state(track: Track, at: float, payload: bytes) -> None:
    try:
        telemetry = decode(payload, State).telemetry
        row = [float(telemetry[k]) for k in SERIES]
    except (ProtocolError, KeyError, TypeError, ValueError):
        return  # not a C172 record, or damaged: leave it out
    track.time_s.append(at)
    for key, value in zip(SERIES, row, strict=True):
        track.values[key].append(value)


def _add_event(track: Track, at: float, payload: bytes) -> None:
    try:
        event = decode(payload, Event)
    except ProtocolError:
        return
    if event.kind == "episode_start":
        track.starts.append(at)
    elif event.kind == "episode_end":
        track.ends.append((at, event.detail or "end"))


def plot_recording(
    path: str | Path, out: str | Path, aircraft: str | None = None, title: str = ""
) -> Path:
    """Write the plot of ``aircraft`` in ``path`` to ``out`` (folders are created)."""
    track = read_track(path, aircraft)
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    stride = max(1, len(track.time_s) // MAX_POINTS)
    t = np.asarray(track.time_s)[::stride]
    v = {key: np.asarray(values)[::stride] for key, values in track.values.items()}

    fig, (ax_alt, ax_hdg, ax_spd, ax_ctl) = plt.subplots(4, 1, figsize=(11, 10), sharex=True)
    ax_alt.plot(t, v["altitude_ft"], label="altitude")
    ax_alt.plot(t, v["target_altitude_ft"], "--", label="target")
    ax_alt.set_ylabel("altitude [ft MSL]")
    # Points, not lines: a heading line would cross the whole panel where it wraps through north.
    ax_hdg.plot(t, v["heading_true_deg"], ".", markersize=1.5, label="heading")
    ax_hdg.plot(t, v["target_heading_deg"], ".", markersize=1.5, label="target")
    ax_hdg.set_ylim(0.0, 360.0)
    ax_hdg.set_ylabel("true heading [deg]")
    ax_spd.plot(t, v["airspeed_kcas"], label="airspeed (no target)")
    ax_spd.set_ylabel("airspeed [kt CAS]")
    for key in ("aileron_deg", "elevator_deg", "rudder_deg"):
        ax_ctl.plot(t, v[key], linewidth=0.8, label=key.removesuffix("_deg"))
    ax_ctl.set_ylabel("surface [deg]")
    ax_thr = ax_ctl.twinx()
    ax_thr.plot(t, v["throttle"], color="black", linewidth=0.8, label="throttle")
    ax_thr.set_ylim(-0.05, 1.05)
    ax_thr.set_ylabel("throttle [0, 1]")
    ax_ctl.set_xlabel("time since the recording began [s]")
    for ax in (ax_alt, ax_hdg, ax_spd, ax_ctl):
        for at in track.starts:
            ax.axvline(at, color="tab:green", linewidth=0.8, alpha=0.7)
        for at, _ in track.ends:
            ax.axvline(at, color="tab:red", linewidth=0.8, linestyle=":", alpha=0.9)
        ax.legend(loc="upper right", fontsize="small")
    ax_thr.legend(loc="lower right", fontsize="small")
    for at, reason in track.ends:
        ax_alt.annotate(
            reason,
            (at, 1.0),
            xycoords=("data", "axes fraction"),
            fontsize=7,
            rotation=90,
            va="top",
            ha="right",
            color="tab:red",
        )
    episodes = f"{len(track.starts)} episode starts, {len(track.ends)} ends"
    fig.suptitle(f"{title or track.aircraft} ({episodes})")
    fig.tight_layout()
    fig.savefig(out, dpi=100)
    plt.close(fig)
    return out
