"""The bridge and its clients over real Zenoh sessions on TCP loopback."""

from __future__ import annotations

import queue
import time

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env
from hypothesis import given, settings
from hypothesis import strategies as st

import sim
from agent.agent_sims import AGENT_SIMS, C172_A2C_SETTINGS, c172_seed_task_shaping
from agent.trainer import Trainer, make_config
from bridge.bus import BridgeError, BridgeRejected
from bridge.client import RemoteEnv, RemoteVectorEnv, batch_infos
from bridge.protocol import (
    STATES_PER_MESSAGE,
    Control,
    Diagnostics,
    Event,
    Keys,
    ResetRequest,
    State,
    States,
    decode,
    encode,
)
from bridge.server import Bridge
from bridge.session import open_session
from bridge.sims import SIMS
from skybridge.cli import main
from tests.bus import matched_publisher, subscribe_states, wait_until

SHORT_EPISODES_S = 3.0


def assert_same_infos(got: dict, want: dict) -> None:
    """Vector infos alike: the same keys, each an array of the same dtype and values."""
    assert sorted(got) == sorted(want)
    for key, value in want.items():
        assert got[key].dtype == value.dtype, key
        assert got[key].tolist() == value.tolist(), key


def test_lockstep_over_the_bus_is_bit_identical_to_the_local_vector_env(router_endpoint, hosted):
    hosted("det", 3, episode_s=SHORT_EPISODES_S)
    remote = RemoteVectorEnv("c172", 3, connect=[router_endpoint], bridges=["det"])
    local = gym.make_vec(sim.C172_ENV_ID, 3, vectorization_mode="sync", episode_s=SHORT_EPISODES_S)
    assert remote.observation_space == local.observation_space
    assert remote.action_space == local.action_space
    remote_obs, remote_info = remote.reset(seed=11)
    local_obs, local_info = local.reset(seed=11)
    np.testing.assert_array_equal(remote_obs, local_obs)
    assert_same_infos(remote_info, local_info)
    rng = np.random.default_rng(5)
    ends = 0
    for _ in range(80):  # several episodes: exercises next-step autoreset on both
        actions = rng.uniform(-0.5, 0.5, size=(3, 4)).astype(np.float32)
        got = remote.step(actions)
        want = local.step(actions)
        for a, b in zip(got[:4], want[:4], strict=True):
            np.testing.assert_array_equal(a, b)
        assert_same_infos(got[4], want[4])
        ends += int(np.sum(got[2] | got[3]))
    assert ends >= 6
    remote.close()
    local.close()


def test_remote_env_round_trips_reset_pause_get_and_set(router_endpoint, hosted):
    hosted("single", 2)
    env = RemoteEnv("c172", bridge="single", instance=1, connect=[router_endpoint])
    with pytest.raises(RuntimeError, match="reset"):
        env.step(np.zeros(4, dtype=np.float32))
    obs, info = env.reset(seed=3, options={"target": {"altitude_ft": 5000.0}})
    assert info["target_altitude_ft"] == 5000.0
    assert obs[9] == pytest.approx(5000.0 - obs[3], abs=0.01)
    assert env.telemetry(["altitude_ft"])["altitude_ft"] == pytest.approx(float(obs[3]), abs=0.01)

    assert env.pause(True) is True
    before = env.telemetry()
    with pytest.raises(BridgeError, match="paused"):
        env.step(np.zeros(4, dtype=np.float32))
    assert env.telemetry() == before  # nothing moved while paused
    assert env.pause(False) is False
    env.step(np.array([0.0, 0.0, 0.0, 0.5], dtype=np.float32))
    assert env.telemetry()["time_s"] > before["time_s"]

    placed = env.set_pose(altitude_ft=3000.0, heading_deg=90.0)
    assert placed["altitude_ft"] == pytest.approx(3000.0, abs=0.5)
    assert placed["heading_true_deg"] == pytest.approx(90.0, abs=1e-6)
    with pytest.raises(BridgeRejected, match="bad_shape"):
        env.step(np.zeros(3, dtype=np.float32))
    with pytest.raises(BridgeRejected, match="unknown_field"):
        env.telemetry(["warp_factor"])
    with pytest.raises(BridgeRejected, match="invalid"):
        env.set_pose(altitude_ft=-50.0)
    with pytest.raises(BridgeRejected, match="altitude_ft"):
        env.reset(options={"target": {"altitude_ft": "high"}})
    env.close()


def test_remote_env_passes_gymnasium_check_env(router_endpoint, hosted):
    hosted("checked", 1)
    env = RemoteEnv("c172", bridge="checked", connect=[router_endpoint])
    check_env(env)
    env.close()
    # Its own session is closed with it (a session left open keeps the process alive).
    assert env.bus.session.is_closed()


def test_a2c_trained_over_the_bus_ends_with_the_bits_trained_in_process(router_endpoint, hosted):
    # The C172's A2C as shipped (each network clipped apart, the shaped return scaled), over
    # several episode ends: the return scaler and the autoreset must agree on both sides.
    hosted("train", 2, episode_s=SHORT_EPISODES_S)
    remote = RemoteVectorEnv("c172", 2, connect=[router_endpoint], bridges=["train"])
    local = gym.make_vec(sim.C172_ENV_ID, 2, vectorization_mode="sync", episode_s=SHORT_EPISODES_S)
    agent_sim = AGENT_SIMS["c172"]

    def train(envs: gym.vector.VectorEnv) -> list:
        config = make_config("a2c", **{**C172_A2C_SETTINGS, "num_envs": 2, "n_steps": 16})
        trainer = Trainer(
            envs,
            "a2c",
            config,
            seed=4,
            observation_bounds=agent_sim.observation_bounds,
            shaping=c172_seed_task_shaping,
            magnitudes=agent_sim.magnitudes,
        )
        trainer.train(total_steps=160)  # 80 steps an env: two and a half episodes
        return [*trainer.model.state_dict().values(), trainer.return_scaler.statistics.var]

    got, want = train(remote), train(local)
    for a, b in zip(got, want, strict=True):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    remote.close()
    local.close()


def test_stable_baselines3_trains_on_remote_env_unchanged(router_endpoint, hosted):
    from stable_baselines3 import PPO

    hosted("sb3", 1, episode_s=SHORT_EPISODES_S)
    env = RemoteEnv("c172", bridge="sb3", connect=[router_endpoint])
    model = PPO("MlpPolicy", env, n_steps=64, batch_size=32, n_epochs=1, seed=0, device="cpu")
    model.learn(total_timesteps=128)
    action, _ = model.predict(env.reset(seed=0)[0], deterministic=True)
    assert env.action_space.contains(action)
    env.close()


def test_realtime_runs_at_the_commanded_speed_and_takes_controls(router_endpoint, hosted):
    bridge = hosted("rt", 1, speed=4.0)
    session = open_session(connect=[router_endpoint])
    states: queue.Queue[State] = queue.Queue()
    keys = Keys("c172", "rt")
    sub = subscribe_states(session, keys, 0, states.put)
    first = states.get(timeout=5)
    while not states.empty():
        first = states.get()
    wall_start = time.monotonic()
    time.sleep(2.0)
    while not states.empty():
        last = states.get()
    wall = time.monotonic() - wall_start
    sim_s = last.telemetry["time_s"] - first.telemetry["time_s"]
    assert sim_s / wall == pytest.approx(4.0, rel=0.10)

    ctrl = matched_publisher(session, keys.instance_verb(0, "ctrl"))
    ctrl.put(encode(Control(action=[-1.0, 0.0, 0.0, 0.5])))
    ctrl.put(encode(Control(action=[1.0, 0.0, 0.0, 0.5])))  # the latest wins
    assert wait_until(lambda: bridge.diagnostics().accepted_ctrl == 2)
    assert bridge._controls[0] == [1.0, 0.0, 0.0, 0.5]
    time.sleep(0.5)
    roll = states.get(timeout=5)
    while not states.empty():
        roll = states.get()
    assert roll.telemetry["roll_rate_dps"] > 5.0  # full right aileron rolls right

    env = RemoteEnv("c172", bridge="rt", connect=[router_endpoint])
    assert env.pause(True)
    frozen = env.telemetry()["time_s"]
    time.sleep(0.3)
    assert env.telemetry()["time_s"] == frozen
    with pytest.raises(BridgeError, match="realtime"):
        env.step(np.zeros(4, dtype=np.float32))
    env.close()
    sub.undeclare()
    session.close()


def test_invalid_ctrl_puts_are_dropped_and_counted(router_endpoint, hosted):
    bridge = hosted("ctrl", 1, speed=1.0)
    session = open_session(connect=[router_endpoint])
    keys = Keys("c172", "ctrl")
    reports: list[Diagnostics] = []
    sub = session.declare_subscriber(
        keys.verb("diagnostics"),
        lambda s: reports.append(decode(s.payload.to_bytes(), Diagnostics)),
    )
    ctrl = matched_publisher(session, keys.instance_verb(0, "ctrl"))
    for payload in (
        b"nonsense",
        b'{"action": [1, 2]}',
        b'{"action": [NaN, 0, 0, 0]}',
        b'{"act": [0,0,0,0]}',
    ):
        ctrl.put(payload)
    stray = matched_publisher(session, keys.instance_verb(7, "ctrl"))
    stray.put(encode(Control(action=[0.0, 0.0, 0.0, 0.0])))
    assert wait_until(lambda: bridge.diagnostics().dropped_ctrl == 5)
    # ... and the count goes out on the diagnostics key within its one-second period
    assert wait_until(lambda: any(r.dropped_ctrl == 5 for r in reports), timeout=5.0)
    report = reports[-1]
    assert report.accepted_ctrl == 0
    assert bridge._controls[0] == [0.0, 0.0, 0.0, 0.0]
    sub.undeclare()
    session.close()


def test_vector_env_waits_for_enough_instances_across_late_bridges(router_endpoint, hosted):
    hosted("early", 1)

    def late_start():
        time.sleep(0.5)
        hosted("late", 2)

    import threading

    starter = threading.Thread(target=late_start)
    starter.start()
    env = RemoteVectorEnv("c172", 3, connect=[router_endpoint], discover_timeout=20)
    starter.join()
    assert sorted(env.bridges) == ["early", "late"]
    assert env.reset(seed=0)[0].shape == (3, 11)
    env.close()


def test_too_few_instances_is_a_clear_error(router_endpoint, hosted):
    hosted("small", 1)
    with pytest.raises(ValueError, match="asked for 5 instances"):
        RemoteVectorEnv("c172", 5, connect=[router_endpoint], bridges=["small"])
    with pytest.raises(LookupError, match="not found"):
        RemoteVectorEnv(
            "c172", 1, connect=[router_endpoint], bridges=["absent"], discover_timeout=0.5
        )


def test_target_verb_moves_the_target_and_every_change_is_an_event(router_endpoint, hosted):
    hosted("events", 1, episode_s=0.5)
    env = RemoteEnv("c172", "events", connect=[router_endpoint])
    session = env.bus.session
    events: queue.SimpleQueue[Event] = queue.SimpleQueue()
    subscriber = session.declare_subscriber(
        Keys("c172", "events").instance_verb(0, "event"),
        lambda sample: events.put(decode(sample.payload.to_bytes(), Event)),
    )
    time.sleep(0.2)  # let the subscription reach the bridge
    with pytest.raises(RuntimeError, match="reset"):
        env.set_target(heading_deg=90.0)
    env.reset(seed=1)
    assert env.set_target(heading_deg=90.0) == {"heading_deg": 90.0, "altitude_ft": 6000.0}
    obs, *_ = env.step(np.zeros(4, dtype=np.float32))
    heading = env.telemetry(["heading_true_deg"])["heading_true_deg"]
    assert obs[10] == pytest.approx(sim.tasks.wrap_degrees(90.0 - heading), abs=1e-3)
    assert env.telemetry(["target_heading_deg"]) == {"target_heading_deg": 90.0}
    with pytest.raises(ValueError, match="altitude_ft"):
        env.set_target(altitude_ft=-5.0)  # rejected by the schema; nothing changes
    assert env.telemetry(["target_altitude_ft"]) == {"target_altitude_ft": 6000.0}
    env.pause(True)
    env.pause(False)
    while not any(env.step(np.zeros(4, dtype=np.float32))[2:4]):
        pass
    kinds = []
    assert wait_until(
        lambda: kinds.extend(_drain(events)) or kinds[-1:] == [("episode_end", "time_limit")]
    )
    assert kinds == [
        ("episode_start", "seed=1"),
        ("target_change", "heading_deg=90 altitude_ft=6000"),
        ("pause", ""),
        ("resume", ""),
        ("episode_end", "time_limit"),
    ]
    subscriber.undeclare()
    env.close()


def _drain(events: queue.SimpleQueue) -> list[tuple[str, str]]:
    drained = []
    while not events.empty():
        event = events.get()
        drained.append((event.kind, event.detail))
    return drained


def test_a_query_publishes_every_instance_it_moved_in_states_messages_of_at_most_256(
    router_endpoint,
):
    count = STATES_PER_MESSAGE + 1
    bridge_session, session = (open_session(connect=[router_endpoint]) for _ in range(2))
    bridge = Bridge(bridge_session, SIMS["drone"], "random", count, "many", "skybridge")
    bridge.start()
    received: queue.SimpleQueue[States] = queue.SimpleQueue()
    subscriber = session.declare_subscriber(
        bridge.keys.verb("state"), lambda s: received.put(decode(s.payload.to_bytes(), States))
    )
    try:
        assert wait_until(lambda: bridge._listened)
        # The subscription must have reached the bridge's session, or its first put is dropped.
        assert wait_until(lambda: bridge._state_pub.matching_status.matching)
        bridge.handle(bridge.keys.verb("reset"), encode(ResetRequest(seeds=list(range(count)))))
        first, second = received.get(timeout=10), received.get(timeout=10)
        assert [len(first.states), len(second.states)] == [STATES_PER_MESSAGE, 1]
        instances = [s.instance for s in (*first.states, *second.states)]
        assert instances == list(range(count))  # every instance once, in the order they moved
        assert all((s.episode, s.step) == (1, 0) for s in (*first.states, *second.states))
    finally:
        subscriber.undeclare()
        bridge.close()
        bridge_session.close()
        session.close()


def test_bridge_task_settings_are_refused_clearly_where_they_cannot_apply(router_endpoint, capsys):
    bridge = ["bridge", "--connect", router_endpoint]
    assert main([*bridge, "--sim", "swarm:exp9", "--episode-s", "60"]) == 2
    assert "no episode time limit to set" in capsys.readouterr().err
    assert main([*bridge, "--episode-s", "-5"]) == 2  # the C172's range: 0.1 s to a day
    assert "episode_s" in capsys.readouterr().err
    assert main([*bridge, "--sim", "drone", "--terrain-ft", "433"]) == 2
    assert "no terrain elevation to set" in capsys.readouterr().err
    assert main([*bridge, "--terrain-ft", "nan"]) == 2
    assert "terrain_elevation_ft" in capsys.readouterr().err


# One kind of value per key, as an env's infos have (Gymnasium types a key by its first value).
_INFO_ROW = st.fixed_dictionaries(
    {},
    optional={
        "in_band": st.booleans(),
        "steps": st.integers(-1000, 1000),
        "altitude_error_ft": st.floats(allow_nan=False, allow_infinity=False),
        "outcome": st.text(max_size=5),
        "reward_parts": st.dictionaries(st.sampled_from(["a", "b"]), st.floats(-1, 1)),
        "final_obs": st.lists(st.floats(-1, 1), max_size=3),
    },
)
_INFO_ROWS = st.lists(_INFO_ROW, min_size=1, max_size=6)


@settings(max_examples=200, deadline=None)
@given(rows=_INFO_ROWS)
def test_batch_infos_builds_what_gymnasiums_add_info_builds(rows):
    """The key-at-a-time merge the bus step uses gives Gymnasium's row-by-row vector info: the
    same keys in the same order, the same masks, values and dtypes."""
    env = gym.vector.SyncVectorEnv([lambda: gym.make("CartPole-v1")] * len(rows))
    expected: dict = {}
    for i, row in enumerate(rows):
        expected = env._add_info(expected, row, i)
    env.close()

    def same(a, b) -> None:
        assert list(a) == list(b)
        for key in a:
            if isinstance(a[key], dict):
                same(a[key], b[key])
            else:
                assert a[key].dtype == b[key].dtype, key
                assert a[key].tolist() == b[key].tolist(), key

    same(batch_infos(rows, len(rows)), expected)
