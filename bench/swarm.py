"""Seed 001's summary table beside ours, and the swarm sim's throughput.

For each experiment, MADDPG's policy from ``<runs>-<exp>/policy.pt`` (written by
``skybridge agent train --sim swarm:<exp> --algo maddpg --run-dir <runs>-<exp>``, as
``make swarm-policies`` does for exp9 and exp10); where there is none, this script trains one
there first (``--steps``, seed 0). Each policy flies the same 100 seeded evaluation episodes
(seeds 0-99, deterministic actions); the figure is the seed's, the accumulated reward per
episode summed over the learning agents. The wall time is the training run's (its last record:
steps / mean steps per second). One episode of each (seed 0) is written beside its policy as
``<exp>.gif``.

Then env steps per second (one step of one world, every follower acting) of the batched numpy
worlds at several batch sizes beside the PettingZoo env stepped one world at a time, random
soft actions, measured in the same run.

    python bench/swarm.py [--experiments exp9 exp10] [--steps 1000000] [--runs runs/policy-swarm]
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np
import torch
from rich.console import Console
from rich.table import Table

from agent import load_policy
from agent.maddpg import MADDPG, evaluate, make_config
from sim import swarm
from sim.animation import save_gif

EVAL_SEEDS = range(100)
# The seed's targets for exp9 and exp10; the others are to land within 20 % of its figure.
TARGETS = {"exp9": 197.0, "exp10": 199.0}


def trained(name: str, run_dir: Path, steps: int, console: Console) -> Path:
    """The run folder's policy, trained there first if missing."""
    policy = run_dir / "policy.pt"
    if not policy.is_file():
        console.print(f"training {name} for {steps:,} steps into {run_dir}")
        trainer = MADDPG(swarm.make_config(name), make_config(), seed=0)
        trainer.train(steps)
        trainer.save_policy(policy, name=f"swarm:{name}-maddpg")
        (run_dir / "history.json").write_text(json.dumps(trainer.history))
    return policy


def verdict(name: str, ours: float, seed: float) -> str:
    if name in TARGETS:
        return "target met" if ours >= TARGETS[name] else f"below {TARGETS[name]:g}"
    return "within 20 %" if abs(ours - seed) <= 0.2 * seed else f"{ours / seed - 1:+.0%}"


def summary(experiments: list[str], runs: str, steps: int, console: Console) -> None:
    table = Table(title="Seed 001's summary table beside ours (100 seeded episodes, seeds 0-99)")
    for column in ("exp", "seed reward", "seed env steps", "ours mean +- std", "ours env steps",
                   "train wall time", "verdict"):  # fmt: skip
        table.add_column(column, justify="right")
    for name in experiments:
        config = swarm.make_config(name)
        run_dir = Path(f"{runs}-{name}")
        policy = load_policy(trained(name, run_dir, steps, console))
        returns = evaluate(policy, config, EVAL_SEEDS)
        frames = swarm.record_episode(swarm.parallel_env(name), policy, seed=0)
        save_gif(frames, run_dir / f"{name}.gif", fps=10)
        history = json.loads((run_dir / "history.json").read_text())
        last = history[-1] if history else {"global_step": 0, "steps_per_s": 1.0}
        wall = last["global_step"] / last["steps_per_s"]
        table.add_row(
            name,
            f"{config.seed_reward:g}",
            f"{config.seed_episodes * config.episode_steps:,}",
            f"{returns.mean():.1f} +- {returns.std():.1f}",
            f"{policy.metadata['global_step']:,}",
            f"{wall / 60:.1f} min",
            verdict(name, float(returns.mean()), config.seed_reward),
        )
    console.print(table)


def throughput(batches: list[int], steps: int, console: Console) -> None:
    config = swarm.make_config("exp10")
    rng = np.random.default_rng(0)
    table = Table(title=f"exp10 env steps/s (3 followers, random soft actions, {steps:,} steps)")
    for column in ("env", "worlds", "env steps/s", "x PettingZoo env"):
        table.add_column(column, justify="right")
    env = swarm.parallel_env("exp10")
    env.reset(seed=0)
    actions = rng.dirichlet(np.ones(5), (steps, 3)).astype(np.float32)
    started = time.perf_counter()
    for t in range(steps):
        if not env.agents:
            env.reset()
        env.step({agent: actions[t, i] for i, agent in enumerate(env.possible_agents)})
    single = steps / (time.perf_counter() - started)
    table.add_row("PettingZoo ParallelEnv", "1", f"{single:,.0f}", "1.0")
    for batch in batches:
        worlds = swarm.SwarmWorlds(config, batch)
        worlds.reset(range(batch))
        forces = swarm.action_to_force(rng.dirichlet(np.ones(5), (batch, 3)))
        vector_steps = max(steps // batch, 100)
        started = time.perf_counter()
        for _ in range(vector_steps):
            *_, done = worlds.step(forces)
            if done:
                worlds.reset(range(batch))
        rate = vector_steps * batch / (time.perf_counter() - started)
        table.add_row(
            "SwarmWorlds (numpy batch)", str(batch), f"{rate:,.0f}", f"{rate / single:.1f}"
        )
    console.print(table)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--experiments", nargs="+", default=list(swarm.EXPERIMENTS))
    parser.add_argument("--steps", type=int, default=1_000_000, help="training steps if missing")
    parser.add_argument("--runs", default="runs/policy-swarm", help="run folders are RUNS-<exp>")
    parser.add_argument("--batches", type=int, nargs="+", default=[1, 16, 64, 256])
    parser.add_argument("--throughput-steps", type=int, default=20_000)
    args = parser.parse_args()
    torch.set_num_threads(1)
    console = Console(width=130)
    unknown = sorted(set(args.experiments) - set(swarm.EXPERIMENTS))
    if unknown:
        parser.error(f"unknown experiments {unknown}")
    summary(args.experiments, args.runs, args.steps, console)
    throughput(args.batches, args.throughput_steps, console)


if __name__ == "__main__":
    main()
