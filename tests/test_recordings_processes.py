"""``skybridge record`` as real processes: kill -9 loses at most the last second, SIGTERM
finishes the file (the Quickstart's ``skybridge up`` recording: tests/test_up.py)."""

from __future__ import annotations

import json
import signal
import subprocess
import sys
import time
from pathlib import Path

from bridge.protocol import State, decode, encode
from bridge.session import open_session
from recordings.inspect import inspect_recording
from sim.cli import main
from tests.bus import stop, wait_until
from tests.test_recordings import payloads

KEY = "skybridge/c172/kill/0/state"
RATE_HZ = 400


def start_recorder(router: str, path: Path) -> subprocess.Popen:
    command = [sys.executable, "-m", "sim.cli", "record", "-o", str(path), "--connect", router]
    return subprocess.Popen(command, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)


def steps_in(path: Path) -> list[int]:
    return [decode(b, State).step for b in payloads(path)[KEY]]


def test_kill_9_loses_at_most_the_last_second_and_sigterm_finishes_the_file(
    router_endpoint, tmp_path, capsys
):
    killed_path, stopped_path = tmp_path / "killed.mcap", tmp_path / "stopped.mcap"
    killed = start_recorder(router_endpoint, killed_path)
    stopped = start_recorder(router_endpoint, stopped_path)
    session = open_session(connect=[router_endpoint])
    try:
        # Each recorder writes its file's header, then subscribes.
        assert wait_until(lambda: killed_path.exists() and stopped_path.exists(), timeout=30)
        publisher = session.declare_publisher(KEY)
        assert wait_until(lambda: publisher.matching_status.matching)
        time.sleep(0.5)  # both subscriptions have reached the router
        sent: list[int] = []  # send time of each step
        kill_at = None
        started = time.monotonic()
        while time.monotonic() - started < 3.5:
            now = time.time_ns()
            step = len(sent)
            publisher.put(encode(State("kill", 0, 1, step, False, now, {"altitude_ft": 6e3})))
            sent.append(now)
            if kill_at is None and time.monotonic() - started >= 3.0:
                kill_at = time.time_ns()
                killed.kill()  # SIGKILL: no chance to finish the file
            time.sleep(1 / RATE_HZ)
        stopped.send_signal(signal.SIGTERM)
        assert stopped.wait(timeout=20) == 0, stopped.stderr.read()
        assert killed.wait(timeout=20) == -signal.SIGKILL
    finally:
        session.close()
        stop(killed)
        stop(stopped)

    # SIGTERM: a finished file with every message sent
    assert inspect_recording(stopped_path).messages > 0
    assert steps_in(stopped_path) == list(range(len(sent)))
    assert "recorded" in stopped.stdout.read()

    # kill -9: unfinished; inspect says so, --recover salvages every message older than 1 s
    assert main(["inspect", str(killed_path)]) == 2
    assert "--recover" in capsys.readouterr().err
    out = tmp_path / "salvaged.mcap"
    assert main(["inspect", "--recover", str(killed_path), "-o", str(out), "--json"]) == 0
    report = json.loads(capsys.readouterr().out)
    assert report["recovered"]["finished"] is False
    older = [step for step, at in enumerate(sent) if at < kill_at - 1_000_000_000]
    assert len(older) > RATE_HZ  # the test means something: over a second of messages
    recovered = steps_in(out)
    assert recovered[: len(older)] == older
    assert report["recovered"]["messages"] == len(recovered)
