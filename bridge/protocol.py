"""The Skybridge wire protocol: key expressions and every message, defined once.

Messages are UTF-8 JSON objects, each described by one :class:`msgspec.Struct` below. The same
classes validate on decode (types, unknown fields, ranges, finite numbers, a size cap) and give
each message's JSON Schema (:func:`json_schema`), which the bridge, the clients, the recorder and
the adapters all share. ``PROTOCOL_VERSION`` is in every schema's ``$id`` and in
:class:`BridgeInfo`; a change that breaks old peers bumps it.

Key layout under a prefix (default ``skybridge``), for a bridge named ``B`` hosting sim ``S``::

    <prefix>/S/B                  liveliness token of the bridge
    <prefix>/S/B/<verb>           batch queries for the bridge's instances:
                                  step, reset, pause, get, set, info; a multi-agent sim
                                  (the swarm) steps with step_agents and names its agents'
                                  spaces on agents
    <prefix>/S/B/diagnostics      publication: counters (dropped ctrl puts, rejected queries)
    <prefix>/S/B/state            publication: the telemetry of the instances each query (or
                                  real-time tick) moved, one States message for all of them
    <prefix>/S/B/<i>              liveliness token of instance i (0-based)
    <prefix>/S/B/<i>/<verb>       queries for instance i alone: step, reset, pause, get, set,
                                  target, step_agents
    <prefix>/S/B/<i>/event        publication: episode start / end, target change, pause, pose
    <prefix>/S/B/<i>/ctrl         subscription: real-time controls for instance i (latest wins)

and for an agent named ``A`` (the trainer or the autopilot service)::

    <prefix>/agent/A              liveliness token of the agent
    <prefix>/agent/A/target       subscription: a new target for the aircraft the agent flies
    <prefix>/agent/A/status       publication: what the autopilot is doing (a few times a second)
    <prefix>/agent/A/navigate     subscription: the autopilot's mission and navigation mode
                                  (auto, guided, loiter, rtl, hold, manual)
    <prefix>/agent/A/metrics      publication: training figures after every update

and for a service of kind ``K`` named ``N`` (the recorder, the MAVLink and XPC adapters, the
live Foxglove server)::

    <prefix>/service/K/N          liveliness token of the service, while it runs

Every long-running process declares one token: a bridge its ``<prefix>/S/B``, an agent its
``<prefix>/agent/A``, a service its ``<prefix>/service/K/N`` (``skybridge health`` probes them).

A query is answered with exactly one reply: the ``*Reply`` message, or an error reply
(:class:`ErrorReply`, sent with Zenoh's ``reply_err``).
"""

from __future__ import annotations

import re
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Annotated, Any, Literal, TypeVar

import msgspec
from msgspec import Meta, Struct

PROTOCOL_VERSION = 2
DEFAULT_PREFIX = "skybridge"
DEFAULT_ROUTER_ENDPOINT = "tcp/127.0.0.1:7447"
MAX_PAYLOAD_BYTES = 1 << 20
STATES_PER_MESSAGE = 256  # about 1 KB each: far inside MAX_PAYLOAD_BYTES

# JSON has no NaN or Inf literals; the bounds also reject overflowing literals such as 1e999.
Finite = Annotated[float, Meta(ge=-1e15, le=1e15)]
Index = Annotated[int, Meta(ge=0, lt=1 << 16)]
Seed = Annotated[int, Meta(ge=0, le=(1 << 63) - 1)]
Name = Annotated[str, Meta(pattern=r"^[A-Za-z0-9_.-]{1,64}$")]
Count = Annotated[int, Meta(ge=0, le=(1 << 63) - 1)]  # steps, episodes, nanoseconds
# An integer a double holds exactly: a 400-digit literal is refused here, not deep in a sim.
Integer = Annotated[int, Meta(ge=-(1 << 53), le=1 << 53)]
Number = bool | Integer | Finite
# A telemetry value: a number, a string, or a list of numbers (or of lists of numbers, the
# swarm's positions). Typed to the last level, nothing nests deeper.
TelemetryValue = Number | str | None | list[Number | list[Number]]
Telemetry = dict[str, TelemetryValue]
OptionValue = Number | str | None | list[Number | str]
# Reset options: a sim's overrides, as nested as a task's sections (see sim.tasks.make_task).
Options = dict[str, OptionValue | dict[str, OptionValue | dict[str, OptionValue]]]

QUERY_VERBS = ("step", "reset", "pause", "get", "set", "target", "step_agents")
BRIDGE_VERBS = (*QUERY_VERBS, "info", "agents")
_CHUNK = re.compile(r"^[A-Za-z0-9_.-]{1,64}$")
# Key chunks right under the prefix that hold other keys than a sim's.
RESERVED_SIM_NAMES = ("agent", "service")
SERVICE_KINDS = ("recorder", "mavlink", "xpc", "foxglove")


class Message(Struct, forbid_unknown_fields=True):
    """Base of every message: unknown fields are an error, never silently dropped."""


class StepRequest(Message):
    """Advance each addressed instance exactly one agent step.

    ``actions`` holds one row per addressed instance: the instances listed in ``instances``, or
    all of the bridge's in order when it is ``None`` (on an instance key: exactly one row).
    With ``autoreset`` an instance whose episode ended on the previous step is reset instead of
    stepped, Gymnasium's next-step autoreset: its row of the reply is the reset observation with
    reward 0 and neither flag set.
    """

    actions: list[list[Finite]]
    instances: list[Index] | None = None
    autoreset: bool = False


class StepReply(Message):
    observations: list[Any]
    rewards: list[float]
    terminated: list[bool]
    truncated: list[bool]
    infos: list[dict[str, Any]]


class AgentsStepRequest(Message):
    """Advance each addressed instance of a multi-agent sim one step: all its agents at once.

    ``actions`` holds one object per addressed instance (as :class:`StepRequest`'s rows),
    mapping every live agent's name to its action. ``autoreset`` as in :class:`StepRequest`:
    the row of an instance whose episode had ended is its reset observations, rewards 0.
    A multi-agent sim's ``reset`` replies with one such object of observations per instance.
    """

    actions: list[dict[Name, list[Finite]]]
    instances: list[Index] | None = None
    autoreset: bool = False


class AgentsStepReply(Message):
    """One object per addressed instance, keyed by agent name (PettingZoo's parallel step)."""

    observations: list[dict[str, list[float]]]
    rewards: list[dict[str, float]]
    terminated: list[dict[str, bool]]
    truncated: list[dict[str, bool]]
    infos: list[dict[str, dict[str, Any]]]


class ResetRequest(Message):
    """Start new episodes. ``seeds`` has one entry per addressed instance (or is ``None``);
    ``options`` are the sim's reset options (for the C172, per-episode task overrides)."""

    seeds: list[Seed | None] | None = None
    options: Options | None = None
    instances: list[Index] | None = None


class ResetReply(Message):
    observations: list[Any]
    infos: list[dict[str, Any]]


class PauseRequest(Message):
    """Freeze (``paused=True``) or release the addressed instances, as X-Plane's SIMU."""

    paused: bool
    instances: list[Index] | None = None


class PauseReply(Message):
    paused: list[bool]


class GetRequest(Message):
    """Read named telemetry fields (all of them when ``fields`` is ``None``), as XPC's GETD."""

    fields: list[str] | None = None
    instances: list[Index] | None = None


class GetReply(Message):
    values: list[Telemetry]


GroundVelocity = Annotated[float, Meta(ge=-600.0, le=600.0)]  # ft/s, about 355 kt
BodyRate = Annotated[float, Meta(ge=-720.0, le=720.0)]  # deg/s, two turns a second


class SetPoseRequest(Message):
    """Place the aircraft, as XPC's POSI: the given fields change, the others keep their value.

    The flight re-initialises at the new pose with its weather, flying level at its current
    airspeed without rotation, unless velocity or rate fields are given (as X-Plane's velocity
    and rate datarefs): then with the current velocity (rates) but for those. The airspeed and
    a velocity exclude each other. The episode, its step count and its target carry on.
    """

    latitude_deg: Annotated[float, Meta(ge=-89.0, le=89.0)] | None = None
    longitude_deg: Annotated[float, Meta(ge=-180.0, le=180.0)] | None = None
    altitude_ft: Annotated[float, Meta(ge=0.0, le=40_000.0)] | None = None
    heading_deg: Annotated[float, Meta(ge=0.0, le=360.0)] | None = None
    pitch_deg: Annotated[float, Meta(ge=-90.0, le=90.0)] | None = None
    roll_deg: Annotated[float, Meta(ge=-180.0, le=180.0)] | None = None
    airspeed_kcas: Annotated[float, Meta(ge=0.0, le=300.0)] | None = None
    velocity_north_fps: GroundVelocity | None = None
    velocity_east_fps: GroundVelocity | None = None
    velocity_down_fps: GroundVelocity | None = None
    roll_rate_dps: BodyRate | None = None
    pitch_rate_dps: BodyRate | None = None
    yaw_rate_dps: BodyRate | None = None
    instances: list[Index] | None = None


class SetPoseReply(Message):
    values: list[Telemetry]


Heading = Annotated[float, Meta(ge=0.0, le=360.0)]
Altitude = Annotated[float, Meta(ge=0.0, le=20_000.0)]


class SetTargetRequest(Message):
    """Command a new target now; the fields not given keep their value."""

    heading_deg: Heading | None = None
    altitude_ft: Altitude | None = None
    instances: list[Index] | None = None


class SetTargetReply(Message):
    targets: list[dict[str, float]]


class Control(Message):
    """A real-time control put on an instance's ``ctrl`` key: the action held until the next."""

    action: list[Finite]


class ErrorReply(Message):
    """The payload of every error reply. ``code`` is one of :data:`ERROR_CODES`."""

    code: str
    message: str


class SpaceSpec(Message):
    """A Gymnasium ``Box``: enough for a client to rebuild the space exactly."""

    shape: list[int]
    low: list[float]
    high: list[float]
    dtype: str


class AgentsInfo(Message):
    """A multi-agent sim's agents and each one's spaces (the bridge's ``agents`` query);
    :class:`BridgeInfo` carries the first agent's."""

    agents: list[str]
    observation_spaces: list[SpaceSpec]
    action_spaces: list[SpaceSpec]


class BridgeInfo(Message):
    bridge: str
    sim: str
    variant: str
    count: int
    version: int
    mode: Literal["lockstep", "realtime"]
    speed: float
    agent_hz: float
    observation_space: SpaceSpec
    action_space: SpaceSpec
    telemetry_fields: list[str]


class State(Message):
    """An instance's telemetry record after a step, reset or pose, as :class:`States` carries
    it."""

    bridge: str
    instance: Index
    episode: Count
    step: Count
    paused: bool
    stamp_ns: Count
    telemetry: Telemetry


class States(Message):
    """Published on a bridge's ``state`` key: the ``State`` of every instance that one query
    (or one real-time tick) moved, in the order they moved (a bridge of more than
    :data:`STATES_PER_MESSAGE` instances splits them over several messages). One message per
    bridge and step, not one per instance: on a training bus that steps 16 aircraft thousands
    of times a second, every message costs each subscriber (the recorder, the MAVLink adapter)
    far more than its bytes do."""

    bridge: str
    stamp_ns: Count
    states: list[State]


EventKind = Literal["episode_start", "episode_end", "target_change", "pause", "resume", "pose"]


class Event(Message):
    """Something a recording should mark, published on an instance's ``event`` key.

    ``detail`` says more: the reason an episode ended (``time_limit``, ``ground_contact``, ...),
    the new target as ``"heading_deg=164 altitude_ft=6000"``, or the empty string.
    """

    bridge: str
    instance: Index
    episode: Count
    step: Count
    stamp_ns: Count
    kind: EventKind
    detail: str = ""


class Diagnostics(Message):
    """Published every second on the bridge's ``diagnostics`` key. ``busy_s`` is the total
    time spent serving queries: its growth against the wall clock is the bridge's load."""

    bridge: str
    served_queries: Count
    rejected_queries: Count
    accepted_ctrl: Count
    dropped_ctrl: Count
    busy_s: Finite
    last_error: str


class AgentTarget(Message):
    """A put on an agent's ``target`` key: the autopilot flies the new target from now on."""

    heading_deg: Heading | None = None
    altitude_ft: Altitude | None = None


MissionCommand = Literal[
    "waypoint",
    "loiter_unlimited",
    "loiter_turns",
    "loiter_time",
    "return_to_launch",
    "jump",
    "change_altitude",
]
Latitude = Annotated[float, Meta(ge=-89.0, le=89.0)]
Longitude = Annotated[float, Meta(ge=-180.0, le=180.0)]
Distance = Annotated[float, Meta(ge=0.0, le=100_000.0)]  # metres
MAX_MISSION_ITEMS = 1000


class MissionItem(Message):
    """One item of a mission, as MAVLink's ``MISSION_ITEM_INT`` of the same command.

    ``waypoint``: fly to ``latitude_deg`` / ``longitude_deg`` (reached within ``radius_m``, or
    on passing it); ``loiter_*``: circle the point at ``radius_m``, ``clockwise`` or not, for
    ever, ``turns`` times or ``time_s`` seconds; ``return_to_launch``: fly home and circle it;
    ``jump``: go on at item ``jump_to``, ``repeat`` times (-1: for ever); ``change_altitude``:
    the target altitude from now on. ``altitude_ft`` is above mean sea level; a navigation
    item without one keeps the altitude target it has. Which fields each command needs:
    :data:`MISSION_FIELDS` (:func:`check_mission`).
    """

    command: MissionCommand
    latitude_deg: Latitude | None = None
    longitude_deg: Longitude | None = None
    altitude_ft: Altitude | None = None
    radius_m: Distance | None = None
    clockwise: bool = True
    turns: Annotated[float, Meta(gt=0.0, le=1000.0)] | None = None
    time_s: Annotated[float, Meta(gt=0.0, le=86_400.0)] | None = None
    jump_to: Index | None = None
    repeat: Annotated[int, Meta(ge=-1, le=10_000)] | None = None


NAVIGATION_COMMANDS = (
    "waypoint",
    "loiter_unlimited",
    "loiter_turns",
    "loiter_time",
    "return_to_launch",
)
# What each mission command needs besides its name.
MISSION_FIELDS: dict[str, tuple[str, ...]] = {
    "waypoint": ("latitude_deg", "longitude_deg"),
    "loiter_unlimited": ("latitude_deg", "longitude_deg"),
    "loiter_turns": ("latitude_deg", "longitude_deg", "turns"),
    "loiter_time": ("latitude_deg", "longitude_deg", "time_s"),
    "return_to_launch": (),
    "jump": ("jump_to", "repeat"),
    "change_altitude": ("altitude_ft",),
}


def check_mission(items: list[MissionItem]) -> str | None:
    """The reason ``items`` cannot be flown, or ``None``."""
    for index, item in enumerate(items):
        missing = [name for name in MISSION_FIELDS[item.command] if getattr(item, name) is None]
        if missing:
            return f"item {index} ({item.command}) needs {', '.join(missing)}"
        if item.command == "jump" and item.jump_to >= len(items):
            return f"item {index} jumps to {item.jump_to}, beyond the mission's {len(items)} items"
    if items and not any(item.command in NAVIGATION_COMMANDS for item in items):
        return "the mission has no navigation item"
    return None


NavigationMode = Literal["hold", "auto", "guided", "loiter", "rtl", "manual"]


class AgentNavigate(Message):
    """A put on an agent's ``navigate`` key: a new mission, a new mode, or both (the mission is
    taken first, so one put can upload a mission and start it).

    ``mission``: the items flown in ``auto``, from item 0 (an empty list clears it). ``mode``:
    ``hold`` flies the targets of the ``target`` key; ``auto`` the mission, from item
    ``current`` if given; ``guided`` to ``latitude_deg`` / ``longitude_deg`` (and
    ``altitude_ft``), then circles it at ``radius_m``; ``loiter`` circles where it is; ``rtl``
    flies home and circles it; ``manual`` stops flying (whoever sends controls flies).
    """

    mode: NavigationMode | None = None
    mission: Annotated[list[MissionItem], Meta(max_length=MAX_MISSION_ITEMS)] | None = None
    latitude_deg: Latitude | None = None
    longitude_deg: Longitude | None = None
    altitude_ft: Altitude | None = None
    radius_m: Distance | None = None
    current: Index | None = None


class AgentStatus(Message):
    """Published by the autopilot service on its ``status`` key.

    The navigation fields say what the guidance is doing: its mode, the mission's length, the
    item it flies (``mission_current``, -1 for none), how many items it has reached since the
    mission started (``mission_reached``; the last one is ``last_reached``), the distance to
    the point it flies to and the cross-track error of its leg (positive right of it), and its
    home: the point under the episode's start, at the terrain's elevation.
    """

    agent: str
    policy: str
    mode: Literal["autopilot", "paused", "stopped"]
    sim: str
    bridge: str
    instance: Index
    episode: Count
    step: Count
    stamp_ns: Count
    target_heading_deg: Finite
    target_altitude_ft: Finite
    altitude_error_ft: Finite
    heading_error_deg: Finite
    in_band: bool
    navigation: NavigationMode = "hold"
    mission_items: Count = 0
    mission_current: Annotated[int, Meta(ge=-1, lt=1 << 16)] = -1
    mission_reached: Count = 0
    last_reached: Index | None = None
    distance_m: Finite | None = None
    crosstrack_m: Finite | None = None
    home_latitude_deg: Latitude | None = None
    home_longitude_deg: Longitude | None = None
    home_altitude_ft: Finite | None = None


class TrainingMetrics(Message):
    """Published by a trainer on its ``metrics`` key after every update. Figures over the
    episodes that ended since the previous update are NaN-free: ``None`` when none ended."""

    agent: str
    algo: str
    update: Count
    global_step: Count
    stamp_ns: Count
    steps_per_s: Finite
    episodes: Count
    mean_return: Finite | None
    mean_length: Finite | None
    in_band_pct: Finite | None
    losses: dict[str, Finite | None]  # a diverged loss (NaN) is encoded as null


ERROR_CODES = {
    "too_large": "the payload exceeds MAX_PAYLOAD_BYTES",
    "malformed": "the payload is not valid JSON",
    "invalid": "the message does not match its schema",
    "unknown_key": "no such verb or instance under this bridge",
    "bad_shape": "wrong number of rows, or of values in a row",
    "invalid_value": "the sim rejected a value (non-finite, out of range, unknown option)",
    "unknown_field": "a telemetry field the sim does not have",
    "paused": "an addressed instance is paused",
    "not_reset": "an addressed instance needs a reset first",
    "realtime": "lockstep steps are refused while the bridge runs in real time",
    "internal": "the bridge failed; the message says how",
}

MESSAGES: tuple[type[Message], ...] = (
    StepRequest,
    StepReply,
    ResetRequest,
    ResetReply,
    PauseRequest,
    PauseReply,
    GetRequest,
    GetReply,
    SetPoseRequest,
    SetPoseReply,
    SetTargetRequest,
    SetTargetReply,
    Control,
    ErrorReply,
    BridgeInfo,
    AgentsStepRequest,
    AgentsStepReply,
    AgentsInfo,
    State,
    States,
    Event,
    Diagnostics,
    AgentTarget,
    AgentNavigate,
    AgentStatus,
    TrainingMetrics,
)
# The request each query verb takes, and the reply it gives.
REQUESTS: dict[str, type[Message]] = {
    "step": StepRequest,
    "reset": ResetRequest,
    "pause": PauseRequest,
    "get": GetRequest,
    "set": SetPoseRequest,
    "target": SetTargetRequest,
    "step_agents": AgentsStepRequest,
}

M = TypeVar("M", bound=Message)


class ProtocolError(ValueError):
    """A message that cannot be accepted; ``code`` is one of :data:`ERROR_CODES`."""

    def __init__(self, code: str, message: str) -> None:
        super().__init__(f"{code}: {message}")
        self.code = code
        self.message = message

    def to_reply(self) -> ErrorReply:
        return ErrorReply(code=self.code, message=self.message)


_encoder = msgspec.json.Encoder()
_decoders: dict[type, msgspec.json.Decoder] = {}


def home_below(telemetry: Mapping[str, Any]) -> tuple[float, float, float]:
    """The home of an aircraft first seen with ``telemetry``: the point under it at the
    terrain's elevation (latitude, longitude, feet above sea level), so that a ground station's
    relative altitude is the height above the ground, as it expects."""
    terrain_ft = telemetry["altitude_ft"] - telemetry["altitude_agl_ft"]
    return telemetry["latitude_deg"], telemetry["longitude_deg"], terrain_ft


def encode(message: Message) -> bytes:
    """The JSON bytes of ``message``."""
    return _encoder.encode(message)


def payload_bytes(payload: Any) -> bytes | None:
    """The bytes of a received Zenoh payload (``ZBytes``, or ``None``), refused as
    ``too_large`` before they are copied out of Zenoh's buffers."""
    if payload is None:
        return None
    if len(payload) > MAX_PAYLOAD_BYTES:
        raise ProtocolError("too_large", f"{len(payload)} bytes, at most {MAX_PAYLOAD_BYTES}")
    return payload.to_bytes()


def decode(payload: bytes | bytearray | memoryview | None, message_type: type[M]) -> M:
    """Parse and validate ``payload`` as ``message_type``; raise :class:`ProtocolError`."""
    data = b"{}" if payload is None or len(payload) == 0 else payload
    if len(data) > MAX_PAYLOAD_BYTES:
        raise ProtocolError("too_large", f"{len(data)} bytes, at most {MAX_PAYLOAD_BYTES}")
    decoder = _decoders.get(message_type)
    if decoder is None:
        decoder = _decoders[message_type] = msgspec.json.Decoder(message_type)
    try:
        return decoder.decode(data)
    except msgspec.ValidationError as exc:
        raise ProtocolError("invalid", f"{message_type.__name__}: {exc}") from None
    except msgspec.DecodeError as exc:
        raise ProtocolError("malformed", str(exc)) from None
    except RecursionError:  # an untyped field (``Any``) nested thousands deep
        raise ProtocolError("malformed", "nested too deeply") from None


def json_schema(message_type: type[Message]) -> dict[str, Any]:
    """The JSON Schema (draft 2020-12) of one message type, with a versioned ``$id``."""
    schema = msgspec.json.schema(message_type)
    return {
        "$schema": "https://json-schema.org/draft/2020-12/schema",
        "$id": f"urn:skybridge:v{PROTOCOL_VERSION}:{message_type.__name__}",
        **schema,
    }


def check_name(kind: str, name: str) -> str:
    """A key chunk (sim, bridge or prefix part): letters, digits, ``_ . -``; no wildcards."""
    if not isinstance(name, str) or not _CHUNK.match(name):
        raise ValueError(f"{kind} {name!r} must be 1-64 characters of A-Z a-z 0-9 _ . -")
    return name


def check_prefix(prefix: str) -> str:
    """A key prefix: one or more chunks (see :func:`check_name`) joined by ``/``."""
    for part in prefix.split("/"):
        check_name("prefix part", part)
    return prefix


@dataclass(frozen=True)
class Keys:
    """The key expressions of one bridge (or, with ``bridge="*"``, of every bridge of a sim)."""

    sim: str
    bridge: str = "*"
    prefix: str = DEFAULT_PREFIX

    def __post_init__(self) -> None:
        check_name("sim", self.sim)
        if self.sim in RESERVED_SIM_NAMES:
            raise ValueError(f"{self.sim!r} names the {self.sim}s' keys, not a sim")
        if self.bridge != "*":
            check_name("bridge", self.bridge)
        check_prefix(self.prefix)

    @property
    def base(self) -> str:
        """The bridge's own key: its liveliness token; everything else sits under it."""
        return f"{self.prefix}/{self.sim}/{self.bridge}"

    def verb(self, verb: str) -> str:
        """A batch query key (``step``, ``reset``, ... ``info``), ``diagnostics`` or ``state``."""
        return f"{self.base}/{verb}"

    def instance(self, index: int) -> str:
        """Instance ``index``'s liveliness token; its keys sit under it."""
        return f"{self.base}/{index}"

    def instance_verb(self, index: int, verb: str) -> str:
        """One instance's query key, or its ``event`` / ``ctrl`` key."""
        return f"{self.base}/{index}/{verb}"


@dataclass(frozen=True)
class AgentKeys:
    """The key expressions of one agent (trainer or autopilot), or with ``agent="*"`` of all."""

    agent: str = "*"
    prefix: str = DEFAULT_PREFIX

    def __post_init__(self) -> None:
        if self.agent != "*":
            check_name("agent", self.agent)
        check_prefix(self.prefix)

    @property
    def base(self) -> str:
        """The agent's liveliness token; its keys sit under it."""
        return f"{self.prefix}/agent/{self.agent}"

    @property
    def target(self) -> str:
        return f"{self.base}/target"

    @property
    def status(self) -> str:
        return f"{self.base}/status"

    @property
    def navigate(self) -> str:
        return f"{self.base}/navigate"

    @property
    def metrics(self) -> str:
        return f"{self.base}/metrics"


@dataclass(frozen=True)
class ServiceKeys:
    """The liveliness token of one service: ``kind`` is one of :data:`SERVICE_KINDS`."""

    kind: str
    name: str
    prefix: str = DEFAULT_PREFIX

    def __post_init__(self) -> None:
        if self.kind not in SERVICE_KINDS:
            raise ValueError(
                f"service kind must be one of {list(SERVICE_KINDS)}, got {self.kind!r}"
            )
        check_name("service name", self.name)
        check_prefix(self.prefix)

    @property
    def token(self) -> str:
        return f"{self.prefix}/service/{self.kind}/{self.name}"
