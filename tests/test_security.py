"""The shipped secured bus (docker/zenoh/): user / password authentication and the router's ACL.

A real ``skybridge router`` process runs the shipped router.json5 (its listen rewritten to a free
loopback port), a real bridge serves on the bridge identity, and every other session is a real
client on one of the shipped identity configs.
"""

from __future__ import annotations

import argparse
import contextlib
import queue
import subprocess
import sys
import time
from pathlib import Path

import pytest
import zenoh

from agent.policy import SHIPPED_C172_POLICY
from bridge.protocol import (
    AgentTarget,
    BridgeInfo,
    Control,
    GetReply,
    GetRequest,
    Keys,
    PauseRequest,
    ResetRequest,
    SetPoseRequest,
    SetTargetRequest,
    State,
    StepRequest,
    decode,
    encode,
)
from bridge.server import Bridge
from bridge.session import open_session, session_config
from bridge.sims import SIMS
from skybridge.cli import build_parser, main
from tests.bus import free_endpoint, stop, subscribe_states, wait_until

REPOSITORY = Path(__file__).resolve().parent.parent
ZENOH_CONFIGS = REPOSITORY / "docker" / "zenoh"
READ_ONLY = ("recorder", "foxglove", "monitor")
DENIED_QUERY_TIMEOUT_S = 1.0
TARGET_KEY = "skybridge/agent/pilot/target"


@pytest.fixture(scope="module")
def secured_router():
    """``skybridge router`` on the shipped router.json5, listening on a free loopback port."""
    endpoint = free_endpoint()
    command = [sys.executable, "-m", "skybridge", "router", "--listen", endpoint]
    process = subprocess.Popen(
        [*command, "--zenoh-config", str(ZENOH_CONFIGS / "router.json5")],
        stdout=subprocess.DEVNULL,
        stderr=subprocess.PIPE,
        text=True,
    )
    try:
        started = next((line for line in process.stderr if "listening on" in line), None)
        assert started is not None, "the router exited before it listened"
        yield endpoint
    finally:
        stop(process)
    assert process.returncode == 0


@pytest.fixture(scope="module")
def bus(secured_router):
    """Open client sessions on the shipped identities; the bridge ``c172`` on its own one."""
    with contextlib.ExitStack() as stack:

        def identity(name: str) -> zenoh.Session:
            config = ZENOH_CONFIGS / f"{name}.json5"
            session = open_session(connect=[secured_router], config_file=config)
            stack.callback(session.close)
            return session

        bridge = Bridge(identity("bridge-c172"), SIMS["c172"], "hold", 1, "c172", "skybridge")
        bridge.start()
        stack.callback(bridge.close)
        yield identity, bridge


def query(session: zenoh.Session, key: str, request=None, timeout: float = 10.0) -> list:
    """The replies to one query (none when the router dropped it)."""
    payload = None if request is None else encode(request)
    return list(session.get(key, payload=payload, timeout=timeout))


def telemetry(session: zenoh.Session) -> dict:
    (reply,) = query(session, Keys("c172", "c172").instance_verb(0, "get"), GetRequest())
    return decode(reply.ok.payload.to_bytes(), GetReply).values[0]


def achieved(bridge: Bridge, agent: zenoh.Session, session: zenoh.Session) -> set[str]:
    """What ``session`` achieves of everything the bus offers that changes the aircraft's
    state, all tried at once: the queries that got an answer, and the puts that reached the
    bridge or (heard by ``agent``) the autopilot."""
    keys = Keys("c172", "c172")
    targets: queue.SimpleQueue[str] = queue.SimpleQueue()
    listener = agent.declare_subscriber(TARGET_KEY, lambda s: targets.put(str(s.key_expr)))
    time.sleep(0.3)  # the subscription reaches the router
    step = StepRequest(actions=[[1.0, 1.0, 1.0, 1.0]])
    attempts = {
        "step": (keys.instance_verb(0, "step"), step),
        "batch step": (keys.verb("step"), step),
        "wildcard step": ("skybridge/**", step),  # it covers the step keys
        "reset": (keys.instance_verb(0, "reset"), ResetRequest(seeds=[99])),
        "batch reset": (keys.verb("reset"), ResetRequest(seeds=[99])),
        "pause": (keys.instance_verb(0, "pause"), PauseRequest(paused=False)),
        "set": (keys.instance_verb(0, "set"), SetPoseRequest(altitude_ft=5000.0)),
        "target": (keys.instance_verb(0, "target"), SetTargetRequest(heading_deg=90.0)),
    }
    ctrl = bridge.diagnostics()
    session.put(keys.instance_verb(0, "ctrl"), encode(Control(action=[0.0, 0.0, 0.0, 0.5])))
    session.put(TARGET_KEY, encode(AgentTarget(heading_deg=90.0)))
    pending = {
        name: session.get(key, payload=encode(request), timeout=DENIED_QUERY_TIMEOUT_S)
        for name, (key, request) in attempts.items()
    }
    done = {name for name, replies in pending.items() if [r for r in replies if r.ok]}
    time.sleep(0.3)  # time for the puts that got through to arrive
    after = bridge.diagnostics()
    if (after.accepted_ctrl, after.dropped_ctrl) != (ctrl.accepted_ctrl, ctrl.dropped_ctrl):
        done.add("ctrl")
    if not targets.empty():
        done.add("agent target")
    listener.undeclare()
    return done


def assert_unmoved(bridge: Bridge, agent: zenoh.Session, attacker: zenoh.Session) -> None:
    """``attacker`` tries everything and achieves nothing: the bridge served none of its
    queries, and the aircraft is where it was, neither paused nor reset."""
    keys = Keys("c172", "c172")
    before, counts = telemetry(agent), bridge.diagnostics()
    assert achieved(bridge, agent, attacker) == set()
    after = bridge.diagnostics()
    assert (after.served_queries, after.rejected_queries) == (
        counts.served_queries,
        counts.rejected_queries,
    )
    assert telemetry(agent) == before
    (step,) = query(agent, keys.instance_verb(0, "step"), StepRequest(actions=[[0, 0, 0, 0]]))
    assert step.ok is not None
    assert telemetry(agent)["time_s"] > before["time_s"]


def test_the_agent_identity_steps_resets_and_puts_controls(bus):
    identity, bridge = bus
    agent = identity("agent")
    keys = Keys("c172", "c172")
    (info,) = query(agent, keys.verb("info"))
    assert decode(info.ok.payload.to_bytes(), BridgeInfo).bridge == "c172"
    (reset,) = query(agent, keys.instance_verb(0, "reset"), ResetRequest(seeds=[4]))
    assert reset.ok is not None
    before = telemetry(agent)
    (step,) = query(agent, keys.instance_verb(0, "step"), StepRequest(actions=[[0, 0, 0, 0.8]]))
    assert step.ok is not None
    assert telemetry(agent)["time_s"] > before["time_s"]
    accepted = bridge.diagnostics().accepted_ctrl
    agent.put(keys.instance_verb(0, "ctrl"), encode(Control(action=[0.0, 0.0, 0.0, 0.5])))
    assert wait_until(lambda: bridge.diagnostics().accepted_ctrl == accepted + 1, timeout=5.0)
    # All of it, but the wildcard step: the bridge answers that with an error (it names no verb).
    everything = {"step", "batch step", "reset", "batch reset", "pause", "set", "target"}
    assert achieved(bridge, agent, agent) == everything | {"ctrl", "agent target"}


@pytest.mark.parametrize("name", READ_ONLY)
def test_a_read_only_identity_reads_but_cannot_move_the_aircraft(bus, name):
    identity, bridge = bus
    agent, reader = identity("agent"), identity(name)
    keys = Keys("c172", "c172")
    query(agent, keys.instance_verb(0, "reset"), ResetRequest(seeds=[7]))
    states: queue.SimpleQueue[State] = queue.SimpleQueue()
    subscriber = subscribe_states(reader, keys, 0, states.put)
    tokens = reader.liveliness().get(keys.instance("*"), timeout=5.0)
    assert [str(reply.ok.key_expr) for reply in tokens] == [keys.instance(0)]
    (info,) = query(reader, keys.verb("info"))
    assert decode(info.ok.payload.to_bytes(), BridgeInfo).count == 1
    assert telemetry(reader) == telemetry(agent)
    # Once the reader's subscription is routed, an agent step reaches it.
    assert wait_until(
        lambda: (
            query(agent, keys.instance_verb(0, "step"), StepRequest(actions=[[0, 0, 0, 0]]))
            and not states.empty()
        ),
        timeout=5.0,
        interval=0.2,
    )
    assert_unmoved(bridge, agent, reader)
    subscriber.undeclare()


# What the adapters' identities may do beyond reading (docs/security.md), and what they may not.
ADAPTER_RIGHTS = {
    "xpc": {"ctrl", "pause", "set"},  # X-Plane Connect clients fly by hand
    "mavlink": {"pause", "agent target"},  # the ground station pauses and sets targets
}


@pytest.mark.parametrize("name", sorted(ADAPTER_RIGHTS))
def test_an_adapter_identity_may_do_its_job_and_no_more(bus, name):
    identity, bridge = bus
    agent = identity("agent")
    query(agent, Keys("c172", "c172").instance_verb(0, "reset"), ResetRequest(seeds=[5]))
    assert achieved(bridge, agent, identity(name)) == ADAPTER_RIGHTS[name]


def heard(reader: zenoh.Session, sender: zenoh.Session, keys: list[str]) -> set[str]:
    """Which of ``keys`` a subscriber of ``reader`` hears when ``sender`` puts on each."""
    received: queue.SimpleQueue[str] = queue.SimpleQueue()
    subscriber = reader.declare_subscriber("skybridge/**", lambda s: received.put(str(s.key_expr)))
    try:
        time.sleep(0.3)  # the subscription reaches the router
        for key in keys:
            sender.put(key, b'{"marker": true}')
        time.sleep(0.5)
        found = set()
        while not received.empty():
            found.add(received.get_nowait())
        return found & set(keys)
    finally:
        subscriber.undeclare()


def test_a_bridge_identity_serves_and_publishes_under_its_own_name_only(bus):
    """The c172 bridge's identity can neither be another bridge (serve its queries, answer
    them with fake replies) nor publish another bridge's telemetry."""
    identity, _ = bus
    agent, own = identity("agent"), identity("bridge-c172")
    impostor = Bridge(own, SIMS["c172"], "hold", 1, "impostor", "skybridge")
    impostor.start()
    try:
        fake = own.declare_queryable(
            "skybridge/drone/drone/**", lambda q: q.reply(q.key_expr, b'{"fake": true}')
        )
        time.sleep(0.3)
        assert query(agent, Keys("c172", "impostor").verb("info"), timeout=1.0) == []
        assert query(agent, "skybridge/drone/drone/info", timeout=1.0) == []
        (info,) = query(agent, Keys("c172", "c172").verb("info"))  # its own name still serves
        assert decode(info.ok.payload.to_bytes(), BridgeInfo).bridge == "c172"
        fake.undeclare()
    finally:
        impostor.close()
    foreign = ["skybridge/c172/other/state", "skybridge/drone/drone/state"]
    mine = ["skybridge/c172/c172/diagnostics"]
    assert heard(identity("recorder"), own, foreign + mine) == set(mine)


def test_the_replay_identity_republishes_telemetry_and_nothing_else(bus):
    identity, bridge = bus
    agent, replay = identity("agent"), identity("replay")
    telemetry_keys = [
        "skybridge/c172/c172/state", "skybridge/c172/c172/0/event",
        "skybridge/c172/c172/diagnostics", "skybridge/agent/pilot/status",
    ]  # fmt: skip
    commands = ["skybridge/c172/c172/0/ctrl", TARGET_KEY]
    assert heard(identity("recorder"), replay, telemetry_keys + commands) == set(telemetry_keys)
    token = replay.liveliness().declare_token("skybridge/c172/ghost")
    assert list(agent.liveliness().get("skybridge/c172/ghost", timeout=1.0)) == []
    token.undeclare()
    query(agent, Keys("c172", "c172").instance_verb(0, "reset"), ResetRequest(seeds=[6]))
    assert_unmoved(bridge, agent, replay)


def test_a_session_without_credentials_never_reaches_the_bridge(bus, secured_router):
    identity, bridge = bus
    with pytest.raises(ValueError, match="user / password"):
        open_session("client", connect=[secured_router], listen=[])
    # Today's default session, a peer without credentials, opens but is never let in.
    with contextlib.closing(open_session(connect=[secured_router])) as anonymous:
        assert not wait_until(lambda: list(anonymous.info.routers_zid()), timeout=1.0)
        assert_unmoved(bridge, identity("agent"), anonymous)


def wrong_password_config(tmp_path: Path) -> Path:
    text = (ZENOH_CONFIGS / "agent.json5").read_text()
    assert 'password: "dev-agent-password"' in text
    path = tmp_path / "agent.json5"
    assert "timeout_ms: 10000" in text  # a refused client retries until then: shorten it
    text = text.replace("timeout_ms: 10000", "timeout_ms: 500")
    path.write_text(text.replace("dev-agent-password", "not-the-password"))
    return path


def test_a_wrong_password_is_refused(secured_router, tmp_path):
    with pytest.raises(ValueError, match="user / password"):
        open_session(connect=[secured_router], config_file=wrong_password_config(tmp_path))
    # The right password on the same file is let in: the refusal was the password.
    right = (
        wrong_password_config(tmp_path)
        .read_text()
        .replace("not-the-password", "dev-agent-password")
    )
    (tmp_path / "right.json5").write_text(right)
    open_session(connect=[secured_router], config_file=tmp_path / "right.json5").close()


def test_peers_with_a_dictionary_would_bypass_the_acl(secured_router):
    """Why the identity configs are clients: a peer that also verifies credentials accepts a
    direct link from any identity, and what comes over it never meets the router's ACL."""
    listen, key = free_endpoint(), "skybridge/c172/c172/0/ctrl"
    base = session_config("peer", [secured_router], [listen], ZENOH_CONFIGS / "agent.json5")
    base.insert_json5(
        "transport/auth/usrpwd/dictionary_file", f'"{ZENOH_CONFIGS / "credentials.txt"}"'
    )
    received: queue.SimpleQueue[bytes] = queue.SimpleQueue()
    with contextlib.ExitStack() as stack:
        agent_peer = zenoh.open(base)
        stack.callback(agent_peer.close)
        agent_peer.declare_subscriber(key, lambda s: received.put(s.payload.to_bytes()))
        recorder_peer = open_session(
            "peer", [listen], [], config_file=ZENOH_CONFIGS / "recorder.json5"
        )
        stack.callback(recorder_peer.close)
        assert wait_until(lambda: list(recorder_peer.info.peers_zid()), timeout=10.0)

        def put_arrives() -> bool:  # until the subscriber's declaration has reached the peer
            recorder_peer.put(key, b"direct")
            return not received.empty()

        assert wait_until(put_arrives, timeout=10.0, interval=0.1)
        assert received.get_nowait() == b"direct"


def subcommands(parser: argparse.ArgumentParser, path: tuple[str, ...] = ()):
    """Every leaf command of the ``skybridge`` parser, with its words."""
    actions = [a for a in parser._actions if isinstance(a, argparse._SubParsersAction)]
    if not actions:
        yield path, parser
    for action in actions:
        for name, child in action.choices.items():
            yield from subcommands(child, (*path, name))


def test_every_bus_command_takes_a_zenoh_config():
    bus_commands = {
        path: {option for action in parser._actions for option in action.option_strings}
        for path, parser in subcommands(build_parser())
        if any("--listen" in action.option_strings for action in parser._actions)
    }
    assert {("router",), ("bridge",), ("agent", "train"), ("agent", "fly")} <= set(bus_commands)
    assert {("record",), ("replay",), ("mavlink",), ("xpc",)} <= set(bus_commands)
    assert all("--zenoh-config" in options for options in bus_commands.values())


def test_command_line_endpoints_and_mode_override_the_file():
    def settings(config: zenoh.Config) -> tuple:
        return tuple(
            config.get_json(key) for key in ("mode", "connect/endpoints", "listen/endpoints")
        )

    agent = ZENOH_CONFIGS / "agent.json5"
    assert settings(session_config(config_file=agent)) == (
        '"client"',
        '["tcp/router:7447"]',
        "[]",
    )
    overridden = session_config("peer", ["tcp/127.0.0.1:7001"], ["tcp/127.0.0.1:0"], agent)
    assert settings(overridden) == ('"peer"', '["tcp/127.0.0.1:7001"]', '["tcp/127.0.0.1:0"]')
    assert overridden.get_json("transport/auth/usrpwd/user") == '"agent"'
    # Without a file: today's peer defaults, and a client listens on nothing.
    assert settings(session_config()) == ('"peer"', '["tcp/127.0.0.1:7447"]', '["tcp/127.0.0.1:0"]')
    assert settings(session_config("client"))[2] == "[]"
    # The router's dictionary is found next to its config, from any working directory.
    router = session_config("router", config_file=ZENOH_CONFIGS / "router.json5")
    dictionary = router.get_json("transport/auth/usrpwd/dictionary_file")
    assert dictionary == f'"{ZENOH_CONFIGS / "credentials.txt"}"'


def test_multicast_scouting_stays_off_whatever_the_file_says(tmp_path):
    path = tmp_path / "scouting.json5"
    path.write_text('{ mode: "peer", scouting: { multicast: { enabled: true } } }')
    assert session_config(config_file=path).get_json("scouting/multicast/enabled") == "false"


@pytest.mark.parametrize(
    ("command", "text", "message"),
    [
        (["bridge"], None, "no such file"),
        (["record", "--output", "{tmp}/r.mcap"], '{ mode: "client", connect: {', "zenoh config"),
        (["agent", "fly", "--policy", str(SHIPPED_C172_POLICY)], '{ mode: "pilot" }', "`pilot`"),
        (["xpc"], "{ listen_here: 1 }", "unknown field `listen_here`"),
        (
            ["router", "--listen", "tcp/127.0.0.1:0"],
            '{ transport: { auth: { usrpwd: { dictionary_file: "nowhere.txt" } } } }',
            "nowhere.txt: no such file",
        ),
    ],
)
def test_a_bad_zenoh_config_is_a_clear_error(tmp_path, capsys, command, text, message):
    path = tmp_path / "config.json5"
    if text is not None:
        path.write_text(text)
    argv = [word.format(tmp=tmp_path) for word in command]
    assert main([*argv, "--zenoh-config", str(path)]) == 2
    err = capsys.readouterr().err
    assert "error:" in err
    # rich wraps long lines, inside a long path too: compare without any whitespace.
    assert message.replace(" ", "") in "".join(err.split())
    assert "Traceback" not in err
    assert ".rs:" not in err  # Zenoh's Rust source location is trimmed
