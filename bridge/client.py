"""The bus turned back into Gymnasium: :class:`RemoteEnv` and :class:`RemoteVectorEnv`, and
into PettingZoo for a multi-agent sim: :class:`RemoteParallelEnv`.

``RemoteVectorEnv(sim="c172", num_envs=16)`` finds bridges through their liveliness tokens,
spreads its instances evenly over them (rows in bridge-name order; it may span several bridges,
on several machines, which then step in parallel), and steps all of them with one concurrent
query per bridge: one round trip per vector step. Its autoreset is Gymnasium's next-step mode,
as ``gymnasium.make_vec``'s local vector envs: the step after an episode ends resets that
instance and returns its first observation with reward 0 and neither flag set. With the same
seeds and actions it returns the same bits as the local vector env.

A bridge that disappears (its process killed) is noticed through liveliness, within
milliseconds on one host: the call in flight, or the next one, raises :class:`BridgeLost`. With
``wait=True`` a vector env instead waits for a bridge of the same name to come back and carries
on: the lost instances report ``truncated`` (``info["bridge_restarted"]``) and autoreset. Its
``on_wait`` callback hears of the loss as soon as it is noticed, and of the return.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Sequence
from typing import Any

import gymnasium as gym
import numpy as np
import zenoh
from pettingzoo import ParallelEnv

from bridge.bus import BridgeError, BridgeLost, Bus
from bridge.protocol import (
    DEFAULT_PREFIX,
    DEFAULT_ROUTER_ENDPOINT,
    AgentsInfo,
    AgentsStepReply,
    AgentsStepRequest,
    BridgeInfo,
    GetReply,
    GetRequest,
    Message,
    PauseReply,
    PauseRequest,
    ResetReply,
    ResetRequest,
    SetPoseReply,
    SetPoseRequest,
    SetTargetReply,
    SetTargetRequest,
    SpaceSpec,
    StepReply,
    StepRequest,
)


def box(spec: SpaceSpec) -> gym.spaces.Box:
    """The Gymnasium space a :class:`SpaceSpec` describes."""
    dtype = np.dtype(spec.dtype)
    return gym.spaces.Box(
        np.asarray(spec.low, dtype=dtype).reshape(spec.shape),
        np.asarray(spec.high, dtype=dtype).reshape(spec.shape),
        dtype=dtype,
    )


class _RemoteInstance:
    """What :class:`RemoteEnv` and :class:`RemoteParallelEnv` share: one instance of a bridge
    found on the bus, and queries on its keys."""

    def __init__(
        self,
        sim: str,
        bridge: str | None = None,
        instance: int = 0,
        connect: Sequence[str] = (DEFAULT_ROUTER_ENDPOINT,),
        prefix: str = DEFAULT_PREFIX,
        timeout: float = 10.0,
        discover_timeout: float = 5.0,
        session: zenoh.Session | None = None,
    ) -> None:
        self.bus = Bus(sim, connect, prefix, timeout, session)
        try:
            info = self.bus.discover([bridge] if bridge else None, discover_timeout)[0]
            if not 0 <= instance < info.count:
                raise ValueError(
                    f"bridge {info.bridge} has instances 0..{info.count - 1}, not {instance}"
                )
        except BaseException:
            self.bus.close()
            raise
        self.bridge_info, self.instance = info, instance
        self._keys = self.bus.keys(info.bridge)

    def _call(self, verb: str, request: Message, reply_type: type[Message]) -> Any:
        key = self._keys.instance_verb(self.instance, verb)
        return self.bus.query_all([(self.bridge_info.bridge, key, request)], reply_type)[0]

    def close(self) -> None:
        self.bus.close()

    def _step_call(self, verb: str, request: Message, reply_type: type[Message]) -> Any:
        try:
            return self._call(verb, request, reply_type)
        except BridgeError as exc:
            if exc.code == "not_reset":
                raise RuntimeError("call reset() before step(), and after an episode ends") from exc
            raise


def _row(action: Any, what: str = "action") -> list[float]:
    """An action as a JSON row; non-finite values raise ``ValueError`` before anything is sent."""
    values = np.asarray(action, dtype=np.float64)
    if not np.isfinite(values).all():
        raise ValueError(f"{what} must be finite, got {values.tolist()}")
    return values.ravel().tolist()


class RemoteEnv(_RemoteInstance, gym.Env):
    """One bridged instance as a ``gymnasium.Env``, addressed on its own keys.

    Args:
        sim: the sim's name on the bus (``"c172"``).
        bridge: the bridge's name; by default the first (by name) found on the bus.
        instance: the instance's index on that bridge.
        connect: Zenoh endpoints to connect to (default: the embedded router on this machine).
        timeout: seconds to wait for a reply.
        session: an open Zenoh session to use instead of opening one.
    """

    metadata = {"render_modes": []}  # noqa: RUF012  (Gymnasium's class attribute)

    def __init__(self, sim: str = "c172", *args: Any, **kwargs: Any) -> None:
        super().__init__(sim, *args, **kwargs)
        self.observation_space = box(self.bridge_info.observation_space)
        self.action_space = box(self.bridge_info.action_space)

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None):
        super().reset(seed=seed)
        reply = self._call("reset", ResetRequest(seeds=[seed], options=options), ResetReply)
        if isinstance(reply.observations[0], dict):
            raise ValueError(
                f"{self.bridge_info.sim} is a multi-agent sim: use RemoteParallelEnv, not RemoteEnv"
            )
        return np.asarray(reply.observations[0], dtype=self.observation_space.dtype), reply.infos[0]

    def step(self, action: Any):
        reply = self._step_call("step", StepRequest(actions=[_row(action)]), StepReply)
        obs = np.asarray(reply.observations[0], dtype=self.observation_space.dtype)
        return obs, reply.rewards[0], reply.terminated[0], reply.truncated[0], reply.infos[0]

    def telemetry(self, fields: list[str] | None = None) -> dict[str, Any]:
        return self._call("get", GetRequest(fields=fields), GetReply).values[0]

    def set_pose(self, **pose: float) -> dict[str, Any]:
        return self._call("set", SetPoseRequest(**pose), SetPoseReply).values[0]

    def set_target(
        self, heading_deg: float | None = None, altitude_ft: float | None = None
    ) -> dict[str, float]:
        """Command a new target now; returns the whole target commanded."""
        request = SetTargetRequest(heading_deg=heading_deg, altitude_ft=altitude_ft)
        return self._call("target", request, SetTargetReply).targets[0]

    def pause(self, paused: bool = True) -> bool:
        return self._call("pause", PauseRequest(paused=paused), PauseReply).paused[0]


class RemoteParallelEnv(_RemoteInstance, ParallelEnv):
    """One bridged instance of a multi-agent sim (``swarm``) as a PettingZoo ``ParallelEnv``:
    one ``step_agents`` round trip per step, every agent's action in, every agent's figures
    out. Arguments as :class:`RemoteEnv`'s."""

    metadata = {"name": "skybridge_remote_parallel_v0", "render_modes": []}  # noqa: RUF012

    def __init__(self, sim: str = "swarm", *args: Any, **kwargs: Any) -> None:
        super().__init__(sim, *args, **kwargs)
        try:
            calls = [(self.bridge_info.bridge, self._keys.verb("agents"), None)]
            agents = self.bus.query_all(calls, AgentsInfo)[0]
        except BaseException:
            self.bus.close()
            raise
        self.possible_agents = list(agents.agents)
        self.agents: list[str] = []
        self._observation_spaces = dict(
            zip(self.possible_agents, map(box, agents.observation_spaces), strict=True)
        )
        self._action_spaces = dict(
            zip(self.possible_agents, map(box, agents.action_spaces), strict=True)
        )

    def observation_space(self, agent: str) -> gym.spaces.Box:
        return self._observation_spaces[agent]

    def action_space(self, agent: str) -> gym.spaces.Box:
        return self._action_spaces[agent]

    def _observations(self, values: dict[str, list[float]]) -> dict[str, np.ndarray]:
        return {
            agent: np.asarray(obs, dtype=self._observation_spaces[agent].dtype)
            for agent, obs in values.items()
        }

    def reset(self, seed: int | None = None, options: dict[str, Any] | None = None):
        reply = self._call("reset", ResetRequest(seeds=[seed], options=options), ResetReply)
        self.agents = list(self.possible_agents)
        return self._observations(reply.observations[0]), reply.infos[0]

    def step(self, actions: dict[str, Any]):
        rows = {agent: _row(action, f"{agent}'s action") for agent, action in actions.items()}
        request = AgentsStepRequest(actions=[rows])
        reply = self._step_call("step_agents", request, AgentsStepReply)
        terminated, truncated = reply.terminated[0], reply.truncated[0]
        self.agents = [a for a in self.agents if not (terminated.get(a) or truncated.get(a))]
        observations = self._observations(reply.observations[0])
        return observations, reply.rewards[0], terminated, truncated, reply.infos[0]


def batch_infos(rows: Sequence[dict[str, Any]], num_envs: int) -> dict[str, Any]:
    """The vector info of ``rows`` (one info dict per env), as Gymnasium's
    ``VectorEnv._add_info`` builds it row by row: each key an array over the envs (of the type
    of its first value; ``final_obs`` and other objects an object array), with its ``_key``
    mask, dicts within as dicts. Built a key at a time: the row-by-row merge was a third of a
    bus step's CPU on the trainer's side at 16 envs."""
    infos: dict[str, Any] = {}
    first_keys = rows[0].keys() if rows else {}.keys()
    uniform = len(rows) == num_envs and all(row.keys() == first_keys for row in rows)
    every = list(range(num_envs))
    for key in first_keys if uniform else dict.fromkeys(key for row in rows for key in row):
        if uniform:  # every env has every key: the usual step
            present, values = every, [row[key] for row in rows]
        else:
            present = [i for i, row in enumerate(rows) if key in row]
            values = [rows[i][key] for i in present]
        first = values[0]
        if key != "final_obs" and isinstance(first, dict):
            sub = [{}] * num_envs
            for i, value in zip(present, values, strict=True):
                sub[i] = value
            array = batch_infos(sub, num_envs)
        elif key != "final_obs" and (
            type(first) in (int, float, bool) or isinstance(first, np.number)
        ):
            if uniform:
                array = np.array(values, dtype=type(first))
            else:
                array = np.zeros(num_envs, dtype=type(first))
                array[present] = values
        else:
            if key == "final_obs" or not isinstance(first, np.ndarray):
                array = np.full(num_envs, fill_value=None, dtype=object)
            else:  # arrays of one shape, as Gymnasium assumes
                array = np.zeros((num_envs, *first.shape), dtype=first.dtype)
            for i, value in zip(present, values, strict=True):
                array[i] = value
        if uniform:
            mask = np.ones(num_envs, dtype=np.bool_)
        else:
            mask = np.zeros(num_envs, dtype=np.bool_)
            mask[present] = True
        infos[key], infos[f"_{key}"] = array, mask
    return infos


class RemoteVectorEnv(gym.vector.VectorEnv):
    """``num_envs`` bridged instances as one ``gymnasium.vector.VectorEnv``.

    Args:
        sim: the sim's name on the bus (``"c172"``).
        num_envs: how many instances to take, spread evenly over the bridges.
        connect: Zenoh endpoints to connect to (default: the embedded router on this machine).
        bridges: use only these bridges (all of them must be found).
        wait: on a lost bridge, wait for it to come back instead of raising :class:`BridgeLost`.
        wait_timeout: how long ``wait`` waits, in seconds (``None``: for ever).
        on_wait: called with ``(bridge, False)`` when ``wait`` starts waiting for a lost bridge,
            and with ``(bridge, True)`` when it is back.
        timeout: seconds to wait for a reply.
        discover_timeout: seconds to wait for the bridges to appear.
        session: an open Zenoh session to use instead of opening one.
    """

    metadata = {"autoreset_mode": gym.vector.AutoresetMode.NEXT_STEP}  # noqa: RUF012

    def __init__(
        self,
        sim: str = "c172",
        num_envs: int = 1,
        connect: Sequence[str] = (DEFAULT_ROUTER_ENDPOINT,),
        prefix: str = DEFAULT_PREFIX,
        bridges: Sequence[str] | None = None,
        wait: bool = False,
        wait_timeout: float | None = None,
        timeout: float = 10.0,
        discover_timeout: float = 5.0,
        session: zenoh.Session | None = None,
        on_wait: Callable[[str, bool], None] | None = None,
    ) -> None:
        if num_envs < 1:
            raise ValueError(f"num_envs must be >= 1, got {num_envs}")
        self.bus = Bus(sim, connect, prefix, timeout, session)
        try:
            self._plan = self._allocate(
                self._discover(bridges, num_envs, discover_timeout), num_envs
            )
        except BaseException:
            self.bus.close()
            raise
        self.num_envs, self.wait, self.wait_timeout = num_envs, wait, wait_timeout
        self.on_wait = on_wait
        self._arrivals = {bridge: self.bus.arrivals(bridge) for bridge in self.bridges}
        self.single_observation_space = box(self._infos[0].observation_space)
        self.single_action_space = box(self._infos[0].action_space)
        self.observation_space = gym.vector.utils.batch_space(
            self.single_observation_space, num_envs
        )
        self.action_space = gym.vector.utils.batch_space(self.single_action_space, num_envs)
        self._last_obs = np.zeros(
            self.observation_space.shape, dtype=self.single_observation_space.dtype
        )
        self._started = False

    def _discover(
        self, bridges: Sequence[str] | None, num_envs: int, timeout: float
    ) -> list[BridgeInfo]:
        """The bridges to use: the named ones, or those seen until they hold ``num_envs``
        instances (bridges starting together appear one by one) or ``timeout`` passes."""
        deadline = time.monotonic() + timeout
        infos = self.bus.discover(bridges, timeout)
        while not bridges and sum(info.count for info in infos) < num_envs:
            seen = {info.bridge for info in infos}
            if not self.bus.wait_for(
                lambda alive, seen=seen: alive - seen, deadline - time.monotonic()
            ):
                break  # _allocate says how many there are
            infos = self.bus.discover(None, max(0.0, deadline - time.monotonic()))
        return infos

    def _allocate(
        self, infos: list[BridgeInfo], num_envs: int
    ) -> list[tuple[str, list[int], slice]]:
        first = infos[0]
        for info in infos:
            if info.mode != "lockstep":
                raise ValueError(
                    f"bridge {info.bridge} runs in real time; a vector env needs lockstep"
                )
            if (info.observation_space, info.action_space) != (
                first.observation_space,
                first.action_space,
            ):
                raise ValueError(f"bridges {first.bridge} and {info.bridge} host different spaces")
        # Spread the instances evenly over the bridges (round robin over spare capacity), so
        # that bridges on other cores or machines step in parallel.
        takes = [0] * len(infos)
        while sum(takes) < num_envs:
            spare = [k for k, info in enumerate(infos) if takes[k] < info.count]
            if not spare:
                found = ", ".join(f"{i.bridge} ({i.count})" for i in infos)
                raise ValueError(
                    f"asked for {num_envs} instances; the bridges have {sum(takes)}: {found}"
                )
            for k in spare[: num_envs - sum(takes)]:
                takes[k] += 1
        plan, start = [], 0
        for info, take in zip(infos, takes, strict=True):
            if take:
                plan.append((info.bridge, list(range(take)), slice(start, start + take)))
                start += take
        self._infos = infos
        return plan

    @property
    def bridges(self) -> list[str]:
        """The bridges this env spans, in row order."""
        return [bridge for bridge, _, _ in self._plan]

    def reset(
        self, *, seed: int | list[int | None] | None = None, options: dict[str, Any] | None = None
    ):
        if seed is None:
            seeds: list[int | None] = [None] * self.num_envs
        elif isinstance(seed, int):
            seeds = [seed + i for i in range(self.num_envs)]
        else:
            seeds = list(seed)
            if len(seeds) != self.num_envs:
                raise ValueError(f"{len(seeds)} seeds for {self.num_envs} envs")
        calls = [
            (
                bridge,
                self.bus.keys(bridge).verb("reset"),
                ResetRequest(seeds=seeds[rows], options=options, instances=idx),
            )
            for bridge, idx, rows in self._plan
        ]
        self._arrivals = {bridge: self.bus.arrivals(bridge) for bridge in self.bridges}
        replies = self._with_wait(lambda: self.bus.query_all(calls, ResetReply))
        obs = self._stack([r.observations for r in replies])
        infos = batch_infos([i for r in replies for i in r.infos], self.num_envs)
        self._last_obs, self._started = obs, True
        return obs, infos

    def step(self, actions: Any):
        if not self._started:
            raise RuntimeError("call reset() before step()")
        actions = np.asarray(actions, dtype=np.float64)
        if actions.shape != self.action_space.shape:
            raise ValueError(
                f"actions must have shape {self.action_space.shape}, got {actions.shape}"
            )
        if not np.isfinite(actions).all():
            raise ValueError("actions must be finite")
        rows = actions.tolist()
        calls = [
            (
                bridge,
                self.bus.keys(bridge).verb("step"),
                StepRequest(actions=rows[sl], instances=idx, autoreset=True),
            )
            for bridge, idx, sl in self._plan
        ]
        observations: list[Any] = []
        rewards: list[float] = []
        terminated: list[bool] = []
        truncated: list[bool] = []
        infos_by_row: list[dict[str, Any]] = []
        for (_, idx, sl), reply in zip(self._plan, self._step_replies(calls), strict=True):
            if reply is None:  # the bridge came back empty: those episodes end here
                observations += self._last_obs[sl].tolist()
                rewards += [0.0] * len(idx)
                terminated += [False] * len(idx)
                truncated += [True] * len(idx)
                infos_by_row += [{"bridge_restarted": True}] * len(idx)
                continue
            observations += reply.observations
            rewards += reply.rewards
            terminated += reply.terminated
            truncated += reply.truncated
            infos_by_row += reply.infos
        obs = np.asarray(observations, dtype=self.single_observation_space.dtype)
        infos = batch_infos(infos_by_row, self.num_envs)
        self._last_obs = obs
        return (
            obs,
            np.asarray(rewards, dtype=np.float64),
            np.asarray(terminated, dtype=np.bool_),
            np.asarray(truncated, dtype=np.bool_),
            infos,
        )

    def _step_replies(self, calls: list[tuple[str, str, Message]]) -> list[StepReply | None]:
        """The step replies in plan order; ``None`` for a bridge that was lost and came back."""
        # A bridge that left and came back since the last call lost its episodes all the same.
        restarted = {b for b, _, _ in calls if self.bus.arrivals(b) != self._arrivals[b]}
        answers = iter(
            self.bus.query_all(
                [call for call in calls if call[0] not in restarted],
                StepReply,
                return_exceptions=True,
            )
        )
        results = [BridgeLost(b) if b in restarted else next(answers) for b, _, _ in calls]
        for result in results:
            if isinstance(result, Exception) and not (self.wait and isinstance(result, BridgeLost)):
                raise result
        replies: list[StepReply | None] = []
        for result in results:
            if isinstance(result, BridgeLost):
                self._wait_back(result.bridge)
                replies.append(None)
            else:
                replies.append(result)
        return replies

    def _with_wait(self, query: Any) -> Any:
        while True:
            try:
                return query()
            except BridgeLost as lost:
                if not self.wait:
                    raise
                self._wait_back(lost.bridge)

    def _wait_back(self, bridge: str) -> None:
        if self.on_wait is not None:
            self.on_wait(bridge, False)
        if not self.bus.wait_for(lambda alive: bridge in alive, self.wait_timeout):
            raise BridgeLost(bridge)
        needed = max(idx[-1] for b, idx, _ in self._plan if b == bridge) + 1
        if self.bus.info(bridge).count < needed:
            raise RuntimeError(f"bridge {bridge} came back with fewer than {needed} instances")
        self._arrivals[bridge] = self.bus.arrivals(bridge)
        if self.on_wait is not None:
            self.on_wait(bridge, True)

    def _stack(self, parts: list[list[Any]]) -> np.ndarray:
        return np.asarray(
            [row for part in parts for row in part], dtype=self.single_observation_space.dtype
        )

    def close_extras(self, **kwargs: Any) -> None:
        self.bus.close()
