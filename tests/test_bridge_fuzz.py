"""Fuzzing every way into a bridge: >= 10 000 malformed inputs per endpoint, seeded.

The endpoints: every query key of a bridge (each batch verb, each instance verb, and keys it
does not have), each instance's ``ctrl`` key, the XPC adapter's UDP port and the MAVLink
adapter's UDP port. The inputs (:class:`Inputs`, one ``numpy`` generator per endpoint from
:data:`SEED`) mix random bytes, valid messages truncated or with bytes flipped, wrong types,
NaN / Inf and overflowing literals, huge values, unknown fields, wrong row counts and indices
out of range. Every one must be refused (an error reply, a dropped control, a datagram counted
as malformed or rejected), none may crash anything (each endpoint serves a valid request
afterwards) or change the bridge's state (a valid ``get`` of every field of every instance,
before and after). The count and the seed of each endpoint are printed (``pytest -s``) and are
in every assertion's message. Queries are pipelined (:data:`WINDOW` in flight) to keep this fast.
"""

from __future__ import annotations

import contextlib
import json
import socket
import struct
import time
import zlib
from collections.abc import Iterator

import numpy as np
import pytest
import zenoh

from bridge.mavlink import mavutil
from bridge.protocol import (
    BRIDGE_VERBS,
    ERROR_CODES,
    REQUESTS,
    Control,
    ErrorReply,
    GetReply,
    GetRequest,
    Keys,
    ProtocolError,
    ResetRequest,
    decode,
    encode,
)
from bridge.server import Bridge
from bridge.session import open_session
from bridge.sims import SIMS
from bridge.xpc import MAX_AIRCRAFT, XpcServer
from tests.bus import serving_mavlink, serving_xpc, wait_until

SEED = 20261214
PER_ENDPOINT = 10_000
WINDOW = 1000  # queries in flight at once
UDP_WINDOW = 100  # datagrams in flight at once (a socket buffers a few hundred)
KEYS = Keys("c172", "fuzz")
COUNT = 2

# A valid request of each verb, for one instance: the fuzzer's seeds for mutation.
VALID = {
    "step": {"actions": [[0.0, 0.0, 0.0, 0.5]]},
    "reset": {"seeds": [1]},
    "pause": {"paused": True},
    "get": {"fields": ["altitude_ft"]},
    "set": {"altitude_ft": 5000.0},
    "target": {"heading_deg": 90.0},
    "step_agents": {"actions": [{"a0": [0.0]}]},
    "info": {},
    "agents": {},
    "ctrl": {"action": [0.0, 0.0, 0.0, 0.5]},
}
FIELDS = ("actions", "instances", "seeds", "options", "paused", "fields", "autoreset", "action",
          "altitude_ft", "heading_deg", "latitude_deg", "airspeed_kcas")  # fmt: skip
ODD_LITERALS = (b"NaN", b"Infinity", b"-Infinity", b"1e999", b"-1e400", b"1" * 400, b"nan",
                b"null", b"true", b'"x"', b"[]", b"{}", b"-0", b"0x10", b"01")  # fmt: skip


class Inputs:
    """Seeded malformed inputs for one endpoint: JSON-ish payloads for a bus verb."""

    def __init__(self, verb: str, seed: int) -> None:
        self.verb, self.rng = verb, np.random.default_rng(seed)
        self.valid = json.dumps(VALID[verb]).encode()

    def value(self, depth: int = 0) -> object:
        """A random JSON value: wrong types, huge and odd numbers, nesting."""
        rng = self.rng
        kind = rng.integers(10 if depth < 3 else 6)
        if kind == 0:
            return None
        if kind == 1:
            return bool(rng.integers(2))
        if kind == 2:
            return int(rng.choice([-1, 0, 1, 2, 3, 1 << 16, 1 << 63, -(1 << 70), 10**30]))
        if kind == 3:
            return float(rng.choice([-1e300, -1e16, -0.5, 0.0, 0.5, 1.5, 1e16, 1e308]))
        if kind in (4, 5):
            return "".join(rng.choice(list("ab_./*?$#\u00e9\0 ")) for _ in range(rng.integers(9)))
        if kind in (6, 7):
            return [self.value(depth + 1) for _ in range(rng.integers(5))]
        keys = [
            str(rng.choice(FIELDS)) if rng.integers(2) else f"k{rng.integers(99)}"
            for _ in range(rng.integers(4))
        ]
        return {key: self.value(depth + 1) for key in keys}

    def candidate(self) -> tuple[bytes, bool]:
        """A payload, and whether it is built to pass the schema yet be refused by the bridge."""
        rng = self.rng
        kind = rng.integers(9)
        if kind == 0:  # random bytes
            return rng.bytes(int(rng.integers(1, 200))), False
        if kind == 1:  # a valid message truncated
            return self.valid[: int(rng.integers(1, len(self.valid)))], False
        if kind == 2:  # a valid message with bytes flipped or inserted
            data = bytearray(self.valid)
            for _ in range(rng.integers(1, 4)):
                at = int(rng.integers(len(data)))
                if rng.integers(2):
                    data[at] = int(rng.integers(256))
                else:
                    data[at:at] = rng.bytes(int(rng.integers(1, 4)))
            return bytes(data), False
        if kind == 3:  # a valid message with one field's value replaced by an odd literal
            field = rng.choice(list(VALID[self.verb]) or ["x"])
            literal = ODD_LITERALS[rng.integers(len(ODD_LITERALS))]
            return b'{"%s": %s}' % (field.encode(), literal), False
        if kind == 4:  # a valid message with an unknown field
            message = {**VALID[self.verb], f"unknown{rng.integers(99)}": self.value()}
            return json.dumps(message).encode(), False
        if kind == 5:  # random JSON: wrong types, unknown keys
            return json.dumps(self.value()).encode(), False
        if kind == 6:  # known fields with random values
            message = {str(rng.choice(FIELDS)): self.value() for _ in range(rng.integers(1, 4))}
            return json.dumps(message).encode(), False
        if kind == 7 and rng.integers(400) == 0:  # over the size cap (rarely: 1 MiB each)
            return b'{"fields": ["' + b"x" * (1 << 20) + b'"]}', False
        return self.refused(), True

    def refused(self) -> bytes:
        """Schema-valid yet wrong for this bridge: shapes, indices, values the sim refuses."""
        rng, verb = self.rng, self.verb
        many = int(rng.integers(3, 6))
        out_of_range = [int(rng.choice([COUNT, COUNT + 1, 99, (1 << 16) - 1]))]
        choices: dict[str, list[dict]] = {
            "step": [{"actions": [[0.0] * int(rng.integers(6)) for _ in range(many)]},
                     {"actions": [[0.0] * 3], "instances": [0]},
                     {"actions": [[0.0, 0.0, 0.0, 1e16]], "instances": [0]},
                     {"actions": [[0.0] * 4], "instances": out_of_range},
                     {"actions": [[0.0] * 4] * 2, "instances": [0, 0]}],
            "reset": [{"seeds": [1] * many}, {"instances": out_of_range},
                      {"instances": [1, 1]}, {"options": {f"nonsense{many}": 1}}],
            "pause": [{"paused": True, "instances": out_of_range},
                      {"paused": False, "instances": [0, 0]}],
            "get": [{"fields": ["altitude_ft", f"no_such_field_{many}"]},
                    {"instances": out_of_range}],
            "set": [{}, {"instances": [0]}, {"altitude_ft": 3000.0, "instances": out_of_range}],
            "target": [{}, {"heading_deg": 10.0, "instances": out_of_range}],
            "step_agents": [{"actions": [{"a0": [0.0]}] * many}],
            "ctrl": [{"action": [0.0] * int(rng.choice([0, 1, 3, 5, 40]))},
                     {"action": [0.0, 0.0, 0.0, float(rng.choice([-1e16, 1e300]))]}],
        }  # fmt: skip
        options = choices.get(verb, [{}])
        return json.dumps(options[int(rng.integers(len(options)))]).encode()


def schema_valid(verb: str, payload: bytes) -> bool:
    """Whether ``payload`` passes ``verb``'s schema (a ctrl put: and has a C172 action's 4
    values; the sim clips finite values to their bounds, as a Gymnasium Box env does)."""
    if verb not in REQUESTS and verb != "ctrl":
        return False  # info and agents take no payload at all
    try:
        message = decode(payload, Control if verb == "ctrl" else REQUESTS[verb])
    except ProtocolError:
        return False
    return verb != "ctrl" or len(message.action) == 4


def malformed(verb: str, seed: int, count: int) -> Iterator[bytes]:
    """``count`` payloads for ``verb``, every one invalid: off the schema, or built to be
    refused by the bridge (:meth:`Inputs.refused`)."""
    inputs = Inputs(verb, seed)
    made = 0
    while made < count:
        payload, refused_by_design = inputs.candidate()
        if refused_by_design or not schema_valid(verb, payload):
            made += 1
            yield payload


# -- the bridge -----------------------------------------------------------------------------


@pytest.fixture(scope="module")
def fuzzed(router_endpoint):
    with contextlib.ExitStack() as stack:
        bridge_session = open_session(connect=[router_endpoint])
        stack.callback(bridge_session.close)
        bridge = Bridge(bridge_session, SIMS["c172"], "hold", COUNT, "fuzz", "skybridge")
        bridge.start()
        stack.callback(bridge.close)
        bridge.handle(KEYS.verb("reset"), encode(ResetRequest(seeds=[1, 2])))
        client = open_session(connect=[router_endpoint])
        stack.callback(client.close)
        assert wait_until(lambda: bool(list(client.get(KEYS.verb("info")))), timeout=30)
        yield bridge, client


def state_of(client) -> list[dict]:
    """Every telemetry field of every instance, through a valid ``get`` on the bus."""
    (reply,) = list(client.get(KEYS.verb("get"), payload=encode(GetRequest()), timeout=10.0))
    assert reply.ok is not None
    return decode(reply.ok.payload.to_bytes(), GetReply).values


def bridge_state(bridge: Bridge, client) -> tuple:
    """What a malformed input must not change: the telemetry, and each instance's flags,
    episode and step counts and held control."""
    return (
        state_of(client),
        list(bridge._needs_reset),
        list(bridge._paused),
        list(bridge._episodes),
        list(bridge._steps),
        [list(control) for control in bridge._controls],
    )


# (key, the verb whose inputs it gets): every batch verb, every instance verb (instance 0's;
# all instances' keys are served by the same code), and keys the bridge does not serve.
QUERY_ENDPOINTS = [
    *((KEYS.verb(verb), verb) for verb in BRIDGE_VERBS),
    *((KEYS.instance_verb(0, verb), verb) for verb in REQUESTS),
    (KEYS.verb("nonsense"), "step"),
    (KEYS.instance_verb(COUNT, "step"), "step"),
    (f"{KEYS.base}/0/1/step", "step"),
    (KEYS.verb("state"), "get"),
]


def endpoint_seed(name: str) -> int:
    """Each endpoint's own seed, derived from :data:`SEED` and its name."""
    return SEED + zlib.crc32(name.encode())


@pytest.mark.parametrize(("key", "verb"), QUERY_ENDPOINTS, ids=[k for k, _ in QUERY_ENDPOINTS])
def test_malformed_queries_are_refused_and_change_nothing(fuzzed, key, verb):
    bridge, client = fuzzed
    seed = endpoint_seed(key)
    label = f"{PER_ENDPOINT} malformed queries on {key}, seed {seed}"
    before, counts = bridge_state(bridge, client), bridge.diagnostics()
    querier = client.declare_querier(key, timeout=10.0)
    codes: dict[str, int] = {}
    try:
        pending: list = []

        def collect(handler) -> None:
            replies = list(handler)
            assert len(replies) == 1, label
            assert replies[0].ok is None, f"{label}: accepted"
            error = decode(replies[0].err.payload.to_bytes(), ErrorReply)
            assert error.code in ERROR_CODES, (label, error)
            assert error.code != "internal", (label, error)
            codes[error.code] = codes.get(error.code, 0) + 1

        for payload in malformed(verb, seed, PER_ENDPOINT):
            pending.append(querier.get(payload=payload))
            if len(pending) >= WINDOW:
                collect(pending.pop(0))
        for handler in pending:
            collect(handler)
    finally:
        querier.undeclare()
    print(f"\n{label}: refused {codes}")
    after = bridge.diagnostics()
    assert after.rejected_queries - counts.rejected_queries == PER_ENDPOINT, label
    assert bridge_state(bridge, client) == before, label  # the get itself serves: still alive


def test_malformed_ctrl_puts_are_dropped_and_change_nothing(fuzzed):
    bridge, client = fuzzed
    for index in range(COUNT + 1):  # and one for an instance the bridge does not have
        key = KEYS.instance_verb(index, "ctrl")
        seed = endpoint_seed(key)
        label = f"{PER_ENDPOINT} malformed ctrl puts on {key}, seed {seed}"
        before, counts = bridge_state(bridge, client), bridge.diagnostics()
        # BLOCK, not zenoh's default DROP: under a burst the session's own queue may otherwise drop
        # a put before it leaves, and the count below is exact.
        publisher = client.declare_publisher(key, congestion_control=zenoh.CongestionControl.BLOCK)
        try:
            assert wait_until(lambda p=publisher: p.matching_status.matching), label
            for payload in malformed("ctrl", seed, PER_ENDPOINT):
                publisher.put(payload)
        finally:
            publisher.undeclare()
        assert wait_until(
            lambda c=counts: bridge.diagnostics().dropped_ctrl - c.dropped_ctrl >= PER_ENDPOINT,
            timeout=60,
        ), f"{label}: {bridge.diagnostics()}"
        after = bridge.diagnostics()
        print(f"\n{label}: dropped {after.dropped_ctrl - counts.dropped_ctrl}")
        assert after.dropped_ctrl - counts.dropped_ctrl == PER_ENDPOINT, label
        assert after.accepted_ctrl == counts.accepted_ctrl, label
        assert bridge_state(bridge, client) == before, label
    for action in ([0.0, 0.0, 0.0, 0.25], list(SIMS["c172"].neutral_action)):
        client.put(KEYS.instance_verb(0, "ctrl"), encode(Control(action=action)))
        assert wait_until(lambda a=action: bridge._controls[0] == a)  # still listening


# What an attacker tried that the seeded shapes above never made (issue 22, point 6): each was
# answered as an ``internal`` error, or raised inside the ctrl subscriber's callback.
DEEP = b'{"a":' * 3000 + b"1" + b"}" * 3000
ODD_CHUNKS = ("\u00b2", "9" * 5000, "0x1", "1" * 6)  # isdigit() is true for the superscript
ATTACK_PAYLOADS = {
    "reset": [
        b'{"seeds": [1], "options": {"target": {"altitude_ft": 1' + b"0" * 400 + b"}}}",
        b'{"seeds": [1], "options": ' + DEEP + b"}",
        b'{"seeds": [1], "options": {"target": ' + b"[" * 1500 + b"]" * 1500 + b"}}",
    ],
    "step": [b'{"actions": ' + b"[" * 1500 + b"]" * 1500 + b"}", DEEP],
}


def test_attackers_inputs_are_refused_as_bad_input_not_internal(fuzzed):
    bridge, client = fuzzed
    before, counts = bridge_state(bridge, client), bridge.diagnostics()
    sent = 0
    for chunk in ODD_CHUNKS:
        for payload in (encode(ResetRequest(seeds=[1])), DEEP):
            (reply,) = list(client.get(f"{KEYS.base}/{chunk}/reset", payload=payload, timeout=10))
            assert decode(reply.err.payload.to_bytes(), ErrorReply).code == "unknown_key", chunk
            sent += 1
    for verb, payloads in ATTACK_PAYLOADS.items():
        for payload in payloads:
            for key in (KEYS.verb(verb), KEYS.instance_verb(0, verb)):
                (reply,) = list(client.get(key, payload=payload, timeout=10))
                error = decode(reply.err.payload.to_bytes(), ErrorReply)
                assert error.code in ("invalid", "malformed"), (key, payload[:60], error)
                sent += 1
    assert bridge.diagnostics().rejected_queries - counts.rejected_queries == sent
    assert bridge_state(bridge, client) == before

    ctrl = [
        (f"{KEYS.base}/{chunk}/ctrl", encode(Control(action=[0.0] * 4))) for chunk in ODD_CHUNKS
    ]
    ctrl += [(KEYS.instance_verb(0, "ctrl"), payload) for payload in (DEEP, b"[" * 1500)]
    for key, payload in ctrl:
        client.put(key, payload)
    assert wait_until(
        lambda: bridge.diagnostics().dropped_ctrl - counts.dropped_ctrl == len(ctrl), timeout=10
    ), bridge.diagnostics()
    assert bridge.diagnostics().last_error.startswith("ctrl ")
    assert bridge_state(bridge, client) == before


# -- the adapters ---------------------------------------------------------------------------

HEADERS = (b"CONN", b"SIMU", b"CTRL", b"GETC", b"POSI", b"GETP", b"DREF", b"GETD", b"TEXT")
RIGHT_LENGTHS = {b"CONN": {7}, b"SIMU": {6}, b"GETC": {6}, b"GETP": {6}, b"CTRL": {26, 27, 31},
                 b"POSI": {34, 46}}  # fmt: skip
UNSUPPORTED = {b"DATA", b"VIEW", b"WYPT", b"COMM", b"GETT", b"POST", b"DSEL", b"USEL", b"DCOC",
               b"UCOC", b"MOUS", b"CHAR", b"MENU", b"SOUN", b"FAIL", b"RECO", b"PAPT", b"VEHN",
               b"VEH1", b"VEHA", b"GSET", b"OBJN", b"OBJL", b"ISET", b"BOAT"}  # fmt: skip


def xpc_datagrams(seed: int, count: int) -> Iterator[tuple[bytes, str]]:
    """Malformed XPC datagrams, each with the counter it must land in."""
    rng = np.random.default_rng(seed)
    nan, inf = float("nan"), float("inf")
    made = 0
    while made < count:
        kind = rng.integers(8)
        header = HEADERS[rng.integers(len(HEADERS))]
        if kind == 0:  # shorter than a header
            datagram, counter = rng.bytes(int(rng.integers(0, 5))), "malformed"
        elif kind == 1:  # an unknown header
            datagram = rng.bytes(4) + rng.bytes(int(rng.integers(1, 60)))
            if datagram[:4] in HEADERS or datagram[:4] in UNSUPPORTED:
                continue
            counter = "malformed"
        elif kind == 2:  # a fixed-size message of the wrong size
            if header not in RIGHT_LENGTHS:
                continue
            size = int(rng.integers(5, 60))
            if size in RIGHT_LENGTHS[header]:
                continue
            datagram, counter = header + b"\0" + rng.bytes(size - 5), "malformed"
        elif kind == 3:  # CTRL with a non-finite control
            values = [0.0, 0.0, 0.0, 0.5]
            values[int(rng.integers(4))] = float(rng.choice([nan, inf, -inf]))
            datagram = struct.pack("<4sxffffbf", b"CTRL", *values, -1, -998.0)
            counter = "malformed"
        elif kind == 4:  # POSI with a non-finite position
            values = [39.0, -105.0, 2000.0, 0.0, 0.0, 90.0]
            values[int(rng.integers(6))] = float(rng.choice([nan, inf, -inf]))
            datagram = struct.pack("<4sxBdddffff", b"POSI", 0, *values, -1.0)
            counter = "malformed"
        elif kind == 5:  # DREF / GETD / TEXT whose inner lengths lie
            body = rng.bytes(int(rng.integers(0, 40)))
            header = (b"DREF", b"GETD", b"TEXT")[rng.integers(3)]
            if header == b"TEXT":
                datagram = struct.pack("<4sxiiB", b"TEXT", -1, -1, len(body) + 1) + body
            elif header == b"GETD":
                datagram = struct.pack("<4sxBB", b"GETD", 2, 200) + body[:10]
            else:
                datagram = struct.pack("<4sxB", b"DREF", 60) + body[:30]
            counter = "malformed"
        elif kind == 6:  # SIMU with a value it has no meaning for, CONN to port 0
            if rng.integers(2):
                datagram = struct.pack("<4sxB", b"SIMU", int(rng.integers(3, 100)))
            else:
                datagram = struct.pack("<4sxH", b"CONN", 0)
            counter = "malformed"
        else:  # well-formed, for an aircraft number past the plugin's slots (0-19)
            ac = int(rng.integers(MAX_AIRCRAFT, 256))
            datagram = struct.pack("<4sxB", (b"GETC", b"GETP")[rng.integers(2)], ac)
            counter = "rejected"
        made += 1
        yield datagram, counter


def test_malformed_xpc_datagrams_are_counted_and_change_nothing(fuzzed, router_endpoint):
    bridge, client = fuzzed
    seed = endpoint_seed("xpc")
    with contextlib.ExitStack() as stack:
        session = open_session(connect=[router_endpoint])
        stack.callback(session.close)
        server, serving = stack.enter_context(serving_xpc(session, "fuzz"))
        label = f"{PER_ENDPOINT} malformed datagrams on XPC udp {server.address}, seed {seed}"
        before, counts = bridge_state(bridge, client), dict(server.counts)
        expected = {"malformed": 0, "rejected": 0}
        sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        stack.callback(sock.close)
        sock.settimeout(5.0)
        for sent, (datagram, counter) in enumerate(xpc_datagrams(seed, PER_ENDPOINT), 1):
            sock.sendto(datagram, server.address)
            expected[counter] += 1
            if sent % UDP_WINDOW == 0:  # keep within the socket's receive buffer
                assert wait_until(lambda n=sent: counted(server, counts) >= n, timeout=30), label
        assert wait_until(lambda: counted(server, counts) >= PER_ENDPOINT, timeout=60), label
        got = {key: server.counts[key] - counts[key] for key in server.counts}
        print(f"\n{label}: {got}")
        assert got == {**dict.fromkeys(server.counts, 0), **expected}, label
        assert serving.is_alive(), label
        sock.sendto(struct.pack("<4sxB", b"GETP", 0), server.address)
        reply = sock.recvfrom(64)[0]
        assert reply[:4] == b"POSI", label  # still serving
        assert len(reply) == 34, label
        assert bridge_state(bridge, client) == before, label


def counted(server: XpcServer, counts: dict[str, int]) -> int:
    return sum(
        server.counts[k] - counts[k]
        for k in ("handled", "malformed", "rejected", "unsupported", "errors")
    )


def mavlink_datagrams(seed: int, count: int, frames: list[bytes]) -> Iterator[bytes]:
    """Malformed MAVLink datagrams: random bytes, and real frames truncated, with a byte
    changed under the checksum, with a wrong length or bad flags."""
    rng = np.random.default_rng(seed)
    for _ in range(count):
        frame = bytearray(frames[rng.integers(len(frames))])
        kind = rng.integers(5)
        if kind == 0:
            yield rng.bytes(int(rng.integers(1, 300)))
        elif kind == 1:
            yield bytes(frame[: int(rng.integers(1, len(frame)))])
        elif kind == 2:  # a payload or header byte changed: the checksum no longer matches
            at = int(rng.integers(1, len(frame) - 2))
            frame[at] ^= int(rng.integers(1, 256))
            yield bytes(frame)
        elif kind == 3:  # the length byte lies
            frame[1] = (frame[1] + int(rng.integers(1, 255))) % 256
            yield bytes(frame)
        else:  # unknown incompatibility flags
            frame[2] = int(rng.integers(2, 256)) & ~1 or 2
            yield bytes(frame)


def test_malformed_mavlink_datagrams_are_counted_and_change_nothing(fuzzed, router_endpoint):
    bridge, client = fuzzed
    seed = endpoint_seed("mavlink")
    with contextlib.ExitStack() as stack:
        gcs_sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        stack.callback(gcs_sock.close)
        gcs_sock.bind(("127.0.0.1", 0))
        gcs_sock.settimeout(5.0)
        session = open_session(connect=[router_endpoint])
        stack.callback(session.close)
        out = f"udpout:127.0.0.1:{gcs_sock.getsockname()[1]}"
        adapter = stack.enter_context(serving_mavlink(session, out))
        # The vehicle speaks first (its heartbeat): that is the address to fuzz.
        _, vehicle_address = gcs_sock.recvfrom(1024)
        assert wait_until(lambda: len(adapter.vehicles) == COUNT, timeout=20)
        encoder = mavutil.mavlink.MAVLink(None, srcSystem=255, srcComponent=190)
        frames = [
            encoder.command_long_encode(1, 1, 178, 0, 1, 80, -1, 0, 0, 0, 0).pack(encoder),
            encoder.param_set_encode(1, 1, b"TGT_ALT_FT", 6000.0, 9).pack(encoder),
            encoder.set_mode_encode(1, 1, 2).pack(encoder),
            encoder.heartbeat_encode(6, 8, 0, 0, 4).pack(encoder),
            encoder.command_int_encode(1, 1, 6, 192, 0, 0, -1, 0, 0, 0, 0, 0, 6000).pack(encoder),
        ]
        label = f"{PER_ENDPOINT} malformed datagrams on MAVLink udp {vehicle_address}, seed {seed}"
        before, counts = bridge_state(bridge, client), dict(adapter.counts)
        mav = adapter.conn.mav
        errors, read = mav.total_receive_errors, mav.total_bytes_received
        last_of_each = dict(adapter.conn.messages)  # pymavlink keeps the last message per type
        sent = 0
        for index, datagram in enumerate(mavlink_datagrams(seed, PER_ENDPOINT, frames), 1):
            gcs_sock.sendto(datagram, vehicle_address)
            sent += len(datagram)
            if index % UDP_WINDOW == 0:  # keep within the socket's receive buffer
                assert wait_until(lambda n=sent: mav.total_bytes_received - read >= n), label
        assert wait_until(lambda: mav.total_bytes_received - read >= sent, timeout=30), label
        # Every byte was read and none made a message the adapter knows: only BAD_DATA, and
        # UNKNOWN_<id> for a message id no dialect has (it cannot be checksummed).
        refused = mav.total_receive_errors - errors
        print(f"\n{label}: {sent} bytes read, {refused} receive errors")
        assert mav.total_bytes_received - read == sent, label
        arrived = {
            kind for kind, msg in adapter.conn.messages.items() if last_of_each.get(kind) is not msg
        }
        assert all(kind == "BAD_DATA" or kind.startswith("UNKNOWN_") for kind in arrived), (
            label,
            arrived,
        )
        assert refused > PER_ENDPOINT // 2, label
        assert adapter.counts == counts, label  # no command, no bad handler call
        assert bridge_state(bridge, client) == before, label
        # Still serving (its loop survived): a valid request is answered (resent: a truncated
        # frame may have left the parser waiting for the rest of it).
        request = encoder.command_long_encode(1, 1, 512, 0, 148, 0, 0, 0, 0, 0, 0).pack(encoder)
        answered = False
        deadline = time.monotonic() + 10
        while not answered and time.monotonic() < deadline:
            gcs_sock.sendto(request, vehicle_address)
            with contextlib.suppress(TimeoutError):
                gcs_sock.settimeout(0.2)
                answered = any(_frames_of(gcs_sock, "AUTOPILOT_VERSION"))
        assert answered, label


def _frames_of(sock: socket.socket, kind: str) -> Iterator[bool]:
    parser = mavutil.mavlink.MAVLink(None)
    parser.robust_parsing = True
    end = time.monotonic() + 0.5
    while time.monotonic() < end:
        data = sock.recvfrom(4096)[0]
        for msg in parser.parse_buffer(data) or []:
            yield msg.get_type() == kind
