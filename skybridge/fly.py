"""``skybridge agent fly``: a trained policy flies a bridged aircraft as an autopilot.

On a lockstep bridge the autopilot drives the steps itself, paced at ``--pace`` times real time
(0: as fast as the bridge answers). On a free-running bridge (``skybridge bridge --realtime``)
it follows the instance's ``state`` publications and puts a control on its ``ctrl`` key for
each. Either way:

* a put of an ``AgentTarget`` on ``<prefix>/agent/<name>/target`` commands a new target; the
  autopilot forwards it to the bridge's ``target`` query, so the bridge's telemetry, events and
  in-band figures follow it;
* a put of an ``AgentNavigate`` on ``.../navigate`` gives it a mission, a navigation mode
  (:mod:`agent.navigation`) or both: ``auto``
  flies the mission, ``guided`` goes to a point and circles it, ``loiter`` circles where it is,
  ``rtl`` flies home (the point under the episode's start) and circles it, ``hold`` flies the
  targets put on ``target``, ``manual`` stops flying (whoever sends controls or steps flies).
  The guidance's heading and altitude go to the bridge as targets, like a put on ``target``;
  a heading put on ``target`` returns the autopilot to ``hold``;
* an ``AgentStatus`` goes out on ``<prefix>/agent/<name>/status`` at most ``STATUS_HZ`` times a
  second of wall clock, and a liveliness token marks the agent's presence.
"""

from __future__ import annotations

import argparse
import contextlib
import queue
import threading
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import zenoh
from rich.console import Console

from agent.navigation import Guidance, Navigator, Position
from agent.policy import load_policy
from bridge.client import RemoteEnv
from bridge.options import add_bus_arguments, bus_argv, open_bus_session, stop_on_signals
from bridge.protocol import (
    DEFAULT_PREFIX,
    AgentKeys,
    AgentNavigate,
    AgentStatus,
    AgentTarget,
    Control,
    ProtocolError,
    State,
    States,
    decode,
    encode,
    home_below,
    payload_bytes,
)
from recordings.process import add_record_argument, recording_process, reports_recording_failure
from sim.c172 import observation_from_telemetry
from sim.flight import ALTITUDE_ERROR, HEADING_ERROR, Policy
from sim.tasks import wrap_degrees
from skybridge.console import error

STATUS_HZ = 5.0
HEADING_RESEND_DEG = 0.5  # a guidance heading this close to the one sent is not sent again
MANUAL_POLL_S = 0.1  # in manual, how often a lockstep autopilot looks for a new mode
# What a lockstep autopilot reads to navigate, and to place home at an episode's start.
NAVIGATION_FIELDS = [*Position.FIELDS, "altitude_agl_ft"]
# (obs, action, reward, terminated, truncated, info) of one step: FlightLog.record fits.
StepCallback = Callable[[np.ndarray, np.ndarray, float, bool, bool, dict[str, Any]], None]


class Autopilot:
    """Flies instance ``instance`` of bridge ``bridge`` with ``policy``, on ``session``."""

    def __init__(
        self,
        session: zenoh.Session,
        policy: Policy,
        bridge: str | None = None,
        instance: int = 0,
        name: str = "autopilot",
        prefix: str = DEFAULT_PREFIX,
    ) -> None:
        self.session, self.policy, self.name = session, policy, name
        self.env = RemoteEnv("c172", bridge, instance, session=session, prefix=prefix)
        self.bridge, self.instance = self.env.bridge_info.bridge, instance
        self.keys = AgentKeys(name, prefix)
        self.targets: queue.SimpleQueue[AgentTarget] = queue.SimpleQueue()
        self.commands: queue.SimpleQueue[AgentNavigate] = queue.SimpleQueue()
        self.rejected_targets = 0
        self.rejected_commands = 0  # missions and modes that could not be flown
        self.navigator: Navigator | None = None  # made once home is known
        self.guidance: Guidance | None = None
        self._sent: tuple[float, float | None] | None = None  # the guidance's last target
        self.rejected_states = 0  # malformed States publications, ignored
        self.stop = threading.Event()
        self._status = session.declare_publisher(self.keys.status)
        self._subscribers = [
            session.declare_subscriber(self.keys.target, self._on_target),
            session.declare_subscriber(self.keys.navigate, self._on_navigate),
        ]
        self._token = session.liveliness().declare_token(self.keys.base)
        self._last_status = 0.0
        self.episode, self.step = 0, 0

    @property
    def realtime(self) -> bool:
        return self.env.bridge_info.mode == "realtime"

    def close(self) -> None:
        self._publish_status(None, {}, "stopped", force=True)
        self._token.undeclare()
        for subscriber in self._subscribers:
            subscriber.undeclare()
        self._status.undeclare()
        self.env.close()

    def _on_target(self, sample: zenoh.Sample) -> None:
        try:
            self.targets.put(decode(payload_bytes(sample.payload), AgentTarget))
        except ProtocolError:
            self.rejected_targets += 1

    def _on_navigate(self, sample: zenoh.Sample) -> None:
        try:
            self.commands.put(decode(payload_bytes(sample.payload), AgentNavigate))
        except ProtocolError:
            self.rejected_commands += 1

    @property
    def navigating(self) -> bool:
        """True while the guidance makes the targets (auto, guided, loiter, rtl)."""
        return self.navigator is not None and self.navigator.mode not in ("hold", "manual")

    @property
    def manual(self) -> bool:
        return self.navigator is not None and self.navigator.mode == "manual"

    def _apply_targets(self) -> bool:
        """Forward the targets put since the last step; True if any was accepted. A heading
        ends navigation (the aircraft holds it); an altitude alone changes the guidance's."""
        applied = False
        while not self.targets.empty():
            target = self.targets.get()
            try:
                self.env.set_target(target.heading_deg, target.altitude_ft)
                applied = True
            except (ValueError, RuntimeError):
                self.rejected_targets += 1
                continue
            if self.navigator is not None and target.heading_deg is not None:
                self.navigator.mode = "hold"
            elif self.navigator is not None and target.altitude_ft is not None:
                self.navigator.hold_altitude(target.altitude_ft)
        return applied

    def _place_home(self, telemetry: dict[str, Any]) -> None:
        """Home is the point under the episode's start; a navigator keeps its mission."""
        home = home_below(telemetry)
        if self.navigator is None:
            self.navigator = Navigator(home)
        self.navigator.home = home

    def _guide(self, telemetry: Callable[[], dict[str, Any]]) -> bool:
        """Apply the missions and modes put since the last step and fly the guidance's
        targets; ``telemetry`` reads the aircraft's, and is called only when needed. True when
        the status should go out at once (a mode, mission or item changed)."""
        if self.navigator is None or (self.commands.empty() and not self.navigating):
            self.guidance = None
            return False
        position = Position.from_telemetry(telemetry())
        changed = False
        while not self.commands.empty():
            command = self.commands.get()
            try:
                self.navigator.command(command, position)
                changed = True
            except ValueError:
                self.rejected_commands += 1
        reached = self.navigator.reached
        self.guidance = self.navigator.update(position)
        if self.guidance is not None:
            self._fly_guidance(self.guidance)
        return changed or reached != self.navigator.reached

    def _fly_guidance(self, guidance: Guidance) -> None:
        sent = self._sent
        heading_moved = sent is None or abs(wrap_degrees(guidance.heading_deg - sent[0])) >= (
            HEADING_RESEND_DEG
        )
        if not heading_moved and guidance.altitude_ft == sent[1]:
            return
        try:
            self.env.set_target(guidance.heading_deg, guidance.altitude_ft)
        except (ValueError, RuntimeError):
            self.rejected_commands += 1  # an altitude outside what the bridge flies
            self.navigator.mode = "hold"
            return
        self._sent = (guidance.heading_deg, guidance.altitude_ft)

    def _reset(
        self, seed: int | None, options: dict[str, Any] | None
    ) -> tuple[np.ndarray, dict[str, Any]]:
        """Reset the aircraft and the policy (a governed policy restarts its reference)."""
        if hasattr(self.policy, "reset"):
            self.policy.reset()
        obs, info = self.env.reset(seed=seed, options=options)
        self.episode, self.step = self.episode + 1, 0
        self._place_home(self.env.telemetry(NAVIGATION_FIELDS))
        self._sent = None
        return obs, info

    def fly_lockstep(
        self,
        max_steps: int | None,
        seed: int | None = None,
        pace: float = 1.0,
        on_step: StepCallback | None = None,
        options: dict[str, Any] | None = None,
    ) -> int:
        """Fly ``max_steps`` steps (``None``: until :attr:`stop`), resetting the aircraft (with
        the sim's reset ``options``) at the start and after every episode. ``pace`` is the
        multiple of real time (0: flat out); ``on_step`` sees every step. Returns the steps
        flown."""
        period = 0.0 if pace == 0 else 1.0 / (self.env.bridge_info.agent_hz * pace)
        obs, info = self._reset(seed, options)
        started, flown = time.monotonic(), 0
        while not self.stop.is_set() and (max_steps is None or flown < max_steps):
            retargeted = self._apply_targets()
            retargeted = self._guide(lambda: self.env.telemetry(NAVIGATION_FIELDS)) or retargeted
            if self.manual:  # someone else flies: wait for a mode
                self._publish_status(None, {}, "autopilot", force=retargeted)
                self.stop.wait(MANUAL_POLL_S)
                started = time.monotonic() - flown * period  # the pace starts again
                continue
            action = self.policy.act(obs)
            obs, reward, terminated, truncated, info = self.env.step(action)
            flown += 1
            self.step += 1
            self._publish_status(obs, info, "autopilot", force=retargeted)
            if on_step is not None:
                on_step(obs, action, reward, terminated, truncated, info)
            if (terminated or truncated) and (max_steps is None or flown < max_steps):
                obs, info = self._reset(None if seed is None else seed + self.episode, options)
            delay = started + flown * period - time.monotonic()
            if delay > 0:
                self.stop.wait(delay)
        return flown

    @staticmethod
    def _flight_inputs(state: State) -> tuple[np.ndarray, dict[str, float]]:
        """The policy's observation and the target from a state's telemetry; ``KeyError`` or
        ``ValueError`` if it lacks a field or holds a value no aircraft has."""
        obs = observation_from_telemetry(state.telemetry)
        if not np.isfinite(obs).all():
            raise ValueError("a non-finite observation")
        Position.from_telemetry(state.telemetry)  # what the guidance and home read, too
        if not np.isfinite(home_below(state.telemetry)).all():
            raise ValueError("a non-finite home")
        info = {
            "target_heading_deg": float(state.telemetry["target_heading_deg"]),
            "target_altitude_ft": float(state.telemetry["target_altitude_ft"]),
        }
        return obs, info

    def fly_realtime(self, duration_s: float | None) -> int:
        """Follow the free-running instance for ``duration_s`` wall seconds (``None``: until
        :attr:`stop`), answering each state with a control. Returns the controls sent."""
        keys = self.env.bus.keys(self.bridge)
        states: queue.Queue[tuple[State, np.ndarray, dict[str, float]]] = queue.Queue(maxsize=1)

        def latest(sample: zenoh.Sample) -> None:
            try:
                message = decode(payload_bytes(sample.payload), States)
                mine = [s for s in message.states if s.instance == self.instance]
                flown = [(s, *self._flight_inputs(s)) for s in mine]
            except (ProtocolError, KeyError, TypeError, ValueError):
                self.rejected_states += 1  # a callback must never raise: counted, dropped
                return
            for item in flown:
                with contextlib.suppress(queue.Empty):
                    states.get_nowait()  # only the newest state matters
                states.put_nowait(item)

        subscriber = self.session.declare_subscriber(keys.verb("state"), latest)
        control = self.session.declare_publisher(keys.instance_verb(self.instance, "ctrl"))
        deadline = None if duration_s is None else time.monotonic() + duration_s
        sent, retargeted = 0, False
        try:
            while not self.stop.is_set() and (deadline is None or time.monotonic() < deadline):
                retargeted = self._apply_targets() or retargeted
                try:
                    state, obs, info = states.get(timeout=0.2)
                except queue.Empty:
                    continue
                if state.episode != self.episode or self.navigator is None:
                    if hasattr(self.policy, "reset"):
                        self.policy.reset()  # the bridge started a new episode
                    self._place_home(state.telemetry)
                self.episode, self.step = state.episode, state.step
                retargeted = self._guide(lambda t=state.telemetry: t) or retargeted
                if self.manual:  # someone else flies
                    self._publish_status(obs, info, "autopilot", force=retargeted)
                    retargeted = False
                    continue
                action = self.policy.act(obs)
                control.put(encode(Control(action=[float(a) for a in action])))
                sent += 1
                mode = "paused" if state.paused else "autopilot"
                self._publish_status(obs, info, mode, force=retargeted)
                retargeted = False
        finally:
            subscriber.undeclare()
            control.undeclare()
        return sent

    def _publish_status(
        self, obs: np.ndarray | None, info: dict[str, Any], mode: str, force: bool = False
    ) -> None:
        now = time.monotonic()
        if not force and now - self._last_status < 1.0 / STATUS_HZ:
            return
        self._last_status = now
        if obs is None:
            record = self.env.telemetry()
            obs, info = observation_from_telemetry(record), record
        status = AgentStatus(
            agent=self.name,
            policy=self.policy.name,
            mode=mode,
            sim="c172",
            bridge=self.bridge,
            instance=self.instance,
            episode=self.episode,
            step=self.step,
            stamp_ns=time.time_ns(),
            target_heading_deg=float(info.get("target_heading_deg", 0.0)),
            target_altitude_ft=float(info.get("target_altitude_ft", 0.0)),
            altitude_error_ft=float(obs[ALTITUDE_ERROR]),
            heading_error_deg=float(obs[HEADING_ERROR]),
            in_band=bool(info.get("in_band", False)),
            **self._navigation_status(),
        )
        self._status.put(encode(status))

    def _navigation_status(self) -> dict[str, Any]:
        navigator = self.navigator
        if navigator is None:
            return {}
        guidance = self.guidance
        return {
            "navigation": navigator.mode,
            "mission_items": len(navigator.mission),
            "mission_current": navigator.current,
            "mission_reached": navigator.reached,
            "last_reached": navigator.last_reached,
            "distance_m": None if guidance is None else guidance.distance_m,
            "crosstrack_m": None if guidance is None else guidance.crosstrack_m,
            "home_latitude_deg": navigator.home[0],
            "home_longitude_deg": navigator.home[1],
            "home_altitude_ft": navigator.home[2],
        }


def register(subparsers: argparse._SubParsersAction) -> None:
    parser = subparsers.add_parser(
        "fly",
        help="fly a bridged aircraft with a trained policy, as an autopilot",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    parser.add_argument("--policy", type=Path, required=True, help="a policy file (policy.pt)")
    parser.add_argument("--bridge", default=None, help="bridge to fly (default: the first found)")
    parser.add_argument("--instance", type=int, default=0, help="instance on that bridge")
    parser.add_argument("--name", default="autopilot", help="agent name on the bus")
    parser.add_argument("--seed", type=int, default=None, help="lockstep: seed of the resets")
    parser.add_argument(
        "--duration",
        type=float,
        default=None,
        metavar="S",
        help="stop after S seconds of simulated (lockstep) or wall (real time) time "
        "(default: until Ctrl-C)",
    )
    parser.add_argument(
        "--pace",
        type=float,
        default=1.0,
        help="lockstep: multiple of real time to step at, 0 = as fast as possible (default 1)",
    )
    add_record_argument(parser)
    add_bus_arguments(parser)
    parser.set_defaults(handler=run)


@reports_recording_failure
def run(args: argparse.Namespace) -> int:
    console = Console(stderr=True)
    if args.pace < 0 or (args.duration is not None and args.duration <= 0):
        return error(console, "--pace must be >= 0 and --duration > 0")
    try:
        policy = load_policy(args.policy)
        session = open_bus_session(args)
    except ValueError as exc:
        return error(console, exc)
    with contextlib.ExitStack() as stack:
        stack.callback(session.close)
        try:
            stack.enter_context(
                recording_process(args.record, session, bus_argv(args), args.prefix)
            )
            autopilot = Autopilot(
                session, policy, args.bridge, args.instance, args.name, args.prefix
            )
        except (ValueError, RuntimeError) as exc:
            return error(console, exc)
        stack.callback(autopilot.close)
        stack.callback(stop_on_signals(autopilot.stop))
        console.print(
            f"{args.name}: {policy.name} flies {autopilot.bridge}/{args.instance} "
            f"({'real time' if autopilot.realtime else 'lockstep'}); targets on "
            f"{autopilot.keys.target}, status on {autopilot.keys.status}"
        )
        if autopilot.realtime:
            autopilot.fly_realtime(args.duration)
        else:
            hz = autopilot.env.bridge_info.agent_hz
            steps = None if args.duration is None else round(args.duration * hz)
            autopilot.fly_lockstep(steps, args.seed, args.pace)
    return 0
