"""Bridges as separate processes: spanning several, and losing one to kill -9."""

from __future__ import annotations

import os
import signal
import time

import gymnasium as gym
import numpy as np
import pytest

import sim
from bridge.bus import BridgeLost
from bridge.client import RemoteVectorEnv
from tests.bus import start_bridge_process, stop

CRUISE = np.array([0.0, 0.0, 0.0, 0.5], dtype=np.float32)


@pytest.fixture
def processes():
    started = []

    def start(router: str, name: str, count: int):
        process = start_bridge_process(router, name, count)
        started.append(process)
        return process

    yield start
    for process in started:
        stop(process)


def test_one_vector_env_spans_two_bridge_processes(router_endpoint, processes):
    processes(router_endpoint, "span-a", 2)
    processes(router_endpoint, "span-b", 3)
    remote = RemoteVectorEnv(
        "c172", 4, connect=[router_endpoint], bridges=["span-a", "span-b"], discover_timeout=30
    )
    assert remote.bridges == ["span-a", "span-b"]
    steps_as_the_local_env(remote, seed=2, steps=20)
    remote.close()


def steps_as_the_local_env(remote: RemoteVectorEnv, seed: int, steps: int) -> None:
    """``remote`` resets and cruises ``steps`` steps bit for bit as the local vector env."""
    local = gym.make_vec(sim.C172_ENV_ID, remote.num_envs, vectorization_mode="sync")
    np.testing.assert_array_equal(remote.reset(seed=seed)[0], local.reset(seed=seed)[0])
    actions = np.tile(CRUISE, (remote.num_envs, 1))
    for _ in range(steps):
        np.testing.assert_array_equal(remote.step(actions)[0], local.step(actions)[0])
    local.close()


def test_kill_9_of_a_bridge_raises_bridge_lost_within_a_second(router_endpoint, processes):
    process = processes(router_endpoint, "doomed", 2)
    env = RemoteVectorEnv(
        "c172", 2, connect=[router_endpoint], bridges=["doomed"], discover_timeout=30
    )
    env.reset(seed=0)
    env.step(np.tile(CRUISE, (2, 1)))
    killed_at = time.monotonic()
    os.kill(process.pid, signal.SIGKILL)
    lost = None
    for _ in range(1000):  # keeps stepping until the loss shows
        try:
            env.step(np.tile(CRUISE, (2, 1)))
        except BridgeLost as exc:
            lost = exc
            break
    assert lost is not None
    assert lost.bridge == "doomed"
    assert time.monotonic() - killed_at < 1.0
    with pytest.raises(BridgeLost):
        env.step(np.tile(CRUISE, (2, 1)))
    env.close()


def test_wait_true_carries_on_when_the_bridge_comes_back(router_endpoint, processes):
    first = processes(router_endpoint, "phoenix", 2)
    env = RemoteVectorEnv(
        "c172",
        2,
        connect=[router_endpoint],
        bridges=["phoenix"],
        wait=True,
        wait_timeout=60,
        discover_timeout=30,
    )
    env.reset(seed=0)
    before, *_ = env.step(np.tile(CRUISE, (2, 1)))
    os.kill(first.pid, signal.SIGKILL)
    first.wait()
    processes(router_endpoint, "phoenix", 2)
    obs, rewards, terminated, truncated, infos = env.step(np.tile(CRUISE, (2, 1)))
    assert truncated.all()
    assert not terminated.any()
    assert infos["bridge_restarted"].all()
    np.testing.assert_array_equal(obs, before)  # the last observation the lost episode had
    obs, rewards, terminated, truncated, _ = env.step(np.tile(CRUISE, (2, 1)))  # autoreset
    assert not (terminated | truncated).any()
    assert rewards.tolist() == [0.0, 0.0]
    env.step(np.tile(CRUISE, (2, 1)))
    env.close()


def children_of(pid: int) -> list[int]:
    """The processes whose parent is ``pid`` (from /proc)."""
    found = []
    for entry in os.listdir("/proc"):
        if entry.isdigit():
            try:
                with open(f"/proc/{entry}/stat") as stat:
                    fields = stat.read().rsplit(")", 1)[1].split()
            except OSError:
                continue
            if int(fields[1]) == pid:
                found.append(int(entry))
    return found


def test_workers_spread_the_instances_over_processes_that_step_as_the_local_env(router_endpoint):
    parent = start_bridge_process(router_endpoint, "crew", 3, "--workers", "2")
    try:
        remote = RemoteVectorEnv(
            "c172", 3, connect=[router_endpoint], bridges=["crew-0", "crew-1"], discover_timeout=60
        )
        assert [remote.bus.info(bridge).count for bridge in remote.bridges] == [2, 1]
        assert len(children_of(parent.pid)) == 2
        steps_as_the_local_env(remote, seed=5, steps=10)
        remote.close()
        workers = children_of(parent.pid)
        parent.send_signal(signal.SIGTERM)
        _, err = parent.communicate(timeout=30)
        assert parent.returncode == 0, err.decode()
        for pid in workers:  # stopped and reaped with the parent
            with pytest.raises(ProcessLookupError):
                os.kill(pid, 0)
    finally:
        stop(parent)


def test_a_worker_killed_stops_the_others_and_fails_the_bridge_command(router_endpoint):
    parent = start_bridge_process(router_endpoint, "frail", 2, "--workers", "2")
    try:
        remote = RemoteVectorEnv(
            "c172", 2, connect=[router_endpoint], bridges=["frail-0", "frail-1"],
            discover_timeout=60,
        )  # fmt: skip
        remote.close()
        victim, survivor = sorted(children_of(parent.pid))
        os.kill(victim, signal.SIGKILL)
        _, err = parent.communicate(timeout=30)
        assert parent.returncode == 1
        assert "ended (exit -9); stopping the rest" in err.decode()
        with pytest.raises(ProcessLookupError):
            os.kill(survivor, 0)
    finally:
        stop(parent)


def test_bridge_command_rejects_bad_input_clearly(router_endpoint):
    for args, message in (
        (["--sim", "zeppelin"], "unknown sim"),
        (["--count", "0"], "count"),
        (["--sim", "c172:loop"], "variant"),
        (["--workers", "0"], "--workers"),
        (["--workers", "2"], "--workers must be 1..--count (1)"),
        (["--workers", "2", "--count", "2", "--sim", "zeppelin"], "unknown sim"),
    ):
        process = start_bridge_process(router_endpoint, "bad", 1, *args)
        _, err = process.communicate(timeout=60)
        assert process.returncode == 2
        assert message in err.decode()
        assert "Traceback" not in err.decode()


def test_router_command_reports_a_busy_or_bad_endpoint(router_endpoint):
    import subprocess
    import sys

    for endpoint, message in (
        (router_endpoint, "Address already in use"),
        ("nonsense", "Endpoints must be"),
    ):
        result = subprocess.run(
            [sys.executable, "-m", "skybridge", "router", "--listen", endpoint],
            capture_output=True,
            text=True,
            timeout=60,
            check=False,
        )
        assert result.returncode == 2
        assert message in " ".join(result.stderr.split())
        assert "Traceback" not in result.stderr
