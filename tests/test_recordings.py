"""MCAP recordings over a real Zenoh bus on loopback: record, replay, record again; Foxglove's
published schemas; inspect, plot, rotation and bad files."""

from __future__ import annotations

import dataclasses
import json
import os
import re
import time
from collections import defaultdict
from pathlib import Path

import jsonschema
import numpy as np
import pytest
from mcap.reader import make_reader

from bridge.client import RemoteEnv, RemoteVectorEnv
from bridge.protocol import Control, Event, State, States, decode, encode, json_schema
from bridge.server import Bridge
from bridge.session import open_session
from bridge.sims import SIMS
from recordings import plot
from recordings.channels import BUS, DERIVED, SOURCE
from recordings.foxglove import Deriver, LocationFix
from recordings.inspect import inspect_recording, recover
from recordings.recorder import Recorder, RecorderConfig, recording
from recordings.replay import ReplayConfig, replay
from sim.c172 import C172Env
from skybridge.cli import main
from skybridge.recordings import recording_path
from tests.bus import wait_until

FOXGLOVE = Path(__file__).parent / "data" / "foxglove"
EPISODE_S = 2.0  # 20 steps: several episodes end in a short flight


def read_channels(path: Path) -> dict[str, list]:
    """Every message of a finished recording, per topic, in file (= arrival) order."""
    by_topic: dict[str, list] = defaultdict(list)
    with path.open("rb") as f:
        for schema, channel, message in make_reader(f).iter_messages(log_time_order=False):
            by_topic[channel.topic].append((schema, channel, message))
    return dict(by_topic)


def payloads(path: Path) -> dict[str, list[bytes]]:
    return {topic: [m.data for _, _, m in rows] for topic, rows in read_channels(path).items()}


@pytest.fixture(scope="module")
def flight(router_endpoint, tmp_path_factory) -> Path:
    """A recording of two short-episode C172s flown in lockstep, with every kind of event, a
    control put, a bad put and keys outside the layout; the bridge is gone when it returns."""
    path = tmp_path_factory.mktemp("flight") / "flight.mcap"
    spec = dataclasses.replace(
        SIMS["c172"], make=lambda variant: C172Env(variant, episode_s=EPISODE_S)
    )
    bridge_session = open_session(connect=[router_endpoint])
    bridge = Bridge(bridge_session, spec, "hold", 2, "rec", "skybridge")
    bridge.start()
    session = open_session(connect=[router_endpoint])
    # No wall-clock budget on the Foxglove fixes: every simulated 0.1 s gets one.
    with recording(session, path, foxglove_budget_hz=1e9) as recorder:
        assert wait_until(lambda: bridge._listened)  # the bridge sees the subscriber
        envs = RemoteVectorEnv("c172", 2, connect=[router_endpoint], bridges=["rec"])
        envs.reset(seed=7)
        rng = np.random.default_rng(0)
        for _ in range(50):  # two episodes and a half each, with next-step autoresets
            envs.step(rng.uniform(-0.3, 0.3, size=(2, 4)).astype(np.float32))
        envs.close()
        env = RemoteEnv("c172", bridge="rec", instance=1, connect=[router_endpoint])
        env.reset(seed=3)
        env.pause(True)
        env.pause(False)
        env.set_pose(altitude_ft=5000.0)
        env.step(np.zeros(4, dtype=np.float32))
        env.close()
        extra = {
            "skybridge/c172/rec/0/ctrl": encode(Control(action=[0.0, 0.1, 0.0, 0.5])),
            "skybridge/c172/rec/1/ctrl": b'{"action": "sideways"}',  # fails its schema
            "skybridge/lab/notes": b'{"text": "outside the layout"}',
            "skybridge/lab/blob": b"\x00\x01 not json",
        }
        for key, payload in extra.items():
            publisher = session.declare_publisher(key)
            assert wait_until(lambda p=publisher: p.matching_status.matching)
            publisher.put(payload)
            publisher.undeclare()
        assert wait_until(lambda: all(k in recorder._channels for k in extra))
        bridge.close()
        bridge_session.close()
    session.close()
    stats = recorder.stats()
    assert stats.dropped == 0
    assert stats.error == ""
    assert stats.invalid == 1
    return path


def states_of(path: Path, instance: int) -> list[State]:
    """Every ``State`` of instance ``instance`` of bridge ``rec`` in a recording, in order."""
    rows = read_channels(path)["skybridge/c172/rec/state"]
    messages = (decode(m.data, States) for _, _, m in rows)
    return [s for message in messages for s in message.states if s.instance == instance]


def test_channels_carry_the_protocol_schemas_and_the_timestamps(flight):
    channels = read_channels(flight)
    state = channels["skybridge/c172/rec/state"]  # both instances' States, one per query
    schema, channel, _ = state[0]
    assert (schema.name, schema.encoding, channel.message_encoding) == (
        "skybridge.States",
        "jsonschema",
        "json",
    )
    assert json.loads(schema.data) == json_schema(States)  # the one protocol definition
    for _, _, message in state:
        record = decode(message.data, States)
        assert message.publish_time == record.stamp_ns  # the message's own time
        assert message.log_time >= record.stamp_ns  # received after it was sent
    assert [m.sequence for _, _, m in state] == list(range(len(state)))
    # the vector env's reset and 50 steps of both, then instance 1's reset, pose and step
    assert len(state) == 54
    assert len(states_of(flight, 0)) == 51
    event_schema = channels["skybridge/c172/rec/1/event"][0][0]
    assert json.loads(event_schema.data) == json_schema(Event)
    assert channels["skybridge/c172/rec/0/ctrl"][0][0].name == "skybridge.Control"
    # keys outside the layout are kept, schemaless and flagged
    notes = channels["skybridge/lab/notes"][0]
    assert notes[0] is None
    assert notes[1].message_encoding == "json"
    assert notes[1].metadata["schema"] == "unknown"
    blob = channels["skybridge/lab/blob"][0]
    assert blob[1].message_encoding == "application/octet-stream"
    assert blob[2].data == b"\x00\x01 not json"
    assert channels["skybridge/c172/rec/1/ctrl"][0][2].data == b'{"action": "sideways"}'
    with flight.open("rb") as f:
        chunks = make_reader(f).get_summary().chunk_indexes
    assert chunks
    assert {c.compression for c in chunks} == {"zstd"}


def _validator(name: str) -> jsonschema.protocols.Validator:
    schema = json.loads((FOXGLOVE / f"{name.removeprefix('foxglove.')}.json").read_text())
    assert schema["title"] == name
    cls = jsonschema.validators.validator_for(schema, default=jsonschema.Draft202012Validator)
    cls.check_schema(schema)
    return cls(schema)


def test_well_known_channels_validate_against_foxglove_published_schemas(flight):
    seen: dict[str, int] = defaultdict(int)
    logs: list[dict] = []
    for rows in read_channels(flight).values():
        schema, channel = rows[0][0], rows[0][1]
        if channel.metadata.get(SOURCE) != DERIVED:
            continue
        official = _validator(schema.name)
        ours = json.loads(schema.data)
        assert set(official.schema["required"]) <= set(ours["required"])
        for _, _, message in rows:
            data = json.loads(message.data)
            official.validate(data)
            jsonschema.validate(data, ours)
            seen[schema.name] += 1
            if schema.name == "foxglove.Log":
                logs.append(data)
    assert set(seen) == {
        "foxglove.LocationFix",
        "foxglove.FrameTransform",
        "foxglove.SceneUpdate",
        "foxglove.Log",
    }
    # one fix per simulated 0.1 s: every step of each aircraft
    assert seen["foxglove.LocationFix"] == seen["foxglove.FrameTransform"] >= 2 * 51
    messages = [log["message"] for log in logs]
    assert any(m.startswith("episode 1 start (seed=7)") for m in messages)
    assert sum("end after 20 steps: time_limit" in m for m in messages) == 4
    assert {"pause at step 0", "resume at step 0"} <= set(messages)
    assert any(m.startswith("pose: altitude_ft=5000") for m in messages)


def test_location_and_transform_follow_the_state(flight):
    channels = read_channels(flight)
    states = states_of(flight, 0)
    fixes = [json.loads(m.data) for _, _, m in channels["foxglove/c172/rec/0/location"]]
    transforms = [json.loads(m.data) for _, _, m in channels["foxglove/c172/rec/0/transform"]]
    assert len(fixes) == len(states)
    for state, fix, tf in zip(states, fixes, transforms, strict=True):
        t = state.telemetry
        assert fix["latitude"] == t["latitude_deg"]
        assert fix["longitude"] == t["longitude_deg"]
        assert fix["altitude"] == pytest.approx(t["altitude_ft"] * 0.3048)
        assert tf["translation"]["z"] == pytest.approx(t["altitude_ft"] * 0.3048)
        q = tf["rotation"]
        # the nose (body x) points along the heading: east = sin(psi), north = cos(psi)
        nose_east = 1 - 2 * (q["y"] ** 2 + q["z"] ** 2)
        nose_north = 2 * (q["x"] * q["y"] + q["w"] * q["z"])
        heading = np.degrees(np.arctan2(nose_east, nose_north)) % 360
        difference = (heading - t["heading_true_deg"] + 180) % 360 - 180
        assert abs(difference) < 1e-6


def test_fixes_follow_simulated_time_within_a_wall_clock_budget():
    telemetry = {k: 0.0 for k in ("longitude_deg", "altitude_ft", "pitch_deg", "roll_deg")}
    telemetry |= {"latitude_deg": 47.0, "heading_true_deg": 90.0}

    def fixes(deriver: Deriver, steps: int, dt_ns: int, reset_at: int = -1) -> dict[str, int]:
        count: dict[str, int] = defaultdict(int)
        for k in range(steps):
            i, step = k % 2, k // 2
            t = 0.1 * (step - reset_at if 0 <= reset_at <= step else step)
            state = State("b", i, 1, step, False, k * dt_ns, {**telemetry, "time_s": t})
            for item in deriver.state("skybridge/c172/b/state", state):
                count[item.topic.rsplit("/", 1)[-1]] += item.type is LocationFix
        return dict(count)

    # 2 aircraft, a message every 0.1 ms: the 2000/s budget leaves each one fix in 5 states
    assert fixes(Deriver(hz=10, budget_hz=2000), 2000, 100_000)["location"] == 2 * 200
    # no budget to speak of: one fix per simulated 1/hz s
    assert fixes(Deriver(hz=2, budget_hz=1e12), 2000, 100_000)["location"] == 2 * 200
    assert fixes(Deriver(hz=10, budget_hz=1e12), 2000, 100_000)["location"] == 2000
    # a new episode (the clock goes back) gets its fix at once
    assert fixes(Deriver(hz=1, budget_hz=1e12), 40, 1, reset_at=15)["location"] == 2 * 3


def test_a_deriver_told_the_wanted_topics_makes_only_those_at_the_times_it_would_anyway():
    telemetry = {k: 0.0 for k in ("longitude_deg", "altitude_ft", "pitch_deg", "roll_deg")}
    telemetry |= {"latitude_deg": 47.0, "heading_true_deg": 90.0}
    states = [
        State("b", k % 3, 1, k // 3, False, k * 1_000_000, {**telemetry, "time_s": 0.01 * k})
        for k in range(3000)
    ]
    wanted = {"foxglove/c172/b/1/location", "foxglove/c172/b/2/scene"}
    every = [d for s in states for d in Deriver().state("skybridge/c172/b/state", s)]
    only = [
        d for s in states for d in Deriver().state("skybridge/c172/b/state", s, wanted.__contains__)
    ]
    assert {d.topic for d in every} > wanted
    assert only == [d for d in every if d.topic in wanted]  # the same bytes at the same stamps
    assert {d.topic for d in only} == wanted


def test_record_replay_record_gives_the_same_messages_on_every_channel(
    flight, router_endpoint, tmp_path
):
    again = tmp_path / "again.mcap"
    session = open_session(connect=[router_endpoint])
    with Recorder(session, again, foxglove_budget_hz=1e9) as recorder:  # as the original
        stats = replay(session, flight, ReplayConfig(speed=None, wait_s=5.0))
        total = sum(len(v) for k, v in payloads(flight).items() if not k.startswith("foxglove/"))
        assert stats.published == total
        assert wait_until(lambda: recorder.stats().written == total)
    session.close()
    original, replayed = payloads(flight), payloads(again)
    assert set(replayed) == set(original)
    for topic, messages in original.items():
        assert replayed[topic] == messages, topic  # payloads and order, derived ones too
    sources = {t: rows[0][1].metadata[SOURCE] for t, rows in read_channels(again).items()}
    assert {t for t, s in sources.items() if s == BUS} == {
        t for t in original if not t.startswith("foxglove/")
    }


def test_replay_keeps_the_recorded_timing_and_filters_keys(flight, router_endpoint, tmp_path):
    again = tmp_path / "filtered.mcap"
    session = open_session(connect=[router_endpoint])
    wanted = "skybridge/c172/rec/0/*"  # instance 0's events and controls
    with Recorder(session, again, keys=[wanted], foxglove=False):
        stats = replay(session, flight, ReplayConfig(speed=2.0, keys=(wanted,), wait_s=5.0))
    session.close()
    original = read_channels(flight)
    times = [
        m.log_time
        for t, rows in original.items()
        if t.startswith("skybridge/c172/rec/0/")
        for _, _, m in rows
    ]
    recorded_s = (max(times) - min(times)) / 1e9
    assert stats.wall_s == pytest.approx(recorded_s / 2, abs=0.1)
    got = read_channels(again)
    assert set(got) == {"skybridge/c172/rec/0/event", "skybridge/c172/rec/0/ctrl"}
    replayed = sorted(m.log_time for rows in got.values() for _, _, m in rows)
    assert (replayed[-1] - replayed[0]) / 1e9 == pytest.approx(recorded_s / 2, abs=0.1)


def test_inspect_reports_topics_rates_and_episode_outcomes(flight, capsys):
    found = inspect_recording(flight)
    counts = {t.topic: t.messages for t in found.topics}
    assert counts["skybridge/c172/rec/state"] == 54
    assert found.duration_s > 0
    assert found.unknown_keys == ["skybridge/lab/notes", "skybridge/lab/blob"]
    outcomes = [(e.aircraft, e.episode, e.seed, e.steps, e.outcome) for e in found.episodes]
    assert outcomes[:3] == [
        ("c172/rec/0", 1, "7", 20, "time_limit"),
        ("c172/rec/0", 2, "", 20, "time_limit"),
        ("c172/rec/0", 3, "", None, "unfinished"),
    ]
    assert ("c172/rec/1", 4, "3", None, "unfinished") in outcomes
    assert main(["inspect", str(flight), "--json"]) == 0
    printed = json.loads(capsys.readouterr().out)
    assert printed["messages"] == found.messages
    assert main(["inspect", str(flight)]) == 0
    table = capsys.readouterr().out
    assert "time_limit" in table
    assert "skybridge.States" in table


def test_each_instance_publishes_its_states_and_events_in_order(flight):
    # The bridge puts a query's messages after its reply, its instances' states in one States
    # message: the order of each instance's events and states is kept.
    stream = defaultdict(list)
    with flight.open("rb") as f:
        for _, channel, message in make_reader(f).iter_messages(log_time_order=False):
            leaf = channel.topic.rsplit("/", 1)[-1]
            if not channel.topic.startswith("skybridge/c172/rec/"):
                continue
            if leaf == "state":
                for state in decode(message.data, States).states:
                    stream[state.instance].append(("state", state.episode, state.step))
            elif leaf == "event":
                event = decode(message.data, Event)
                stream[event.instance].append((event.kind, event.episode, event.step))
    for messages in stream.values():
        for before, (kind, episode, step), after in zip(
            messages, messages[1:], messages[2:], strict=False
        ):
            if kind == "episode_start":  # then the reset's state
                assert after == ("state", episode, 0)
            if kind == "episode_end":  # after the last step's state
                assert before == ("state", episode, step)
    assert ("episode_end", 1, 20) in stream[0]


def test_plot_writes_a_png(flight, tmp_path, capsys):
    out = tmp_path / "plot.png"
    assert main(["plot", str(flight), "-o", str(out), "--aircraft", "c172/rec/1"]) == 0
    assert out.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert f"plot: {out}" in capsys.readouterr().out
    assert main(["plot", str(flight), "-o", str(out), "--aircraft", "c172/rec/9"]) == 2
    assert "c172/rec/1" in capsys.readouterr().err  # names the aircraft it has


def test_plot_and_recover_report_their_progress_to_the_end(flight, tmp_path, monkeypatch):
    monkeypatch.setattr(plot, "PROGRESS_EVERY", 10)
    heard: list[tuple[int, int]] = []
    plot.read_track(flight, "c172/rec/0", on_progress=lambda *report: heard.append(report))
    states = len(read_channels(flight)["skybridge/c172/rec/state"])
    assert states > 20
    assert [done for done, _ in heard] == [*range(10, states + 1, 10), states]
    assert {total for _, total in heard} == {states}
    heard.clear()
    recover(flight, tmp_path / "copy.mcap", on_progress=lambda *report: heard.append(report))
    size = flight.stat().st_size
    assert heard[-1] == (2 * size, 2 * size)
    assert [done for done, _ in heard] == sorted(done for done, _ in heard)


def torn(flight: Path, tmp_path: Path) -> Path:
    """The flight cut in the middle of its last chunk."""
    with flight.open("rb") as f:
        last = make_reader(f).get_summary().chunk_indexes[-1]
    path = tmp_path / "torn.mcap"
    path.write_bytes(flight.read_bytes()[: last.chunk_start_offset + last.chunk_length // 2])
    return path


@pytest.mark.parametrize("kind", ["torn", "empty", "not-mcap", "missing"])
@pytest.mark.parametrize("command", ["inspect", "plot", "replay"])
def test_bad_files_give_one_clear_line_and_a_nonzero_status(
    flight, tmp_path, capsys, kind, command
):
    path = tmp_path / f"{kind}.mcap"
    if kind == "torn":
        path = torn(flight, tmp_path)
    elif kind == "empty":
        path.write_bytes(b"")
    elif kind == "not-mcap":
        path.write_text("time,altitude\n0,6000\n")
    args = [command, str(path)] + (["--connect", "tcp/127.0.0.1:1"] if command == "replay" else [])
    assert main(args) == 2
    err = capsys.readouterr().err
    expected = {
        "torn": "unfinished MCAP file",
        "empty": "empty file",
        "not-mcap": "not an MCAP file",
        "missing": "no such file",
    }[kind]
    assert expected in err
    assert "Traceback" not in err
    assert len(err.strip().splitlines()) == 1


def test_recover_salvages_a_torn_file_and_reports_the_loss(flight, tmp_path):
    path = torn(flight, tmp_path)
    report = recover(path, tmp_path / "salvaged.mcap")
    assert not report.finished
    assert report.bytes_lost > 0
    assert report.lost_span_ns is not None  # the cut chunk's header survived
    with flight.open("rb") as f:
        last = make_reader(f).get_summary().chunk_indexes[-1]
    before = [
        m.data
        for rows in read_channels(flight).values()
        for _, _, m in rows
        if m.log_time < last.message_start_time
    ]
    salvaged = payloads(tmp_path / "salvaged.mcap")
    assert sorted(b for v in salvaged.values() for b in v) == sorted(before)
    assert report.messages == len(before)
    assert report.lost_span_ns == (last.message_start_time, last.message_end_time)
    # a finished file is copied whole
    whole = recover(flight, tmp_path / "copy.mcap")
    assert whole.finished
    assert whole.bytes_lost == 0
    assert payloads(tmp_path / "copy.mcap") == payloads(flight)


def test_rotation_by_size_and_by_time_gives_finished_files(router_endpoint, tmp_path):
    session = open_session(connect=[router_endpoint])
    key = "skybridge/c172/rot/state"
    by_size = Recorder(session, tmp_path / "size.mcap", rotate_bytes=64 * 1024, flush_s=0.05)
    by_time = Recorder(session, tmp_path / "time.mcap", rotate_s=0.3, flush_s=0.05)
    dropping = Recorder(session, tmp_path / "none.mcap", max_queue=0)
    recorders = (by_size, by_time, dropping)
    for recorder in recorders:
        recorder.start()
    publisher = session.declare_publisher(key)
    for step in range(600):
        noise = os.urandom(300).hex()  # incompressible: the files grow as the bytes come
        publisher.put(
            encode(States("rot", step, [State("rot", 0, 1, step, False, step, {"n": noise})]))
        )
        if step % 50 == 0:
            time.sleep(0.1)
    by_size_stats, by_time_stats, dropped = (recorder.close() for recorder in recorders)
    session.close()
    assert dropped.received == dropped.dropped == 600
    assert dropped.written == 0
    assert by_size_stats.written == by_time_stats.written == 600, (by_size_stats, by_time_stats)
    for recorder in (by_size, by_time):
        assert len(recorder.paths) >= 3, recorder.paths
        assert recorder.paths[0].name.endswith("-000.mcap")
        steps = []
        for path in recorder.paths:
            found = inspect_recording(path)  # finished, or this raises
            assert found.messages > 0
            steps += [json.loads(b)["states"][0]["step"] for b in payloads(path)[key]]
        assert steps == list(range(600))
    assert max(p.stat().st_size for p in by_size.paths) < 64 * 1024 + 64 * 1024


def test_recorder_config_rejects_bad_values():
    with pytest.raises(ValueError, match="flush_s"):
        RecorderConfig(flush_s=2.0)
    with pytest.raises(ValueError, match="key expression"):
        RecorderConfig(keys=("skybridge//x",))
    with pytest.raises(ValueError, match="prefix part"):
        RecorderConfig(prefix="sky*")
    assert RecorderConfig(keys=("a/**", "a/b", "c/*")).expressions == ("a/**", "c/*")


def test_record_output_names_a_file_or_a_folder_for_a_new_file(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    assert recording_path("a/flight.mcap") == Path("a/flight.mcap")
    assert re.fullmatch(r"runs/record-\d{8}-\d{6}\.mcap", str(recording_path(None)))
    (tmp_path / "existing").mkdir()
    for folder in ("existing", "new/"):  # a folder that exists, or one written with a '/'
        path = recording_path(folder)
        assert path.parent == Path(folder)
        assert re.fullmatch(r"record-\d{8}-\d{6}\.mcap", path.name)
