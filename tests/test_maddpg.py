"""MADDPG: replay alignment, Gumbel-softmax, per-agent clipping, a short run that learns exp1,
policy files, the train command (SIGTERM, resume, errors), the shipped swarm policies."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from agent import load_policy
from agent.maddpg import (
    CHECKPOINT_FORMAT,
    MADDPG,
    ReplayBuffer,
    StackedMLP,
    clip_per_agent,
    evaluate,
    gumbel_softmax,
    make_config,
)
from agent.save_util import load_file
from sim import swarm
from skybridge.cli import main
from tests.bus import sigterm_once_written
from tests.events import tensorboard_scalars

POLICIES = Path(__file__).parents[1] / "agent" / "policies"
FAST = {"num_envs": 10, "batch_size": 256, "learning_starts": 2000, "update_every": 10}


def skybridge(*args: str) -> list[str]:
    return [sys.executable, "-m", "skybridge", *args]


def test_replay_sampling_aligns_every_agents_part_of_one_transition():
    buffer = ReplayBuffer(capacity=500, agents=3, obs_width=4, seed=0)
    for step in range(0, 700, 7):  # wraps around the ring
        ids = np.arange(step, step + 7, dtype=np.float32)
        obs = np.broadcast_to(ids[:, None, None] + np.arange(3)[None, :, None] * 0.1, (7, 3, 4))
        actions = np.broadcast_to(ids[:, None, None], (7, 3, 5))
        rewards = np.broadcast_to(-ids[:, None], (7, 3))
        buffer.add(obs, actions, rewards, obs + 1)
    assert buffer.size == 500
    obs, actions, rewards, next_obs = (t.numpy() for t in buffer.sample(256))
    step = actions[:, 0, 0]
    assert (step >= 200).all()  # the oldest were overwritten
    np.testing.assert_allclose(obs[:, :, 0], step[:, None] + [0.0, 0.1, 0.2], atol=1e-4)
    np.testing.assert_array_equal(actions, np.broadcast_to(step[:, None, None], actions.shape))
    np.testing.assert_array_equal(rewards, np.broadcast_to(-step[:, None], rewards.shape))
    np.testing.assert_allclose(next_obs, obs + 1)


def test_gumbel_softmax_samples_the_softmax_and_straight_through_is_one_hot_with_gradients():
    logits = torch.tensor([2.0, 1.0, 0.1, -1.0, 0.0], requires_grad=True)
    generator = torch.Generator().manual_seed(0)
    samples = gumbel_softmax(logits.expand(40000, 5), generator)
    torch.testing.assert_close(samples.sum(-1), torch.ones(40000))
    frequencies = torch.bincount(samples.argmax(-1), minlength=5) / 40000
    torch.testing.assert_close(frequencies, torch.softmax(logits, -1).detach(), atol=0.01, rtol=0)
    hard = gumbel_softmax(logits.expand(8, 5), generator, hard=True)
    assert set(hard.detach().flatten().tolist()) == {0.0, 1.0}
    (hard * torch.arange(5.0)).sum().backward()
    assert logits.grad.abs().sum() > 0


def test_stacked_networks_and_clipping_treat_each_agent_alone():
    net = StackedMLP(agents=3, inputs=4, outputs=2, hidden=8)
    x = torch.randn(3, 5, 4)
    out = net(x)
    for i in range(3):  # agent i's output depends only on its own slice and input
        alone = x[i] @ net.weights[0][i] + net.biases[0][i]
        alone = torch.relu(alone) @ net.weights[1][i] + net.biases[1][i]
        alone = torch.relu(alone) @ net.weights[2][i] + net.biases[2][i]
        torch.testing.assert_close(out[i], alone)
    scale = torch.tensor([100.0, 0.01, 1.0]).view(3, 1, 1)
    (net(x) * scale).sum().backward()
    before = [p.grad.clone() for p in net.parameters()]
    norms = clip_per_agent(list(net.parameters()), 0.5)
    for i in range(3):
        after = torch.sqrt(sum(p.grad[i].pow(2).sum() for p in net.parameters()))
        assert after.item() == pytest.approx(min(norms[i].item(), 0.5), rel=1e-4)
        if norms[i] <= 0.5:  # small gradients are left as they were
            assert all(
                torch.equal(p.grad[i], b[i]) for p, b in zip(net.parameters(), before, strict=True)
            )


def test_a_short_maddpg_run_improves_exp1s_reward():
    torch.set_num_threads(1)
    trainer = MADDPG(swarm.make_config("exp1"), make_config(**FAST), seed=0)
    seeds = range(20)
    before = evaluate(trainer.policy(), trainer.experiment, seeds).mean()
    trainer.train(20_000)
    after = evaluate(trainer.policy(), trainer.experiment, seeds).mean()
    assert trainer.updates == (20_000 - 2000) // 10 + 1  # from the step the buffer holds 2000
    assert after > before + 100  # a still policy earns ~23, a random one ~15; the seed 327


def test_straight_through_updates_train_every_agent_of_exp10():
    trainer = MADDPG(swarm.make_config("exp10"), make_config(**FAST, straight_through=True), 1)
    before = [p.detach().clone() for p in trainer.actor.parameters()]
    trainer.train(2500)
    assert trainer.updates == 51
    losses = trainer.history[-1]["losses"]
    assert np.isfinite([losses["q_loss"], losses["p_loss"]]).all()
    for old, new in zip(before, trainer.actor.parameters(), strict=True):
        assert (old != new.detach()).flatten(1).any(1).all()  # every agent's slice moved


def test_policy_files_map_observation_dicts_to_action_dicts(tmp_path):
    trainer = MADDPG(swarm.make_config("exp10"), make_config(num_envs=2), seed=3)
    path = trainer.save_policy(tmp_path / "p.pt", name="exp10-test")
    assert path.stat().st_size < 100_000
    policy = load_policy(path)
    env = swarm.parallel_env("exp10")
    obs, _ = env.reset(seed=0)
    actions = policy.act(obs, deterministic=True)
    assert sorted(actions) == env.possible_agents
    for agent, action in actions.items():
        assert env.action_space(agent).contains(action)
        np.testing.assert_allclose(action.sum(), 1.0, rtol=1e-5)
    np.testing.assert_array_equal(policy.act(obs)["agent_2"], actions["agent_2"])
    assert not np.array_equal(policy.act(obs, deterministic=False)["agent_2"], actions["agent_2"])
    with pytest.raises(ValueError, match="lack agents"):
        policy.act({"agent_1": obs["agent_1"]})
    with pytest.raises(ValueError, match="shape"):
        policy.act({**obs, "agent_3": np.zeros(4)})
    (tmp_path / "junk.pt").write_bytes(b"not a policy")
    with pytest.raises(ValueError, match="not a readable"):
        load_policy(tmp_path / "junk.pt")


def test_train_command_checkpoints_on_sigterm_and_resumes(tmp_path, router_endpoint):
    run_dir = tmp_path / "run"
    fast = [f"--set={key}={value}" for key, value in FAST.items() if key != "num_envs"]
    common = ["--algo", "maddpg", "--sim", "swarm:exp2", "--num-envs", "10", "--quiet"]
    command = skybridge(
        "agent", "train", *common, *fast, "--steps", "100000000", "--run-dir", str(run_dir),
        "--checkpoint-every", "2", "--connect", router_endpoint,
    )  # fmt: skip
    checkpoint = run_dir / "checkpoint.pt"
    returncode, output = sigterm_once_written(command, checkpoint)
    assert returncode == 0, output
    assert "stopped by a signal" in output
    stopped = load_file(checkpoint, CHECKPOINT_FORMAT)
    step = stopped["counters"][0]
    assert step > 0
    assert step % 10 == 0  # whole vector steps of 10 worlds
    assert (run_dir / "curves.png").stat().st_size > 1000
    assert load_policy(run_dir / "policy.pt").metadata["experiment"] == "exp2"
    resumed = subprocess.run(
        skybridge("agent", "train", *common, "--resume", "--steps", str(step + 1000),
                  "--run-dir", str(run_dir), "--connect", router_endpoint),
        capture_output=True, text=True, timeout=120,
    )  # fmt: skip
    assert resumed.returncode == 0, resumed.stderr
    assert load_file(checkpoint, CHECKPOINT_FORMAT)["counters"][0] == step + 1000


def test_train_command_writes_each_agents_figures_as_tensorboard_scalars(tmp_path):
    fast = [f"--set={key}={value}" for key, value in FAST.items() if key != "num_envs"]
    argv = ["agent", "train", "--algo", "maddpg", "--sim", "swarm:exp9", "--num-envs", "10"]
    assert main([*argv, *fast, "--steps", "4000", "--run-dir", str(tmp_path), "--quiet"]) == 0
    history = load_file(tmp_path / "checkpoint.pt", CHECKPOINT_FORMAT)["history"]
    scalars = tensorboard_scalars(tmp_path)
    assert [step for step, _ in scalars["rollout/mean_return"]] == [1000, 2000, 3000, 4000]
    agents = sorted(history[-1]["agents"])
    assert agents == ["agent_1", "agent_2", "agent_3"]
    learned = [record for record in history if record["losses"]]  # after 2,000 transitions
    assert len(learned) >= 2
    for record in learned:
        per_agent = record["agents"]
        # The agents' returns add up to the team's; their losses average to the logged ones.
        total = sum(per_agent[agent]["mean_return"] for agent in agents)
        assert total == pytest.approx(record["mean_return"], rel=1e-9)
        for loss in ("q_loss", "p_loss"):
            mean = np.mean([per_agent[agent][loss] for agent in agents])
            assert mean == pytest.approx(record["losses"][loss], rel=1e-5)
    for agent in agents:
        for name, records in (("mean_return", history), ("q_loss", learned), ("p_loss", learned)):
            logged = [(r["global_step"], r["agents"][agent][name]) for r in records]
            tagged = scalars[f"agents/{agent}/{name}"]
            assert [s for s, _ in tagged] == [s for s, _ in logged]
            assert [v for _, v in tagged] == pytest.approx([v for _, v in logged], rel=1e-6)


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (["--sim", "c172"], "maddpg learns the swarm sim"),
        (["--sim", "swarm:exp11"], "unknown swarm experiment"),
        (["--sim", "swarm:exp1", "--remote"], "in-process batched worlds"),
        (["--sim", "swarm:exp1", "--set", "tau=2"], "0 < tau <= 1"),
        (["--sim", "swarm:exp1", "--set", "lr=1"], "unknown MADDPG settings"),
    ],
)
def test_train_command_rejects_bad_maddpg_input_with_a_clear_error(tmp_path, capsys, args, message):
    code = main(["agent", "train", "--algo", "maddpg", "--run-dir", str(tmp_path), *args])
    assert code == 2
    assert message in " ".join(capsys.readouterr().err.split())  # rich wraps long lines
    assert not any(tmp_path.iterdir())


def test_the_documented_swarm_policy_command_runs_in_short_form(tmp_path):
    result = subprocess.run(
        ["make", "--no-print-directory", "-o", ".venv/.installed", "swarm-policies",
         f"SWARM_RUN={tmp_path}/run", f"SWARM_OUT={tmp_path}", "SWARM_STEPS=3000"],
        cwd=Path(__file__).parents[1], capture_output=True, text=True, timeout=170,
    )  # fmt: skip
    assert result.returncode == 0, result.stdout + result.stderr
    for name in ("exp9", "exp10"):
        policy = load_policy(tmp_path / f"swarm-{name}.pt")
        assert policy.metadata["experiment"] == name
        assert policy.metadata["global_step"] == 3000  # 60 vector steps of 50 worlds


def test_the_shipped_exp9_policy_scores_at_least_180_on_20_seeds():
    policy = load_policy(POLICIES / "swarm-exp9.pt")
    env = swarm.parallel_env("exp9")
    returns = []
    for seed in range(20):
        observations, _ = env.reset(seed=seed)
        total = 0.0
        while env.agents:
            observations, rewards, *_ = env.step(policy.act(observations, deterministic=True))
            total += sum(rewards.values())
        returns.append(total)
    assert np.mean(returns) >= 180, returns
