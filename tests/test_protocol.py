import json

import jsonschema
import pytest

from bridge.protocol import (
    MESSAGES,
    PROTOCOL_VERSION,
    AgentsStepRequest,
    Control,
    Keys,
    ProtocolError,
    ResetRequest,
    StepRequest,
    decode,
    encode,
    json_schema,
)


@pytest.mark.parametrize("message_type", MESSAGES, ids=lambda t: t.__name__)
def test_every_message_has_a_valid_versioned_json_schema(message_type):
    schema = json_schema(message_type)
    jsonschema.Draft202012Validator.check_schema(schema)
    assert schema["$id"] == f"urn:skybridge:v{PROTOCOL_VERSION}:{message_type.__name__}"


@pytest.mark.parametrize(
    "message",
    [
        StepRequest(actions=[[0.1, -0.2, 0.0, 1.0]], instances=[3], autoreset=True),
        ResetRequest(seeds=[1, None], options={"target": {"altitude_ft": 5000.0}}),
        Control(action=[0.0, 0.0, 0.0, 0.5]),
        AgentsStepRequest(actions=[{"agent_1": [0.0, 1.0, 0.0, 0.0, 0.0]}], autoreset=True),
    ],
)
def test_encoded_messages_satisfy_their_json_schema_and_round_trip(message):
    payload = encode(message)
    jsonschema.validate(json.loads(payload), json_schema(type(message)))
    assert decode(payload, type(message)) == message


@pytest.mark.parametrize(
    ("payload", "code"),
    [
        (b"\xff\xfe", "malformed"),
        (b'{"actions": [[1e999, 0, 0, 0]]}', "invalid"),
        (b'{"actions": [[NaN, 0, 0, 0]]}', "malformed"),
        (b'{"actions": [[0, 0, 0, 0]], "speed": 2}', "invalid"),
        (b'{"actions": "fast"}', "invalid"),
        (b"[" * 10 + b"]" * 10, "invalid"),
        (b" " * (1 << 20) + b"{}", "too_large"),
    ],
)
def test_decode_rejects_bad_payloads_with_a_code(payload, code):
    with pytest.raises(ProtocolError) as raised:
        decode(payload, StepRequest)
    assert raised.value.code == code


def test_keys_follow_the_documented_layout_and_refuse_wildcards():
    keys = Keys("c172", "lab-1")
    assert keys.base == "skybridge/c172/lab-1"
    assert keys.verb("step") == "skybridge/c172/lab-1/step"
    assert keys.verb("state") == "skybridge/c172/lab-1/state"
    assert keys.instance_verb(3, "event") == "skybridge/c172/lab-1/3/event"
    assert Keys("c172").base == "skybridge/c172/*"
    for bad in ("a/b", "**", "x?y", "@admin", ""):
        with pytest.raises(ValueError, match="must be"):
            Keys("c172", bad)


@pytest.mark.parametrize(
    "payload",
    [
        b'{"actions": [{"agent_1": [1e999, 0, 0, 0, 0]}]}',
        b'{"actions": [{"agent/1": [0, 0, 0, 0, 0]}]}',
        b'{"actions": [[0, 1, 0, 0, 0]]}',
    ],
)
def test_multi_agent_steps_reject_non_finite_actions_and_bad_agent_names(payload):
    with pytest.raises(ProtocolError, match="invalid"):
        decode(payload, AgentsStepRequest)
