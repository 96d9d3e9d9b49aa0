"""``skybridge record`` as real processes: kill -9 loses at most the last second, SIGTERM
finishes the file (the Quickstart's ``skybridge up`` recording: tests/test_up.py); and the
agent's ``--record``, which runs it as a child process."""

from __future__ import annotations

import contextlib
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from bridge.client import RemoteVectorEnv
from bridge.protocol import State, States, decode, encode
from bridge.session import open_session
from recordings.inspect import inspect_recording
from recordings.process import RecorderProcess, RecordingFailed, recording_process
from recordings.reader import MAGIC
from recordings.recorder import LIBRARY
from skybridge.cli import main
from tests.bus import free_endpoint, stop, wait_until
from tests.test_recordings import payloads

KEY = "skybridge/c172/kill/state"
RATE_HZ = 400


def start_recorder(router: str, path: Path) -> subprocess.Popen:
    command = [sys.executable, "-m", "skybridge", "record", "-o", str(path), "--connect", router]
    return subprocess.Popen(command, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)


def steps_in(path: Path) -> list[int]:
    return [decode(b, States).states[0].step for b in payloads(path)[KEY]]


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
            state = State("kill", 0, 1, step, False, now, {"altitude_ft": 6e3})
            publisher.put(encode(States("kill", now, [state])))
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


# -- --record: skybridge record in a child process (recordings.process) -------------------------

PARENT = """
import sys, time
from bridge.session import open_session
from recordings.process import recording_process
router, path = sys.argv[1], sys.argv[2]
session = open_session(connect=[router])
with recording_process(path, session, [f"--connect={router}"], "skybridge") as recorder:
    print(recorder.process.pid, flush=True)
    time.sleep(600)  # killed with -9 before this ends
"""


def test_record_process_records_every_step_and_finishes_the_file(hosted, router_endpoint, tmp_path):
    hosted("child", 2)
    path = tmp_path / "child.mcap"
    envs = RemoteVectorEnv("c172", 2, connect=[router_endpoint], bridges=["child"])
    try:
        envs.reset(seed=3)
        bus = [f"--connect={router_endpoint}"]
        with recording_process(path, envs.bus.session, bus, "skybridge") as recorder:
            assert recorder.process.poll() is None  # it runs beside this process
            time.sleep(0.3)  # the subscription reaches the bridge's session too
            # then at full speed: the last step's states are still on their way at the end
            for _ in range(40):
                envs.step(np.zeros((2, 4)))
        summary = recorder.close()  # closed by the block; the same summary again
    finally:
        envs.close()
    assert recorder.process.returncode == 0
    assert summary.path == path
    assert summary.dropped == 0
    found = payloads(path)  # a finished file: the reader needs its summary and index
    states = [s for b in found["skybridge/c172/child/state"] for s in decode(b, States).states]
    for i in range(2):
        steps = [s.step for s in states if s.instance == i]
        assert steps == list(range(1, 41))  # every step flown inside the block, in order
    assert summary.written + summary.derived == sum(len(rows) for rows in found.values())


def exited(pid: int) -> bool:
    """Gone, or a zombie: an orphan is reaped by whoever adopts it, if anyone does."""
    try:
        return Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0] == "Z"
    except FileNotFoundError:
        return True


def test_record_process_stops_with_its_parent_and_leaves_a_finished_file(router_endpoint, tmp_path):
    path = tmp_path / "orphan.mcap"
    parent = subprocess.Popen(
        [sys.executable, "-c", PARENT, router_endpoint, str(path)],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    try:
        child = int(parent.stdout.readline())
        parent.kill()  # kill -9: the command never leaves its block
        parent.wait(timeout=10)
        assert wait_until(lambda: exited(child), timeout=15)
    finally:
        stop(parent)
    # Finished, so no --recover needed: the closing magic is written and the summary reads.
    assert path.read_bytes()[-len(MAGIC) :] == MAGIC
    inspection = inspect_recording(path)
    assert inspection.library == LIBRARY
    assert inspection.messages == 0  # nothing was published on that bus


def test_record_process_errors_are_clear(router_endpoint, tmp_path):
    session = open_session(connect=[router_endpoint])
    try:
        with pytest.raises(RecordingFailed, match=r"the recorder exited: .*error"):
            RecorderProcess(
                "/proc/no/such.mcap", session, [f"--connect={router_endpoint}"], "skybridge"
            )
        nowhere = free_endpoint()  # no router: the recorder never reaches this session
        with pytest.raises(RecordingFailed, match="did not reach this command's bus within 2 s"):
            RecorderProcess(tmp_path / "x.mcap", session, [f"--connect={nowhere}"], "skybridge", 2)
    finally:
        session.close()


def test_train_record_in_process_records_every_update(tmp_path):
    endpoint = free_endpoint()  # train hosts a router here for its recorder
    path = tmp_path / "train.mcap"
    argv = ["agent", "train", "--sim", "c172", "--algo", "ppo", "--num-envs", "2"]
    argv += ["--steps", "256", "--run-dir", str(tmp_path / "run"), "--quiet"]
    assert main([*argv, "--record", str(path), "--connect", endpoint]) == 0
    metrics = [json.loads(b) for b in payloads(path)["skybridge/agent/trainer/metrics"]]
    assert [m["update"] for m in metrics] == [1, 2]


def test_a_recorder_that_dies_is_reported_when_the_command_ends(tmp_path):
    path, run_dir = tmp_path / "died.mcap", tmp_path / "run"
    command = [sys.executable, "-m", "skybridge", "agent", "train", "--sim", "c172", "--quiet"]
    command += ["--algo", "ppo", "--num-envs", "2", "--steps", "4096", "--run-dir", str(run_dir)]
    command += ["--record", str(path), "--connect", free_endpoint()]
    train = subprocess.Popen(command, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        said = train.stderr.readline()  # "training ppo on c172 ...": recording has started
        assert said.startswith("training "), said
        os.kill(recorders_of(path)[0], signal.SIGKILL)
        _, err = train.communicate(timeout=120)
    finally:
        stop(train)
    assert train.returncode == 1, err
    assert "error: --record: the recorder failed (exit status -9)" in " ".join(err.split())
    assert (run_dir / "checkpoint.pt").is_file()  # the training itself finished and was saved


def recorders_of(path: Path) -> list[int]:
    """The pids of the ``skybridge record`` processes writing ``path``."""
    pids = []
    for proc in Path("/proc").glob("[0-9]*"):
        with contextlib.suppress(OSError):
            argv = (proc / "cmdline").read_bytes().split(b"\0")
            if b"record" in argv and str(path).encode() in argv:
                pids.append(int(proc.name))
    return pids
