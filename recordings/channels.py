"""What a recording's channels are: the bus key of each raw channel, its message type from the
one protocol definition, and the metadata that tells raw channels from derived ones."""

from __future__ import annotations

import json
from typing import Any

from bridge.protocol import (
    AgentStatus,
    AgentTarget,
    Control,
    Diagnostics,
    Event,
    Message,
    States,
    TrainingMetrics,
    json_schema,
)

# A bus key's message type, by its last chunk (see the key layout in bridge/protocol.py).
TYPES_BY_LEAF: dict[str, type[Message]] = {
    "state": States,
    "event": Event,
    "diagnostics": Diagnostics,
    "ctrl": Control,
    "metrics": TrainingMetrics,
    "status": AgentStatus,
    "target": AgentTarget,
}
SCHEMA_ENCODING = "jsonschema"
MESSAGE_ENCODING = "json"
# Channel metadata: "source" is "bus" for a raw channel (its topic is the Zenoh key, replay
# republishes it) or "derived" for a Foxglove channel computed from raw ones.
SOURCE = "source"
BUS, DERIVED = "bus", "derived"
SCHEMA_PREFIX = "skybridge."


def message_type(key: str) -> type[Message] | None:
    """The protocol message a key carries, or ``None`` for a key outside the layout."""
    return TYPES_BY_LEAF.get(key.rsplit("/", 1)[-1])


def schema_name(message: type[Message]) -> str:
    return f"{SCHEMA_PREFIX}{message.__name__}"


def schema_bytes(schema: dict[str, Any]) -> bytes:
    return json.dumps(schema, separators=(",", ":")).encode()


def protocol_schema(message: type[Message]) -> bytes:
    """The JSON Schema of a protocol message, as :func:`bridge.protocol.json_schema` gives it."""
    return schema_bytes(json_schema(message))
