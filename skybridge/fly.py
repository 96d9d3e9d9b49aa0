"""``skybridge agent fly``: a trained policy flies a bridged aircraft as an autopilot.

On a lockstep bridge the autopilot drives the steps itself, paced at ``--pace`` times real time
(0: as fast as the bridge answers). On a free-running bridge (``skybridge bridge --realtime``)
it follows the instance's ``state`` publications and puts a control on its ``ctrl`` key for
each. Either way:

* a put of an ``AgentTarget`` on ``<prefix>/agent/<name>/target`` commands a new target; the
  autopilot forwards it to the bridge's ``target`` query, so the bridge's telemetry, events and
  in-band figures follow it;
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

from agent.policy import load_policy
from bridge.client import RemoteEnv
from bridge.options import add_bus_arguments, bus_argv, open_bus_session, stop_on_signals
from bridge.protocol import (
    DEFAULT_PREFIX,
    AgentKeys,
    AgentStatus,
    AgentTarget,
    Control,
    ProtocolError,
    State,
    States,
    decode,
    encode,
    payload_bytes,
)
from recordings.process import add_record_argument, recording_process, reports_recording_failure
from sim.c172 import observation_from_telemetry
from sim.flight import ALTITUDE_ERROR, HEADING_ERROR, Policy
from skybridge.console import error

STATUS_HZ = 5.0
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
        self.rejected_targets = 0
        self.rejected_states = 0  # malformed States publications, ignored
        self.stop = threading.Event()
        self._status = session.declare_publisher(self.keys.status)
        self._target_sub = session.declare_subscriber(self.keys.target, self._on_target)
        self._token = session.liveliness().declare_token(self.keys.base)
        self._last_status = 0.0
        self.episode, self.step = 0, 0

    @property
    def realtime(self) -> bool:
        return self.env.bridge_info.mode == "realtime"

    def close(self) -> None:
        self._publish_status(None, {}, "stopped", force=True)
        self._token.undeclare()
        self._target_sub.undeclare()
        self._status.undeclare()
        self.env.close()

    def _on_target(self, sample: zenoh.Sample) -> None:
        try:
            self.targets.put(decode(payload_bytes(sample.payload), AgentTarget))
        except ProtocolError:
            self.rejected_targets += 1

    def _apply_targets(self) -> bool:
        """Forward the targets put since the last step; True if any was accepted."""
        applied = False
        while not self.targets.empty():
            target = self.targets.get()
            try:
                self.env.set_target(target.heading_deg, target.altitude_ft)
                applied = True
            except (ValueError, RuntimeError):
                self.rejected_targets += 1
        return applied

    def _reset(
        self, seed: int | None, options: dict[str, Any] | None
    ) -> tuple[np.ndarray, dict[str, Any]]:
        """Reset the aircraft and the policy (a governed policy restarts its reference)."""
        if hasattr(self.policy, "reset"):
            self.policy.reset()
        obs, info = self.env.reset(seed=seed, options=options)
        self.episode, self.step = self.episode + 1, 0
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
                if state.episode != self.episode and hasattr(self.policy, "reset"):
                    self.policy.reset()  # the bridge started a new episode
                self.episode, self.step = state.episode, state.step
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
        )
        self._status.put(encode(status))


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
