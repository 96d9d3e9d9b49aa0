"""Scale-out: three bridges on three hosts (network namespaces with their own addresses, or
loopback processes where namespaces cannot be made), one router, one trainer spanning them."""

from __future__ import annotations

import contextlib
import os
import subprocess
import sys
import threading

import gymnasium as gym
import numpy as np

import sim
from bench.hosts import simulated_hosts
from bridge.client import RemoteVectorEnv
from bridge.protocol import DEFAULT_PREFIX, Diagnostics, Keys, decode
from bridge.session import open_session
from tests.bus import free_endpoint, stop

BRIDGES = ["host-1", "host-2", "host-3"]
PER_BRIDGE = 2
CRUISE = np.array([0.0, 0.0, 0.0, 0.5], dtype=np.float32)


def served_queries(session, bridges: list[str]) -> dict[str, int]:
    """Each bridge's ``served_queries`` from its next diagnostics publication."""
    seen: dict[str, int] = {}
    done = threading.Event()

    def on_sample(sample) -> None:
        message = decode(sample.payload.to_bytes(), Diagnostics)
        seen.setdefault(message.bridge, message.served_queries)
        if len(seen) == len(bridges):
            done.set()

    keys = [Keys("c172", bridge, DEFAULT_PREFIX).verb("diagnostics") for bridge in bridges]
    subscribers = [session.declare_subscriber(key, on_sample) for key in keys]
    try:
        assert done.wait(10), f"diagnostics seen from {sorted(seen)} only"
    finally:
        for subscriber in subscribers:
            subscriber.undeclare()
    return seen


def test_one_trainer_spans_three_bridges_on_three_hosts(tmp_path):
    with simulated_hosts(3) as hosts, contextlib.ExitStack() as stack:
        print(f"\nscale-out test on {hosts.description}")
        port = int(free_endpoint().rsplit(":", 1)[1])
        router = open_session("router", connect=[], listen=hosts.router_endpoints(port))
        stack.callback(router.close)
        processes = []
        for host, name in zip(hosts.hosts, BRIDGES, strict=True):
            command = host.bridge_command(port, name, PER_BRIDGE)
            processes.append(subprocess.Popen(command, stderr=subprocess.PIPE))
            stack.callback(stop, processes[-1])

        connect = [f"tcp/127.0.0.1:{port}"]
        remote = RemoteVectorEnv("c172", 3 * PER_BRIDGE, connect=connect, discover_timeout=60)
        stack.callback(remote.close)
        assert remote.bridges == BRIDGES
        if hosts.isolated:  # each bridge really runs in its own namespace, none in ours
            spaces = {os.readlink(f"/proc/{p.pid}/ns/net") for p in processes}
            assert len(spaces) == 3
            assert os.readlink("/proc/self/ns/net") not in spaces
        local = gym.make_vec(sim.C172_ENV_ID, 3 * PER_BRIDGE, vectorization_mode="sync")
        stack.callback(local.close)
        np.testing.assert_array_equal(remote.reset(seed=5)[0], local.reset(seed=5)[0])
        actions = np.tile(CRUISE, (3 * PER_BRIDGE, 1))
        for _ in range(10):
            np.testing.assert_array_equal(remote.step(actions)[0], local.step(actions)[0])
        before = served_queries(remote.bus.session, BRIDGES)

        steps = 3 * PER_BRIDGE * 64  # one PPO update
        trained = subprocess.run(
            [sys.executable, "-m", "skybridge", "agent", "train", "--remote", "--quiet",
             "--num-envs", str(3 * PER_BRIDGE), "--steps", str(steps),
             "--run-dir", str(tmp_path / "run"), "--connect", connect[0]],
            capture_output=True, text=True, timeout=120, check=False,
        )  # fmt: skip
        assert trained.returncode == 0, trained.stderr
        assert (tmp_path / "run" / "policy.pt").is_file()
        after = served_queries(remote.bus.session, BRIDGES)
        for bridge in BRIDGES:  # the trainer stepped every bridge through its episodes
            assert after[bridge] - before[bridge] >= 64, (bridge, before, after)


def test_hosts_are_removed_afterwards_and_loopback_is_the_fallback():
    with simulated_hosts(2) as hosts:
        namespaces = [host.namespace for host in hosts.hosts]
    listed = subprocess.run(["ip", "netns", "list"], capture_output=True, text=True, check=False)
    assert not any(name and name in listed.stdout for name in namespaces)
    with simulated_hosts(2, loopback=True) as hosts:
        assert not hosts.isolated
        assert [host.address for host in hosts.hosts] == ["127.0.0.1", "127.0.0.1"]
        assert hosts.router_endpoints(7000) == ["tcp/127.0.0.1:7000"]
        assert "loopback asked for" in hosts.description
        assert hosts.hosts[0].bridge_command(7000, "b", 1)[:3] == [
            sys.executable,
            "-m",
            "skybridge",
        ]
