"""What a recording's channels are: the bus key of each raw channel, its message type from the
one protocol definition, and the metadata that tells raw channels from derived ones. The
recorder (:mod:`recordings.recorder`) and the live Foxglove server (:mod:`recordings.live`)
announce the same channels from :func:`bus_channel` and :func:`derived_channel`."""

from __future__ import annotations

import functools
import json
from dataclasses import dataclass
from typing import Any

import msgspec

from bridge.protocol import (
    AgentNavigate,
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
from recordings import foxglove

# A bus key's message type, by its last chunk (see the key layout in bridge/protocol.py).
TYPES_BY_LEAF: dict[str, type[Message]] = {
    "state": States,
    "event": Event,
    "diagnostics": Diagnostics,
    "ctrl": Control,
    "metrics": TrainingMetrics,
    "status": AgentStatus,
    "target": AgentTarget,
    "navigate": AgentNavigate,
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


@functools.cache
def protocol_schema(message: type[Message]) -> bytes:
    """The JSON Schema of a protocol message, as :func:`bridge.protocol.json_schema` gives it."""
    return schema_bytes(json_schema(message))


@functools.cache
def foxglove_schema(message: type[msgspec.Struct]) -> bytes:
    """The JSON Schema of one of Foxglove's well-known types (:func:`foxglove.schema_of`)."""
    return schema_bytes(foxglove.schema_of(message))


@dataclass(frozen=True)
class ChannelInfo:
    """One channel as a recording or a live connection announces it."""

    topic: str
    message_encoding: str
    schema_name: str  # "" for a schemaless channel
    schema: bytes  # its JSON Schema (SCHEMA_ENCODING), b"" for a schemaless channel
    metadata: dict[str, str]
    type: type[Message] | None = None  # the protocol message of a raw channel


def bus_channel(key: str, first_payload: bytes) -> ChannelInfo:
    """The raw channel of a bus key. A key outside the layout is schemaless: ``json`` if its
    first payload parses as JSON, else binary, and flagged ``"schema": "unknown"``."""
    mtype = message_type(key)
    metadata = {SOURCE: BUS, "key": key}
    if mtype is None:
        try:
            msgspec.json.decode(first_payload)
            encoding = MESSAGE_ENCODING
        except (msgspec.DecodeError, RecursionError):
            encoding = "application/octet-stream"
        metadata["schema"] = "unknown"
        return ChannelInfo(key, encoding, "", b"", metadata)
    metadata["schema"] = mtype.__name__
    return ChannelInfo(
        key, MESSAGE_ENCODING, schema_name(mtype), protocol_schema(mtype), metadata, mtype
    )


def derived_channel(item: foxglove.Derived) -> ChannelInfo:
    """The channel of a derived Foxglove message's topic."""
    return ChannelInfo(
        item.topic,
        MESSAGE_ENCODING,
        foxglove.schema_name(item.type),
        foxglove_schema(item.type),
        {SOURCE: DERIVED},
    )
