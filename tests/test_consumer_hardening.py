"""No message stops a consumer of the bus (issue 22): the recorder keeps what came and keeps
recording, a recorder that cannot write says so, and a damaged recording is salvaged chunk by
chunk. Real Zenoh sessions on loopback, real MCAP files, the real ``skybridge`` commands."""

from __future__ import annotations

import dataclasses
import io
import shutil
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest
from mcap.reader import make_reader
from rich.console import Console

from bridge.health import alive_tokens
from bridge.protocol import State, States, encode
from bridge.server import Bridge
from bridge.session import open_session
from bridge.sims import SIMS
from recordings.inspect import recover
from recordings.reader import MAGIC, RecordingError, iter_messages, open_recording
from recordings.recorder import Recorder
from sim.c172 import C172Env
from skybridge.bridge import serve
from skybridge.cli import main
from skybridge.console import EXIT_FAILED
from tests.bus import wait_until
from tests.test_recordings import payloads, read_channels

STATE_KEY = "skybridge/c172/hard/state"
DEEP = b'{"a":' * 3000 + b"1" + b"}" * 3000


def valid_states(step: int) -> bytes:
    state = State(
        bridge="hard", instance=0, episode=1, step=step, paused=False, stamp_ns=step,
        telemetry={"latitude_deg": 47.4, "longitude_deg": -122.3, "altitude_ft": 6000.0},
    )  # fmt: skip
    return encode(States(bridge="hard", stamp_ns=step, states=[state]))


# What an attacker put on the state key: each passed no schema but crashed or stalled a consumer.
BAD_STATES = [
    b'{"bridge": "hard", "stamp_ns": 1, "states": [{"bridge": "hard", "instance": 0, '
    b'"episode": 1, "step": 1, "paused": false, "stamp_ns": 1, '
    b'"telemetry": {"latitude_deg": 1e308}}]}',
    b'{"bridge": "hard", "stamp_ns": 1, "states": [{"bridge": "hard", "instance": 0, '
    b'"episode": 1, "step": 1, "paused": false, "stamp_ns": 1, "telemetry": {"deep": '
    + b"[" * 3000
    + b"]" * 3000
    + b"}}]}",
    DEEP,
    b'{"bridge": "hard", "stamp_ns": 1' + b"0" * 400 + b', "states": []}',
    bytes(range(256)),
]


def test_the_recorder_keeps_bad_messages_raw_and_goes_on_recording(router_endpoint, tmp_path):
    path = tmp_path / "hard.mcap"
    session = open_session(connect=[router_endpoint])
    try:
        with Recorder(session, path) as recorder:
            publisher = session.declare_publisher(STATE_KEY)
            assert wait_until(lambda: publisher.matching_status.matching)
            publisher.put(valid_states(1))
            for payload in BAD_STATES:
                publisher.put(payload)
            for step in range(2, 12):
                publisher.put(valid_states(step))
            assert wait_until(lambda: recorder.stats().written == 2 + len(BAD_STATES) + 9)
            assert recorder.problem() is None
            publisher.undeclare()
        stats = recorder.stats()
    finally:
        session.close()
    assert stats.error == ""
    assert stats.dropped == 0
    assert stats.invalid == len(BAD_STATES)
    recorded = payloads(path)[STATE_KEY]
    assert recorded == [valid_states(1), *BAD_STATES, *(valid_states(s) for s in range(2, 12))]
    assert "foxglove/c172/hard/0/scene" in payloads(path)  # derived from the valid ones


def test_a_recorder_that_cannot_write_withdraws_its_token_and_exits_non_zero(
    router_endpoint, tmp_path
):
    folder = tmp_path / "gone"
    folder.mkdir()
    token = "skybridge/service/recorder/doomed"
    command = [sys.executable, "-m", "skybridge", "record", "-o", str(folder / "r.mcap")]
    command += ["--rotate-s", "0.5", "--name", "doomed", "--connect", router_endpoint]
    process = subprocess.Popen(command, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    session = open_session(connect=[router_endpoint])
    try:
        assert alive_tokens(session, token, timeout=20.0) == [token]
        shutil.rmtree(folder)  # its next file cannot be created
        deadline = time.monotonic() + 20.0
        while process.poll() is None and time.monotonic() < deadline:
            session.put("skybridge/lab/notes", b'{"text": "still here"}')
            time.sleep(0.02)
        assert process.poll() == 1
        assert alive_tokens(session, token, timeout=1.0) == []
    finally:
        if process.poll() is None:
            process.kill()
        _, err = process.communicate(timeout=10)
        session.close()
    assert "error: the recorder failed: FileNotFoundError" in " ".join(err.split())


class FailingFlight(C172Env):
    """A real C172 whose flight dynamics give out after a few steps, as a diverged FDM would."""

    def __init__(self, variant: str, steps: int) -> None:
        super().__init__(variant)
        self.left = steps

    def step(self, action):
        self.left -= 1
        if self.left < 0:
            raise RuntimeError("the flight dynamics diverged")
        return super().step(action)


def test_a_bridge_that_stops_serving_withdraws_its_tokens_and_exits_non_zero(router_endpoint):
    spec = dataclasses.replace(SIMS["c172"], make=lambda variant: FailingFlight(variant, 20))
    session, probe = (
        open_session(connect=[router_endpoint]),
        open_session(connect=[router_endpoint]),
    )
    bridge = Bridge(session, spec, "hold", 1, "failing", "skybridge", speed=4.0)
    errors = Console(file=io.StringIO(), width=200)
    try:
        bridge.start()
        assert alive_tokens(probe, "skybridge/c172/failing", timeout=5.0)
        assert serve(bridge, threading.Event(), errors) == EXIT_FAILED  # within a second or so
        assert alive_tokens(probe, "skybridge/c172/failing/**", timeout=1.0) == []
    finally:
        bridge.close()
        session.close()
        probe.close()
    assert "realtime thread stopped: RuntimeError: the flight dynamics diverged" in (
        errors.file.getvalue()
    )


@pytest.fixture(scope="module")
def chunked(router_endpoint, tmp_path_factory) -> Path:
    """A finished recording of 600 States in many small chunks."""
    path = tmp_path_factory.mktemp("chunked") / "chunked.mcap"
    session = open_session(connect=[router_endpoint])
    try:
        with Recorder(session, path, chunk_bytes=4096, foxglove=False) as recorder:
            publisher = session.declare_publisher(STATE_KEY)
            assert wait_until(lambda: publisher.matching_status.matching)
            for step in range(600):
                publisher.put(valid_states(step))
            assert wait_until(lambda: recorder.stats().written == 600)
            publisher.undeclare()
    finally:
        session.close()
    return path


def chunk_indexes(path: Path) -> list:
    with path.open("rb") as f:
        return list(make_reader(f).get_summary().chunk_indexes)


# Where a byte is flipped in the third chunk record (opcode 1 byte, length 8, start and end
# times 8 each, uncompressed size 8, CRC 4, then the compression and the records): in its
# compressed records or its CRC, the chunk is damaged; in its start time or in its size (made
# larger: zstd takes it as a bound), its records are still whole and nothing is lost.
FLIPS = {"data-early": 0.3, "data-middle": 0.5, "data-late": 0.9, "crc": 33}
INTACT = {"start-time": 10, "size": 26}


def flipped(path: Path, tmp_path: Path, place: float | int) -> tuple[Path, object]:
    bad = chunk_indexes(path)[2]
    offset = bad.chunk_start_offset + (
        int(bad.chunk_length * place) if isinstance(place, float) else place
    )
    data = bytearray(path.read_bytes())
    data[offset] ^= 0xFF
    damaged = tmp_path / "damaged.mcap"
    damaged.write_bytes(bytes(data))
    return damaged, bad


@pytest.mark.parametrize("where", FLIPS)
def test_recover_skips_a_damaged_chunk_and_keeps_every_other(chunked, tmp_path, capsys, where):
    assert len(chunk_indexes(chunked)) >= 5
    damaged, bad = flipped(chunked, tmp_path, FLIPS[where])

    # Reading its messages (plot, replay) is refused in one line that names the fix.
    with (
        pytest.raises(RecordingError, match="skybridge inspect --recover"),
        open_recording(damaged) as reader,
    ):
        list(iter_messages(reader))

    out = tmp_path / "salvaged.mcap"
    assert main(["inspect", "--recover", str(damaged), "-o", str(out)]) == 0
    assert "skipped 1 damaged chunks" in capsys.readouterr().out
    assert out.read_bytes()[-len(MAGIC) :] == MAGIC  # finished
    report = recover(damaged, tmp_path / "again.mcap")
    assert not report.finished
    assert report.reason == ""  # read to the end: every chunk after the damaged one is kept
    assert report.damaged_chunks == [(bad.message_start_time, bad.message_end_time)]
    kept = payloads(out)[STATE_KEY]
    assert len(kept) == report.messages
    # Exactly the damaged chunk's messages are gone: those logged over its span.
    every = read_channels(chunked)[STATE_KEY]
    span = range(bad.message_start_time, bad.message_end_time + 1)
    lost = [m.data for _, _, m in every if m.log_time in span]
    assert 0 < len(lost) < 100
    assert kept == [m.data for _, _, m in every if m.log_time not in span]


@pytest.mark.parametrize("where", INTACT)
def test_a_flip_that_leaves_the_records_whole_loses_nothing(chunked, tmp_path, where):
    damaged, _ = flipped(chunked, tmp_path, INTACT[where])
    report = recover(damaged, tmp_path / "salvaged.mcap")
    assert report.damaged_chunks == []
    assert report.messages == 600
    assert payloads(tmp_path / "salvaged.mcap")[STATE_KEY] == [valid_states(s) for s in range(600)]
