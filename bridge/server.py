"""The bridge: N instances of one sim on the bus, as X-Plane Connect serves one X-Plane.

Lockstep (the default) is pause-per-step: an instance moves exactly one agent step per step
query and never in between. Real time free-runs every unpaused instance at ``speed`` times the
wall clock on the latest control put on its ``ctrl`` key. Either way the telemetry of the
instances a query (or a real-time tick) moved goes out on the bridge's ``state`` key, in one
``States`` message (when anyone subscribes to it).

Publications cost the training loop nothing they need not. A query's ``State`` records and
``Event`` messages are built while it is served (the telemetry as it is then), but encoded and
put only after its reply has gone: a lockstep client gets its observations first and computes
its next actions while the bridge publishes, on the other core, instead of waiting for the puts
and the Zenoh transmission they wake. The order of one instance's messages is kept (the events
before its state, the ``States`` message, the events after it), and every message of a query is
on the bus before the next query is served. ``State`` records are built only while the
``state`` key has a subscriber (the publisher's matching status); the puts use Zenoh's default
batching (``express=True`` costs a send per message, several times more).

A multi-agent sim (a PettingZoo ``ParallelEnv``, :attr:`SimSpec.agents` set) is lockstep only
and steps with ``step_agents`` (every agent's action in, every agent's observation, reward and
flags out); its ``reset`` replies carry one observation object per instance, keyed by agent.

All queries are served in arrival order by one thread, so a query sees the instances exactly
as the previous one left them. A query is validated whole before any instance moves: a bad
request is answered with an error and changes nothing.
"""

from __future__ import annotations

import logging
import queue
import re
import threading
import time
from collections.abc import Callable
from typing import Any

import gymnasium as gym
import numpy as np
import zenoh

from bridge.protocol import (
    PROTOCOL_VERSION,
    REQUESTS,
    STATES_PER_MESSAGE,
    AgentsInfo,
    AgentsStepReply,
    AgentsStepRequest,
    BridgeInfo,
    Control,
    Diagnostics,
    Event,
    EventKind,
    GetReply,
    GetRequest,
    Keys,
    Message,
    PauseReply,
    PauseRequest,
    ProtocolError,
    ResetReply,
    ResetRequest,
    SetPoseReply,
    SetPoseRequest,
    SetTargetReply,
    SetTargetRequest,
    SpaceSpec,
    State,
    States,
    StepReply,
    StepRequest,
    decode,
    encode,
    payload_bytes,
)
from bridge.sims import SimSpec

log = logging.getLogger(__name__)
_INSTANCE = re.compile(r"[0-9]{1,5}")
_JSON = zenoh.Encoding.APPLICATION_JSON


def _given(request: Any, names: tuple[str, ...]) -> dict[str, float]:
    """The fields of ``request`` among ``names`` that are set; at least one must be."""
    given = {name: value for name in names if (value := getattr(request, name, None)) is not None}
    if not given:
        raise ProtocolError("invalid", f"give at least one of {list(names)}")
    return given


def _describe(values: dict[str, float]) -> str:
    return " ".join(f"{name}={value:g}" for name, value in values.items())


def _wire(obs: Any) -> Any:
    """An observation as JSON values: a list, or an object of lists for a multi-agent sim."""
    if isinstance(obs, dict):
        return {agent: np.asarray(value).tolist() for agent, value in obs.items()}
    return obs.tolist()


def space_spec(space: gym.Space) -> SpaceSpec:
    if not isinstance(space, gym.spaces.Box):
        raise TypeError(f"only Box spaces travel on the bus, got {space}")
    return SpaceSpec(
        shape=list(space.shape),
        low=space.low.ravel().tolist(),
        high=space.high.ravel().tolist(),
        dtype=str(space.dtype),
    )


class Bridge:
    """Hosts ``count`` instances of ``spec`` on ``session`` under the bridge name ``name``.

    ``speed=None`` is lockstep; a number is real time at that multiple of the wall clock.
    ``seed`` seeds the first reset of instance ``i`` with ``seed + i`` in real time (lockstep
    clients seed their own resets). Call :meth:`start`, then :meth:`close`.
    """

    def __init__(
        self,
        session: zenoh.Session,
        spec: SimSpec,
        variant: str,
        count: int,
        name: str,
        prefix: str,
        speed: float | None = None,
        seed: int | None = None,
    ) -> None:
        if not 1 <= count <= 4096:
            raise ValueError(f"count must be 1..4096, got {count}")
        if speed is not None and not 0.01 <= speed <= 1000.0:
            raise ValueError(f"real-time speed must be 0.01..1000, got {speed}")
        self.session, self.spec, self.variant, self.count = session, spec, variant, count
        self.keys = Keys(spec.name, name, prefix)
        self.speed, self.seed = speed, seed
        if spec.agents is not None and speed is not None:
            raise ValueError(f"{spec.name} is a multi-agent sim: lockstep only")
        self.envs = [spec.make(variant) for _ in range(count)]
        self.agents = spec.agents(self.envs[0]) if spec.agents is not None else None
        self.telemetry_fields = tuple(spec.telemetry(self.envs[0]))
        self._action_size = int(np.prod(self._spaces(0)[1].shape))
        self._needs_reset = [True] * count
        self._paused = [False] * count
        self._episodes = [0] * count
        self._steps = [0] * count
        self._controls = [list(spec.neutral_action)] * count
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._threads: list[threading.Thread] = []
        self._counts = {"served": 0, "rejected": 0, "ctrl_ok": 0, "ctrl_dropped": 0}
        self._last_error = ""
        self._crashed = ""  # why a thread of the bridge stopped, if one did
        # Each query verb of protocol.REQUESTS -> the method that answers it.
        self._handlers: dict[str, Callable[[Any, list[int]], Message]] = {
            "step": self._step,
            "reset": self._reset,
            "pause": self._pause,
            "get": self._get,
            "set": self._set,
            "target": self._target,
            "step_agents": self._step_agents,
        }
        self._busy_s = 0.0
        self._listened = False  # whether the state key has a subscriber
        # What the query being served publishes, put after its reply: the events that come
        # before their instance's state, the states, and the events that follow one.
        self._events_before: list[Event] = []
        self._states: list[State] = []
        self._events_after: list[Event] = []
        self._stated: set[int] = set()  # the instances in self._states
        self._inbox: queue.SimpleQueue[zenoh.Query | None] = queue.SimpleQueue()
        self._declared: list[Any] = []
        self._tokens: list[Any] = []

    # -- lifecycle ------------------------------------------------------------------------------

    def start(self) -> None:
        """Declare everything on the bus and start serving."""
        s, keys = self.session, self.keys
        self._state_pub = s.declare_publisher(keys.verb("state"), encoding=_JSON)
        self._event_pubs = [
            s.declare_publisher(keys.instance_verb(i, "event"), encoding=_JSON)
            for i in range(self.count)
        ]
        self._listened = self._state_pub.matching_status.matching
        self._declared.append(self._state_pub.declare_matching_listener(self._on_matching))
        self._diagnostics_pub = s.declare_publisher(keys.verb("diagnostics"), encoding=_JSON)
        self._declared += [
            s.declare_queryable(f"{keys.base}/**", self._inbox.put),
            s.declare_subscriber(keys.instance_verb("*", "ctrl"), self._on_ctrl),
            self._state_pub,
            *self._event_pubs,
            self._diagnostics_pub,
        ]
        # Tokens last: a client that sees them can use everything above.
        self._tokens = [
            s.liveliness().declare_token(keys.base),
            *(s.liveliness().declare_token(keys.instance(i)) for i in range(self.count)),
        ]
        self._spawn(self._serve, "queries")
        self._spawn(self._publish_diagnostics, "diagnostics")
        if self.speed is not None:
            self._spawn(self._run_realtime, "realtime")

    def close(self) -> None:
        """Leave the bus (the liveliness tokens first), stop serving and close the sims."""
        for token in self._tokens:
            token.undeclare()
        self._tokens.clear()
        self._stop.set()
        self._inbox.put(None)
        for thread in self._threads:
            thread.join(timeout=5.0)
        for entity in self._declared:
            entity.undeclare()
        self._declared.clear()
        for env in self.envs:
            env.close()

    def _spawn(self, target: Any, name: str) -> None:
        def run() -> None:
            try:
                target()
            except Exception as exc:  # a bug or a lost session: problem() reports it
                log.exception("the bridge's %s thread stopped", name)
                self._crashed = f"its {name} thread stopped: {type(exc).__name__}: {exc}"

        thread = threading.Thread(target=run, name=f"bridge-{name}", daemon=True)
        thread.start()
        self._threads.append(thread)

    def problem(self) -> str | None:
        """Why this bridge no longer serves, or ``None`` while it does: one of its threads
        (queries, diagnostics, the real-time loop) has stopped before :meth:`close`."""
        if self._stop.is_set():
            return None
        if self._crashed:
            return self._crashed
        stopped = [t.name for t in self._threads if not t.is_alive()]
        return f"its threads {', '.join(stopped)} stopped" if stopped else None

    # -- queries --------------------------------------------------------------------------------

    def _serve(self) -> None:
        while (query := self._inbox.get()) is not None:
            started = time.perf_counter()
            try:
                payload = payload_bytes(query.payload)
                reply = self._answer(str(query.key_expr), payload)
                query.reply(query.key_expr, encode(reply), encoding=_JSON)
                self._counts["served"] += 1
            except ProtocolError as exc:
                query.reply_err(encode(exc.to_reply()), encoding=_JSON)
                self._reject(exc)
            except Exception as exc:  # a bug, not bad input: answer and keep serving
                log.exception("query %s failed", query.key_expr)
                error = ProtocolError("internal", f"{type(exc).__name__}: {exc}")
                query.reply_err(encode(error.to_reply()), encoding=_JSON)
                self._reject(error)
            finally:
                query.drop()  # sends the final reply: the client's query completes
                with self._lock:
                    self._send_outbox()
                self._busy_s += time.perf_counter() - started

    def handle(self, key: str, payload: bytes | None) -> Any:
        """Answer one query on ``key`` (under this bridge) with ``payload``; raise ProtocolError.
        What the query publishes is on the bus when this returns."""
        try:
            return self._answer(key, payload)
        finally:
            with self._lock:
                self._send_outbox()

    def _answer(self, key: str, payload: bytes | None) -> Any:
        """:meth:`handle`, leaving the query's publications in the outbox."""
        parts = key[len(self.keys.base) + 1 :].split("/")
        if len(parts) == 1 and (parts[0] == "info" or (parts[0] == "agents" and self.agents)):
            if payload:
                raise ProtocolError("invalid", f"{parts[0]} takes no payload")
            return self.info() if parts[0] == "info" else self.agents_info()
        if len(parts) == 1 and parts[0] in REQUESTS:
            verb, single = parts[0], None
        elif len(parts) == 2 and parts[1] in REQUESTS:
            verb, single = parts[1], self._instance(parts[0])
        else:
            raise ProtocolError("unknown_key", f"no query {key!r} on bridge {self.keys.bridge}")
        request = decode(payload, REQUESTS[verb])
        targets = self._targets(request.instances, single)
        return self._handlers[verb](request, targets)

    def _instance(self, chunk: str) -> int:
        """The instance a key chunk names: ASCII digits only (``str.isdigit`` takes ``²``),
        at most five of them, one of this bridge's instances."""
        if not _INSTANCE.fullmatch(chunk) or int(chunk) >= self.count:
            raise ProtocolError(
                "unknown_key", f"no instance {chunk[:20]!r}; this bridge has {self.count}"
            )
        return int(chunk)

    def _spaces(self, index: int) -> tuple[gym.Space, gym.Space]:
        """Agent ``index``'s observation and action spaces (a single-agent sim's own)."""
        env = self.envs[0]
        if self.agents is None:
            return env.observation_space, env.action_space
        agent = self.agents[index]
        return env.observation_space(agent), env.action_space(agent)

    def agents_info(self) -> AgentsInfo:
        spaces = [self._spaces(i) for i in range(len(self.agents or ()))]
        return AgentsInfo(
            agents=list(self.agents or ()),
            observation_spaces=[space_spec(obs) for obs, _ in spaces],
            action_spaces=[space_spec(action) for _, action in spaces],
        )

    def info(self) -> BridgeInfo:
        env = self.envs[0]
        observation_space, action_space = self._spaces(0)
        return BridgeInfo(
            bridge=self.keys.bridge,
            sim=self.spec.name,
            variant=self.variant,
            count=self.count,
            version=PROTOCOL_VERSION,
            mode="lockstep" if self.speed is None else "realtime",
            speed=self.speed or 0.0,
            agent_hz=self.spec.agent_hz(env),
            observation_space=space_spec(observation_space),
            action_space=space_spec(action_space),
            telemetry_fields=list(self.telemetry_fields),
        )

    def _targets(self, instances: list[int] | None, single: int | None) -> list[int]:
        if single is not None:
            if instances is not None:
                raise ProtocolError(
                    "invalid", "'instances' belongs on the bridge's batch keys only"
                )
            return [single]
        if instances is None:
            return list(range(self.count))
        if any(i >= self.count for i in instances) or len(set(instances)) != len(instances):
            raise ProtocolError("unknown_key", f"instances {instances} on a bridge of {self.count}")
        return instances

    def _check_rows(self, request: StepRequest | AgentsStepRequest, targets: list[int]) -> None:
        """Refuse a step on a real-time bridge, or with a row count not the instances'."""
        if self.speed is not None:
            raise ProtocolError("realtime", "this bridge free-runs; send controls on the ctrl keys")
        if len(request.actions) != len(targets):
            raise ProtocolError(
                "bad_shape", f"{len(request.actions)} action rows for {len(targets)} instances"
            )

    def _check_ready(self, request: StepRequest | AgentsStepRequest, targets: list[int]) -> None:
        """Refuse a step of a paused or finished instance (caller holds the lock)."""
        for i in targets:
            if self._paused[i]:
                raise ProtocolError("paused", f"instance {i} is paused")
            if self._needs_reset[i] and not request.autoreset:
                raise ProtocolError("not_reset", f"instance {i} needs a reset")

    def _step(self, request: StepRequest, targets: list[int]) -> StepReply:
        if self.agents is not None:
            raise ProtocolError("unknown_key", f"{self.spec.name} is multi-agent: use step_agents")
        self._check_rows(request, targets)
        for row in request.actions:
            self._check_action(row)
        with self._lock:
            self._check_ready(request, targets)
            reply = StepReply(observations=[], rewards=[], terminated=[], truncated=[], infos=[])
            for i, action in zip(targets, request.actions, strict=True):
                if self._needs_reset[i]:
                    obs, info = self._reset_one(i, None, None)
                    reward, terminated, truncated = 0.0, False, False
                else:
                    obs, reward, terminated, truncated, info = self._step_one(i, action)
                reply.observations.append(obs.tolist())
                reply.rewards.append(float(reward))
                reply.terminated.append(bool(terminated))
                reply.truncated.append(bool(truncated))
                reply.infos.append(info)
        return reply

    def _step_agents(self, request: AgentsStepRequest, targets: list[int]) -> AgentsStepReply:
        if self.agents is None:
            raise ProtocolError("unknown_key", f"{self.spec.name} is single-agent: use step")
        self._check_rows(request, targets)
        with self._lock:
            self._check_ready(request, targets)
            for i, actions in zip(targets, request.actions, strict=True):
                live = set(self.envs[i].agents) if not self._needs_reset[i] else set(actions)
                if set(actions) != live:
                    raise ProtocolError(
                        "bad_shape",
                        f"instance {i} takes actions of {sorted(live)}, got {sorted(actions)}",
                    )
                for row in actions.values():
                    self._check_action(row)
            reply = AgentsStepReply(
                observations=[], rewards=[], terminated=[], truncated=[], infos=[]
            )
            for i, actions in zip(targets, request.actions, strict=True):
                if self._needs_reset[i]:
                    obs, info = self._reset_one(i, None, None)
                    rewards = {agent: 0.0 for agent in obs}
                    terminated = truncated = {agent: False for agent in obs}
                else:
                    arrays = {agent: np.asarray(row) for agent, row in actions.items()}
                    stepped = self._step_agents_one(i, arrays)
                    obs, rewards, terminated, truncated, info = stepped
                reply.observations.append(_wire(obs))
                reply.rewards.append({agent: float(r) for agent, r in rewards.items()})
                reply.terminated.append({agent: bool(f) for agent, f in terminated.items()})
                reply.truncated.append({agent: bool(f) for agent, f in truncated.items()})
                reply.infos.append(info)
        return reply

    def _reset(self, request: ResetRequest, targets: list[int]) -> ResetReply:
        seeds = request.seeds if request.seeds is not None else [None] * len(targets)
        if len(seeds) != len(targets):
            raise ProtocolError("bad_shape", f"{len(seeds)} seeds for {len(targets)} instances")
        reply = ResetReply(observations=[], infos=[])
        with self._lock:
            for i, seed in zip(targets, seeds, strict=True):
                obs, info = self._reset_one(i, seed, request.options)
                reply.observations.append(_wire(obs))
                reply.infos.append(info)
        return reply

    def _pause(self, request: PauseRequest, targets: list[int]) -> PauseReply:
        with self._lock:
            for i in targets:
                if self._paused[i] != request.paused:
                    self._paused[i] = request.paused
                    self._publish_event(i, "pause" if request.paused else "resume")
            return PauseReply(paused=[self._paused[i] for i in targets])

    def _get(self, request: GetRequest, targets: list[int]) -> GetReply:
        fields = request.fields if request.fields is not None else list(self.telemetry_fields)
        unknown = sorted(set(fields) - set(self.telemetry_fields))
        if unknown:
            raise ProtocolError(
                "unknown_field", f"{unknown}; fields are {list(self.telemetry_fields)}"
            )
        with self._lock:
            records = [self.spec.telemetry(self.envs[i]) for i in targets]
        return GetReply(values=[{f: record[f] for f in fields} for record in records])

    def _set(self, request: SetPoseRequest, targets: list[int]) -> SetPoseReply:
        pose = _given(request, self.spec.pose_fields)
        with self._lock:
            self._check_started(targets)
            values = []
            for i in targets:
                try:
                    self.spec.set_pose(self.envs[i], pose)
                except ValueError as exc:
                    raise ProtocolError("invalid_value", str(exc)) from None
                self._publish_event(i, "pose", _describe(pose))
                self._publish_state(i)
                values.append(self.spec.telemetry(self.envs[i]))
        return SetPoseReply(values=values)

    def _target(self, request: SetTargetRequest, targets: list[int]) -> SetTargetReply:
        target = _given(request, self.spec.target_fields)
        with self._lock:
            self._check_started(targets)
            commanded = []
            for i in targets:
                try:
                    now = self.spec.set_target(self.envs[i], target)
                except ValueError as exc:
                    raise ProtocolError("invalid_value", str(exc)) from None
                self._publish_event(i, "target_change", _describe(now))
                commanded.append(now)
        return SetTargetReply(targets=commanded)

    def _check_started(self, targets: list[int]) -> None:
        for i in targets:
            if self._needs_reset[i]:
                raise ProtocolError("not_reset", f"instance {i} needs a reset")

    # -- the instances --------------------------------------------------------------------------

    def _check_action(self, action: list[float]) -> None:
        if len(action) != self._action_size:
            raise ProtocolError(
                "bad_shape", f"an action has {self._action_size} values, got {len(action)}"
            )
        try:
            self.spec.validate_action(self.envs[0], action)
        except ValueError as exc:
            raise ProtocolError("invalid_value", str(exc)) from None

    def _reset_one(self, i: int, seed: int | None, options: dict[str, Any] | None):
        try:
            obs, info = self.envs[i].reset(seed=seed, options=options)
        except ValueError as exc:
            raise ProtocolError("invalid_value", str(exc)) from None
        self._needs_reset[i] = False
        self._episodes[i] += 1
        self._steps[i] = 0
        self._publish_event(i, "episode_start", "" if seed is None else f"seed={seed}")
        self._publish_state(i)
        return obs, info

    def _step_one(self, i: int, action: list[float]):
        obs, reward, terminated, truncated, info = self.envs[i].step(np.asarray(action))
        self._needs_reset[i] = terminated or truncated
        self._steps[i] += 1
        if info.get("target_changed") and self.spec.target_fields:
            self._publish_event(i, "target_change", _describe(self.spec.target(self.envs[i])))
        self._publish_state(i)
        if terminated or truncated:
            reason = info.get("termination_reason") or info.get("truncation_reason") or ""
            self._publish_event(i, "episode_end", reason)
        return obs, reward, terminated, truncated, info

    def _step_agents_one(self, i: int, actions: dict[str, np.ndarray]):
        """Step a multi-agent instance; its episode ends when no agent is left."""
        env = self.envs[i]
        obs, rewards, terminated, truncated, infos = env.step(actions)
        self._needs_reset[i] = not env.agents
        self._steps[i] += 1
        self._publish_state(i)
        if not env.agents:
            reason = "terminated" if any(terminated.values()) else "time_limit"
            self._publish_event(i, "episode_end", reason)
        return obs, rewards, terminated, truncated, infos

    def _publish_state(self, i: int) -> None:
        """Queue instance ``i``'s ``State`` as it is now (caller holds the lock)."""
        if not self._listened:
            return  # nobody subscribes: skip building the record
        state = State(
            self.keys.bridge,
            i,
            self._episodes[i],
            self._steps[i],
            self._paused[i],
            time.time_ns(),
            self.spec.telemetry(self.envs[i]),
        )
        self._states.append(state)
        self._stated.add(i)

    def _publish_event(self, i: int, kind: EventKind, detail: str = "") -> None:
        """Queue an ``Event`` of instance ``i`` (caller holds the lock)."""
        event = Event(
            self.keys.bridge, i, self._episodes[i], self._steps[i], time.time_ns(), kind, detail
        )
        (self._events_after if i in self._stated else self._events_before).append(event)

    def _send_outbox(self) -> None:
        """Encode and put what the query queued, in order (caller holds the lock)."""
        before, states, after = self._events_before, self._states, self._events_after
        self._events_before, self._states, self._events_after = [], [], []
        self._stated.clear()
        for event in before:
            self._event_pubs[event.instance].put(encode(event))
        for start in range(0, len(states), STATES_PER_MESSAGE):
            batch = states[start : start + STATES_PER_MESSAGE]
            self._state_pub.put(encode(States(self.keys.bridge, time.time_ns(), batch)))
        for event in after:
            self._event_pubs[event.instance].put(encode(event))

    def _on_matching(self, status: zenoh.MatchingStatus) -> None:
        self._listened = status.matching

    # -- real time ------------------------------------------------------------------------------

    def _on_ctrl(self, sample: zenoh.Sample) -> None:
        """Store the latest valid control for its instance; drop and count anything else."""
        try:
            index = self._instance(str(sample.key_expr).split("/")[-2])
            control = decode(payload_bytes(sample.payload), Control)
            self._check_action(control.action)
        except Exception as exc:  # bad input, or a bug: a callback must never raise
            self._counts["ctrl_dropped"] += 1
            self._last_error = f"ctrl {sample.key_expr}: {exc}"
            return
        self._controls[index] = control.action
        self._counts["ctrl_ok"] += 1

    def _run_realtime(self) -> None:
        assert self.speed is not None
        period = 1.0 / (self.spec.agent_hz(self.envs[0]) * self.speed)
        deadline = time.monotonic()
        while not self._stop.is_set():
            with self._lock:
                for i in range(self.count):
                    if self._paused[i]:
                        continue
                    if self._needs_reset[i]:
                        # Only the first episode starts by itself: one that ended holds the
                        # aircraft where it ended (crashed, as X-Plane shows a crash) until a
                        # reset query starts the next.
                        if self._episodes[i] == 0:
                            seed = None if self.seed is None else self.seed + i
                            self._reset_one(i, seed, None)
                    else:
                        self._step_one(i, self._controls[i])
                self._send_outbox()
            deadline += period
            delay = deadline - time.monotonic()
            if delay < -1.0:  # fell more than a second behind: start the schedule afresh
                deadline = time.monotonic()
            elif delay > 0:
                self._stop.wait(delay)

    # -- diagnostics ----------------------------------------------------------------------------

    def diagnostics(self) -> Diagnostics:
        return Diagnostics(
            bridge=self.keys.bridge,
            served_queries=self._counts["served"],
            rejected_queries=self._counts["rejected"],
            accepted_ctrl=self._counts["ctrl_ok"],
            dropped_ctrl=self._counts["ctrl_dropped"],
            busy_s=self._busy_s,
            last_error=self._last_error,
        )

    def _reject(self, error: ProtocolError) -> None:
        self._counts["rejected"] += 1
        self._last_error = str(error)

    def _publish_diagnostics(self) -> None:
        while not self._stop.wait(1.0):
            self._diagnostics_pub.put(encode(self.diagnostics()))
