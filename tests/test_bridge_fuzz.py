"""Property tests: random bytes and random JSON to every queryable and to the ctrl key.

The bridge must answer every query (an error for anything invalid), keep serving, and leave
its sims exactly as they were.
"""

from __future__ import annotations

import json
import math

import pytest
from hypothesis import HealthCheck, assume, given, settings
from hypothesis import strategies as st

from bridge.protocol import (
    ERROR_CODES,
    REQUESTS,
    ErrorReply,
    Keys,
    ProtocolError,
    ResetRequest,
    decode,
    encode,
)
from bridge.server import Bridge
from bridge.session import open_session
from bridge.sims import SIMS
from tests.bus import wait_until

KEYS = Keys("c172", "fuzz")
QUERY_KEYS = [
    *(KEYS.verb(verb) for verb in (*REQUESTS, "info")),
    *(KEYS.instance_verb(i, verb) for i in (0, 1) for verb in REQUESTS),
    KEYS.instance_verb(2, "step"),
    KEYS.instance_verb(0, "state"),
    KEYS.verb("nonsense"),
    f"{KEYS.base}/0/1/step",
]
json_values = st.recursive(
    st.none() | st.booleans() | st.integers() | st.floats(allow_nan=False) | st.text(max_size=8),
    lambda children: (
        st.lists(children, max_size=5) | st.dictionaries(st.text(max_size=8), children, max_size=5)
    ),
    max_leaves=20,
)
request_like = st.fixed_dictionaries(
    {},
    optional={
        "actions": json_values,
        "instances": json_values,
        "seeds": json_values,
        "options": json_values,
        "paused": json_values,
        "fields": json_values,
        "altitude_ft": json_values,
        "autoreset": json_values,
    },
)
payloads = st.one_of(
    st.binary(max_size=200),
    json_values.map(lambda v: json.dumps(v).encode()),
    request_like.map(lambda v: json.dumps(v).encode()),
)


@pytest.fixture(scope="module")
def fuzzed(router_endpoint):
    bridge_session = open_session(connect=[router_endpoint])
    bridge = Bridge(bridge_session, SIMS["c172"], "hold", 2, "fuzz", "skybridge")
    bridge.start()
    bridge.handle(KEYS.verb("reset"), encode(ResetRequest(seeds=[1, 2])))
    client = open_session(connect=[router_endpoint])
    assert wait_until(lambda: bool(list(client.get(KEYS.verb("info")))))
    probe = client.declare_publisher(KEYS.instance_verb(0, "ctrl"))
    assert wait_until(lambda: probe.matching_status.matching)  # the ctrl subscription has arrived
    probe.undeclare()
    yield bridge, client
    bridge.close()
    bridge_session.close()
    client.close()


def snapshot(bridge: Bridge):
    return [env.telemetry() for env in bridge.envs], list(bridge._needs_reset), list(bridge._paused)


def is_valid_request(key: str, payload: bytes) -> bool:
    verb = key.rsplit("/", 1)[-1]
    if verb not in REQUESTS:
        return False
    try:
        decode(payload, REQUESTS[verb])
    except ProtocolError:
        return False
    return True


@settings(
    max_examples=150, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture]
)
@given(key=st.sampled_from(QUERY_KEYS), payload=payloads)
def test_random_queries_get_an_answer_and_change_nothing(fuzzed, key, payload):
    bridge, client = fuzzed
    assume(not is_valid_request(key, payload) or key.endswith(("/get", "/info")))
    before = snapshot(bridge)
    replies = list(client.get(key, payload=payload, timeout=5.0))
    assert len(replies) == 1, key
    reply = replies[0]
    if reply.ok is None:
        error = decode(reply.err.payload.to_bytes(), ErrorReply)
        assert error.code in ERROR_CODES
        assert error.code != "internal", error.message
    else:
        assert key.endswith(("/get", "/info"))
    assert snapshot(bridge) == before
    assert next(iter(client.get(KEYS.verb("info"), timeout=5.0))).ok is not None  # still serving


@settings(
    max_examples=100, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture]
)
@given(payload=payloads, index=st.sampled_from(["0", "1", "5", "x"]))
def test_random_ctrl_puts_are_dropped_unless_valid(fuzzed, payload, index):
    bridge, client = fuzzed
    before = snapshot(bridge)
    counts = bridge.diagnostics()
    client.put(f"{KEYS.base}/{index}/ctrl", payload)
    assert wait_until(
        lambda: (
            bridge.diagnostics().accepted_ctrl + bridge.diagnostics().dropped_ctrl
            == counts.accepted_ctrl + counts.dropped_ctrl + 1
        ),
        timeout=5.0,
    )
    for control in bridge._controls:  # only valid actions are ever kept
        assert len(control) == 4
        assert all(math.isfinite(v) for v in control)
    assert snapshot(bridge) == before  # lockstep: a control put never moves the aircraft
