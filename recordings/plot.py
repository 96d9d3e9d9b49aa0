"""A PNG of one aircraft in a recording: altitude and heading against their targets, airspeed,
and the four controls (aileron, elevator and rudder deflection, throttle) against time since
the recording began, with every episode start and end (and its reason) marked.

The telemetry has no airspeed target, so airspeed is drawn alone.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import matplotlib

matplotlib.use("Agg")  # headless: never needs a display
import matplotlib.pyplot as plt
import numpy as np

from bridge.protocol import Event, ProtocolError, States, decode
from recordings.foxglove import aircraft_of_state
from recordings.reader import (
    OnProgress,
    RecordingError,
    is_bus,
    iter_messages,
    open_recording,
    summary,
)

PROGRESS_EVERY = 1000  # States messages between two progress reports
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


def read_track(
    path: str | Path, aircraft: str | None = None, on_progress: OnProgress | None = None
) -> Track:
    """The telemetry and episode events of ``aircraft`` (``sim/bridge/instance``; by default
    the lowest-numbered aircraft in the first ``States`` message of the first bridge by key).
    ``on_progress(done, total)`` hears how many of the ``States`` messages have been read,
    every :data:`PROGRESS_EVERY` and at the end."""
    with open_recording(path) as reader:
        found = summary(reader)
        topics = sorted(
            c.topic
            for c in found.channels.values()
            if is_bus(c) and c.metadata.get("schema") == "States"
        )
        if not topics:
            raise RecordingError(f"{path}: no States channel to plot")
        start = found.statistics.message_start_time if found.statistics else 0
        counts = found.statistics.channel_message_counts if found.statistics else {}
        total = sum(counts.get(c.id, 0) for c in found.channels.values() if c.topic in topics)
        seen: set[str] = set()
        points: list[tuple[float, dict[str, Any]]] = []
        event_topic = ""
        for done, (_, channel, message) in enumerate(iter_messages(reader, topics), 1):
            if on_progress is not None and done % PROGRESS_EVERY == 0:
                on_progress(done, total)
            try:
                states = decode(message.data, States).states
            except ProtocolError:
                continue  # damaged: leave it out
            names = {aircraft_of_state(channel.topic, s): s for s in states}
            seen.update(names)
            if aircraft is None and names and channel.topic == topics[0]:
                aircraft = min(names, key=lambda name: int(name.rsplit("/", 1)[1]))
            if aircraft in names:
                state = names[aircraft]
                points.append(((message.log_time - start) / 1e9, state.telemetry))
                if not event_topic:  # its events: <prefix>/<sim>/<bridge>/<i>/event
                    event_topic = f"{channel.topic.rsplit('/', 1)[0]}/{state.instance}/event"
        if on_progress is not None:
            on_progress(total, total)
        if aircraft is None:
            raise RecordingError(f"{path}: no valid States message to plot")
        if aircraft not in seen:
            raise RecordingError(f"{path}: no aircraft {aircraft!r}; it has {sorted(seen)}")
        track = Track(aircraft)
        for at, telemetry in points:
            _add_state(track, at, telemetry)
        for _, _, message in iter_messages(reader, [event_topic]):
            _add_event(track, (message.log_time - start) / 1e9, message.data)
    if not track.time_s:
        raise RecordingError(f"{path}: no valid State message for {aircraft}")
    return track


def _add_state(track: Track, at: float, telemetry: dict[str, Any]) -> None:
    try:
        row = [float(telemetry[k]) for k in SERIES]
    except (KeyError, TypeError, ValueError):
        return  # not a C172 record: leave it out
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
    path: str | Path,
    out: str | Path,
    aircraft: str | None = None,
    title: str = "",
    on_progress: OnProgress | None = None,
) -> Path:
    """Write the plot of ``aircraft`` in ``path`` to ``out`` (folders are created); reading
    reports to ``on_progress`` as :func:`read_track` says."""
    track = read_track(path, aircraft, on_progress)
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
