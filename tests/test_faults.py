"""kill -9 during training, as real processes: of a bridge (the trainer notices within a second,
waits for it and keeps an exact step count) and of the trainer (``--resume`` continues from the
last checkpoint exactly)."""

from __future__ import annotations

import os
import queue
import re
import shutil
import signal
import subprocess
import sys
import threading
import time

import numpy as np
import torch

from agent.networks import ActorCritic, NetworkConfig
from agent.normalization import RunningNormalizer
from agent.onpolicy import OnPolicyConfig, RolloutCollector
from agent.trainer import load_checkpoint
from bridge.client import RemoteVectorEnv
from bridge.protocol import Keys, State
from bridge.session import open_session
from tests.bus import start_bridge_process, stop, subscribe_states, wait_until
from tests.test_agent_service import skybridge

TRAIN_FAST = ["--set", "n_steps=16", "--set", "minibatch_size=16", "--set", "epochs=1"]


class Lines:
    """A process's stderr read line by line in a thread, each line with its arrival time."""

    def __init__(self, process: subprocess.Popen) -> None:
        self.lines: queue.SimpleQueue[tuple[float, str]] = queue.SimpleQueue()
        self.seen: list[str] = []
        self._thread = threading.Thread(target=self._read, args=(process,), daemon=True)
        self._thread.start()

    def _read(self, process: subprocess.Popen) -> None:
        for line in process.stderr:
            self.lines.put((time.monotonic(), line))

    def wait_for(self, pattern: str, timeout: float) -> tuple[float, re.Match]:
        """The arrival time and match of the first line from now on matching ``pattern``."""
        deadline = time.monotonic() + timeout
        while (left := deadline - time.monotonic()) > 0:
            try:
                at, line = self.lines.get(timeout=left)
            except queue.Empty:
                break
            self.seen.append(line)
            if match := re.search(pattern, line):
                return at, match
        raise AssertionError(f"no line matching {pattern!r} within {timeout} s: {self.seen}")

    def rest(self) -> str:
        self._thread.join(timeout=10)
        while not self.lines.empty():
            self.seen.append(self.lines.get()[1])
        return "".join(self.seen)


def test_kill_9_of_a_bridge_during_training_is_waited_out_with_an_exact_step_count(
    router_endpoint, tmp_path
):
    num_envs, batch, updates = 4, 4 * 16, 24
    steps = batch * updates
    run_dir = tmp_path / "run"
    bridges = {name: start_bridge_process(router_endpoint, name, 2) for name in ("kt-a", "kt-b")}
    session = open_session(connect=[router_endpoint])
    survivor_states: list[State] = []
    subscriber = subscribe_states(session, Keys("c172", "kt-b"), 0, survivor_states.append)
    trainer = subprocess.Popen(
        skybridge(
            "agent",
            "train",
            "--remote",
            "--steps",
            str(steps),
            "--num-envs",
            str(num_envs),
            *TRAIN_FAST,
            "--checkpoint-every",
            "1",
            "--run-dir",
            str(run_dir),
            "--quiet",
            "--connect",
            router_endpoint,
        ),
        stdout=subprocess.DEVNULL,
        stderr=subprocess.PIPE,
        text=True,
    )
    output = Lines(trainer)
    try:
        checkpoint = run_dir / "checkpoint.pt"
        assert wait_until(checkpoint.is_file, timeout=90), output.rest()
        killed_at = time.monotonic()
        os.kill(bridges["kt-a"].pid, signal.SIGKILL)
        noticed_at, lost = output.wait_for(
            r"bridge kt-a lost in update (\d+) \(global step ([\d,]+)\); waiting", timeout=30
        )
        delay = noticed_at - killed_at
        print(f"\nkill -9 of bridge kt-a noticed by the trainer after {delay:.3f} s: {lost[0]}")
        assert delay < 1.0, lost[0]
        update, global_step = int(lost[1]), int(lost[2].replace(",", ""))
        assert global_step == (update - 1) * batch < steps
        # Waiting: the trainer is stalled and its last checkpoint loads.
        time.sleep(0.5)
        waiting = load_checkpoint(checkpoint)
        assert waiting["global_step"] == waiting["updates"] * batch == global_step
        assert bridges["kt-a"].wait(timeout=10) == -signal.SIGKILL
        bridges["kt-a"] = start_bridge_process(router_endpoint, "kt-a", 2)
        output.wait_for(r"bridge kt-a is back; carrying on", timeout=90)
        assert trainer.wait(timeout=120) == 0, output.rest()
    finally:
        stop(trainer)
        subscriber.undeclare()
        session.close()
        for process in bridges.values():
            stop(process)
    text = output.rest()
    assert "Traceback" not in text, text
    final = load_checkpoint(checkpoint)
    assert (final["global_step"], final["updates"]) == (steps, updates)
    assert [r["global_step"] for r in final["history"]] == [batch * u for u in range(1, 25)]
    assert (run_dir / "policy.pt").is_file()
    # Every vector step reached the surviving bridge once: one state of its instance 0 for
    # the first reset and one per step (the cut step included), none lost, none repeated.
    assert len(survivor_states) == 1 + steps // num_envs
    assert [s.stamp_ns for s in survivor_states] == sorted(s.stamp_ns for s in survivor_states)


def test_kill_9_of_the_trainer_resumes_from_the_last_checkpoint_exactly(router_endpoint, tmp_path):
    seed = 2026_12_14
    delay = float(np.random.default_rng(seed).uniform(0.0, 2.0))
    killed_dir, copy_dir = tmp_path / "killed", tmp_path / "copy"
    common = [
        "--num-envs",
        "2",
        *TRAIN_FAST,
        "--sim",
        "c172:hold",
        "--quiet",
        "--connect",
        router_endpoint,
    ]
    # In-process envs: their episodes are reset from the run's seed and update count, so a
    # resumed run is a pure function of the checkpoint.
    trainer = subprocess.Popen(
        skybridge(
            "agent",
            "train",
            "--steps",
            "100000000",
            "--checkpoint-every",
            "1",
            "--run-dir",
            str(killed_dir),
            *common,
        ),
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
    )
    try:
        assert wait_until((killed_dir / "checkpoint.pt").is_file, timeout=90)
        time.sleep(delay)  # a checkpoint is written every update: this may hit one
        trainer.kill()
        assert trainer.wait(timeout=10) == -signal.SIGKILL
    finally:
        stop(trainer)
    torn = sorted(p.name for p in killed_dir.glob(".checkpoint.pt.*"))
    print(
        f"\nkilled the trainer {delay:.3f} s after its first checkpoint (seed {seed}); "
        f"unfinished checkpoint writes left: {torn}"
    )
    checkpoint = load_checkpoint(killed_dir / "checkpoint.pt")  # the file on disk loads
    assert checkpoint["global_step"] == checkpoint["updates"] * 32 > 0
    copy_dir.mkdir()
    shutil.copy(killed_dir / "checkpoint.pt", copy_dir / "checkpoint.pt")
    budget = checkpoint["global_step"] + 4 * 32
    resumes = [
        subprocess.Popen(
            skybridge(
                "agent",
                "train",
                "--resume",
                "--steps",
                str(budget),
                "--run-dir",
                str(run_dir),
                *common,
            ),
            stdout=subprocess.DEVNULL,
            stderr=subprocess.PIPE,
            text=True,
        )
        for run_dir in (killed_dir, copy_dir)
    ]
    try:
        errors = [process.communicate(timeout=120)[1] for process in resumes]
    finally:
        for process in resumes:
            stop(process)
    finals = []
    for process, error, run_dir in zip(resumes, errors, (killed_dir, copy_dir), strict=True):
        assert process.returncode == 0, error
        assert f"from step {checkpoint['global_step']:,} to {budget:,}" in " ".join(error.split())
        final = load_checkpoint(run_dir / "checkpoint.pt")
        assert (final["global_step"], final["updates"]) == (budget, budget // 32)
        assert final["history"][: len(checkpoint["history"])] == checkpoint["history"]
        finals.append(final)
    resumed, from_copy = finals
    assert resumed["model"].keys() == from_copy["model"].keys()
    for name, weights in resumed["model"].items():
        assert torch.equal(weights, from_copy["model"][name]), name
    assert not torch.equal(
        resumed["model"]["actor.mean.weight"], checkpoint["model"]["actor.mean.weight"]
    )
    assert resumed["normalizer"].keys() == from_copy["normalizer"].keys()
    for name, value in resumed["normalizer"].items():
        assert torch.equal(value, from_copy["normalizer"][name]), name
    assert [r["losses"] for r in resumed["history"]] == [r["losses"] for r in from_copy["history"]]


def test_a_step_cut_by_a_lost_bridge_is_masked_and_its_episodes_are_not_counted(
    router_endpoint, hosted
):
    bridges = {name: hosted(name, 2, episode_s=600.0) for name in ("cut-a", "cut-b")}
    # (600 s episodes: none ends by itself in this test)
    envs = RemoteVectorEnv(
        "c172",
        4,
        connect=[router_endpoint],
        bridges=["cut-a", "cut-b"],
        wait=True,
        wait_timeout=30,
        discover_timeout=30,
    )
    obs_dim = envs.single_observation_space.shape[0]
    model = ActorCritic(obs_dim, 4, NetworkConfig())
    config = OnPolicyConfig(num_envs=4, n_steps=8)
    collector = RolloutCollector(envs, model, RunningNormalizer((obs_dim,)), config, seed=3)
    steps, back = [0], threading.Event()

    def lose_cut_a_after_the_third_step() -> None:
        steps[0] += 1
        if steps[0] == 3:
            bridges["cut-a"].close()  # leaves the bus at once, as a killed process does
            restart = threading.Timer(
                0.3, lambda: (hosted("cut-a", 2, episode_s=600.0), back.set())
            )
            restart.start()

    try:
        rollout, stats = collector.collect(lose_cut_a_after_the_third_step)
    finally:
        envs.close()
    assert back.is_set()
    valid = rollout.valid.numpy()
    # Rows 0-1 are cut-a's: step 3 was cut (no transition), step 4 reset them.
    assert valid[:, :2].tolist() == [[True, True]] * 3 + [[False, False]] * 2 + [[True, True]] * 3
    assert valid[:, 2:].all()  # cut-b carried on untouched
    assert stats.summary()["episodes"] == 0  # the cut episodes are no finished episodes


WRITE_FOREVER = """
import sys, torch
from agent.save_util import atomic_save
from agent.trainer import CHECKPOINT_FORMAT
weights = torch.randn(8_000_000)  # 32 MB: nearly all the time goes into writing
for written in range(1_000_000):
    atomic_save({"format": CHECKPOINT_FORMAT, "written": written, "weights": weights}, sys.argv[1])
    print(written, flush=True)
"""


def test_a_checkpoint_write_killed_at_random_moments_leaves_a_file_that_loads(tmp_path):
    seed = 2026_12_15
    rng = np.random.default_rng(seed)
    path = tmp_path / "checkpoint.pt"
    mid_write = kills = 0
    # At least 3 kills at random moments; more (up to 10) until one has landed inside a write,
    # which nearly every kill does, but a loaded machine may put a few between two writes.
    while kills < 3 or (not mid_write and kills < 10):
        kill, kills = kills, kills + 1
        writer = subprocess.Popen(
            [sys.executable, "-c", WRITE_FOREVER, str(path)],
            stdout=subprocess.PIPE,
            text=True,
        )
        try:
            assert writer.stdout.readline().strip() == "0"  # one whole file is on disk
            time.sleep(float(rng.uniform(0.0, 0.5)))
            writer.kill()
            assert writer.wait(timeout=10) == -signal.SIGKILL
            acknowledged = int([0, *writer.stdout.read().split()][-1])  # the last one printed
        finally:
            stop(writer)
        torn = list(tmp_path.glob(".checkpoint.pt.*"))
        mid_write += bool(torn)
        for leftover in torn:
            leftover.unlink()
        state = load_checkpoint(path)  # the old file or the new one, whole
        assert state["weights"].shape == (8_000_000,), (kill, seed)
        # Nothing acknowledged is lost: the last file reported written, or the next one.
        assert state["written"] in (acknowledged, acknowledged + 1), (kill, seed)
    print(f"\n{kills} kills of a checkpoint writer (seed {seed}): {mid_write} during a write")
    assert mid_write >= 1, seed  # the kills did land inside writes
