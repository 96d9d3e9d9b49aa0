"""The scripted mission that ``skybridge up`` flies: new targets at set times, as a ground
station would put them.

:class:`MissionFlight` flies it with an :class:`skybridge.fly.Autopilot` on a lockstep bridge: at
each waypoint's simulated time it puts the waypoint's ``AgentTarget`` on the autopilot's
``target`` key (the autopilot forwards it to the bridge, so the bridge's telemetry and events
follow it), keeps the :class:`sim.flight.FlightLog` of the episode flying (only that one: a
flight without ``--duration`` runs for hours), and summarises and plots it.
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import zenoh

from bridge.protocol import AgentTarget, encode
from sim.flight import FlightLog, summarize
from sim.plot import plot_flight
from skybridge.fly import Autopilot


@dataclass(frozen=True)
class Waypoint:
    """At ``time_s`` of simulated time into the episode, command ``target``."""

    time_s: float
    target: AgentTarget


# From the seed task's random start (+-300 ft, +-45 deg around 164 deg / 6000 ft): a 90 deg
# turn, a 300 ft climb, then back to the start's target.
MISSION = (
    Waypoint(30.0, AgentTarget(heading_deg=254.0)),
    Waypoint(80.0, AgentTarget(altitude_ft=6300.0)),
    Waypoint(160.0, AgentTarget(heading_deg=164.0, altitude_ft=6000.0)),
)
MISSION_S = 240.0  # one episode of the mission: the last waypoint and 80 s to settle on it


class MissionFlight:
    """``autopilot`` flies the mission; ``publisher`` (on its ``target`` key) puts the targets.

    With ``duration_s`` the flight is one episode of that many simulated seconds; without, the
    mission repeats in episodes of :data:`MISSION_S` until the autopilot's ``stop`` is set.
    ``speed`` is the multiple of real time to step at (0: as fast as the bridge answers).
    """

    def __init__(
        self,
        autopilot: Autopilot,
        publisher: zenoh.Publisher,
        seed: int = 0,
        duration_s: float | None = None,
        speed: float = 1.0,
    ) -> None:
        self.autopilot, self.publisher, self.seed, self.speed = autopilot, publisher, seed, speed
        self.hz = autopilot.env.bridge_info.agent_hz
        self.max_steps = None if duration_s is None else round(duration_s * self.hz)
        self.episode_s = MISSION_S if duration_s is None else duration_s
        self.due = {round(w.time_s * self.hz): w for w in MISSION if w.time_s < self.episode_s}
        self.log: FlightLog | None = None  # the current (or last) episode's
        self.episodes = 0
        self.steps = 0
        self.targets_put = 0

    def fly(self) -> int:
        """Fly until the duration is flown or the autopilot's ``stop``; the steps flown."""
        return self.autopilot.fly_lockstep(
            self.max_steps, self.seed, self.speed, self._on_step, {"episode_s": self.episode_s}
        )

    def _on_step(
        self,
        obs: np.ndarray,
        action: np.ndarray,
        reward: float,
        terminated: bool,
        truncated: bool,
        info: dict[str, Any],
    ) -> None:
        step = self.autopilot.step  # steps into the current episode
        if step == 1:
            self.log = FlightLog(agent_hz=self.hz)
            self.episodes += 1
        self.log.record(obs, action, reward, terminated, truncated, info)
        self.steps += 1
        waypoint = self.due.get(step)
        if waypoint is None or terminated or truncated:
            return
        self.publisher.put(encode(waypoint.target))
        self.targets_put += 1
        # Lockstep waits for the put, so the target takes effect on the next step.
        deadline = time.monotonic() + 2.0
        while self.autopilot.targets.empty() and time.monotonic() < deadline:
            time.sleep(0.001)

    @property
    def target(self) -> tuple[float, float] | None:
        """The (heading deg, altitude ft) target of the last step flown, if any."""
        targets = self.log.targets if self.log is not None else []
        return targets[-1] if targets else None

    def next_waypoint(self) -> Waypoint | None:
        """The waypoint still to come in the current episode, if any."""
        step = self.autopilot.step
        return next((w for s, w in sorted(self.due.items()) if s > step), None)

    def summary(self) -> dict[str, Any]:
        """The figures of the last episode flown (:func:`sim.flight.summarize`; an episode cut
        short by a stop has outcome ``stopped``), with the steps, episodes and targets put over
        the whole flight; ``{}`` before the first step."""
        if self.log is None or not self.log.rewards:
            return {}
        summary: dict[str, Any] = summarize(self.log)
        summary["outcome"] = summary["outcome"] or "stopped"
        summary.update(steps=self.steps, episodes=self.episodes, targets_put=self.targets_put)
        return summary

    def plot(self, path: Path, title: str) -> Path | None:
        """Plot the last episode flown into ``path`` (None before the first step)."""
        if self.log is None or not self.log.rewards:
            return None
        return plot_flight(self.log, path, title=title)
