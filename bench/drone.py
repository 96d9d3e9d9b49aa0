"""The delivery drone in one run: each algorithm trained and evaluated beside seed 000's figures,
then the env's throughput.

Training: REINFORCE with a baseline, one-step actor-critic, actor-critic with GAE and PPO,
each with its shipped settings and budget (agent.agent_sims: DRONE_SETTINGS, DRONE_STEPS), seed
0 (or seeds 0 .. N-1), on the numpy batch with a random platform and spawn, one thread; the
wall time is the whole ``Trainer.train`` call. Evaluation: 1000 seeded episodes (seeds
1000000..1000999, none of them seen in training: training resets draw from small seeds of the
batch's generators), random platform and spawn, deterministic actions. Seed 000 reports
REINFORCE 55 %, actor-critic 68 %, GAE failed, PPO 76 % (its README and blog; its own
evaluation episodes, not these).

Throughput: the numpy batch (``gymnasium.make_vec``, N = 1024) and one drone, both the raw
:class:`sim.drone.DroneEnv` and ``gymnasium.make("skybridge/Drone-v0")`` with its default
wrappers (order enforcing, env checker), on the same uniform random thruster bits; the seed's
JSON socket server manages about 300-1000 steps/s.

With ``--seeds N`` each algorithm trains on seeds 0 .. N-1 (``--workers`` at once, one core
each) and the table gives the spread of the landing rate over them.

    python bench/drone.py [--algos ppo gae ac reinforce] [--steps-scale 1.0] [--episodes 1000]
        [--seeds 1] [--workers 1]
"""

from __future__ import annotations

import argparse
import json
import multiprocessing
import time
from pathlib import Path

import gymnasium as gym
import numpy as np
import torch
from rich.console import Console
from rich.table import Table

import sim
from agent.agent_sims import AGENT_SIMS
from agent.landing import evaluate_landing
from agent.policy import load_policy
from agent.trainer import Trainer, make_config
from sim.drone import DroneEnv

SEED_FIGURES = {"reinforce": "55 %", "ac": "68 %", "gae": "failed", "ppo": "76 %"}
TARGETS = {"reinforce": 60.0, "ac": 85.0, "gae": 85.0, "ppo": 95.0}
TIME_LIMIT_S = 15 * 60
EVAL_SEED = 1_000_000


def train_and_evaluate(job: tuple[str, int, float, int, Path]) -> dict:
    """One algorithm trained on one seed (in a worker process) and its landings."""
    algo, seed, scale, episodes, out = job
    torch.set_num_threads(1)
    drone = AGENT_SIMS["drone"]
    config = make_config(algo, **drone.settings[algo])
    steps = max(config.batch_size, round(drone.steps[algo] * scale))
    envs = drone.make_envs(drone.train_variant, config.num_envs)
    trainer = Trainer(envs, algo, config, seed=seed)
    start = time.perf_counter()
    trainer.train(steps)
    wall = time.perf_counter() - start
    name = f"drone-{algo}" if seed == 0 else f"drone-{algo}-seed{seed}"
    policy = load_policy(trainer.save_policy(out / f"{name}.pt", name=name))
    report = evaluate_landing(policy, episodes, EVAL_SEED)
    print(f"  {algo} seed {seed}: {report.landed_pct:.1f} % landed, {wall:.0f} s", flush=True)
    return {
        "algo": algo,
        "seed": seed,
        "steps": trainer.global_step,
        "train_s": wall,
        **report.to_json(),
    }


def throughput(seconds: float) -> dict[str, float]:
    rng = np.random.default_rng(0)
    bits = rng.integers(0, 2, size=(256, 1024, 3))
    envs = gym.make_vec(sim.DRONE_ENV_ID, num_envs=1024)
    envs.reset(seed=0)
    steps, start = 0, time.perf_counter()
    while time.perf_counter() - start < seconds:
        for actions in bits:
            envs.step(actions)
        steps += bits.shape[0] * bits.shape[1]
    figures = {"batch N=1024": steps / (time.perf_counter() - start)}
    single = [tuple(row) for row in bits[:, 0]]
    for name, env in (
        ("DroneEnv (raw)", DroneEnv()),
        ("gymnasium.make", gym.make(sim.DRONE_ENV_ID)),
    ):
        env.reset(seed=0)
        steps, start = 0, time.perf_counter()
        while time.perf_counter() - start < seconds:
            for action in single:
                _, _, terminated, truncated, _ = env.step(action)
                if terminated or truncated:
                    env.reset()
            steps += len(single)
        figures[f"single, {name}"] = steps / (time.perf_counter() - start)
    return figures


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--algos", nargs="+", default=["ppo", "gae", "ac", "reinforce"])
    parser.add_argument("--steps-scale", type=float, default=1.0, help="of each budget")
    parser.add_argument("--episodes", type=int, default=1000)
    parser.add_argument("--seconds", type=float, default=3.0, help="per throughput figure")
    parser.add_argument("--out", type=Path, default=Path("runs/bench-drone"))
    parser.add_argument("--seeds", type=int, default=1, help="training seeds 0 .. N-1 per algo")
    parser.add_argument("--workers", type=int, default=1, help="runs training at once")
    args = parser.parse_args()
    if min(args.seeds, args.workers, args.episodes) < 1:
        parser.error("--seeds, --workers and --episodes must be >= 1")
    unknown = sorted(set(args.algos) - set(TARGETS))
    if unknown:
        parser.error(f"unknown algos {unknown}; the drone learns {sorted(TARGETS)}")
    torch.set_num_threads(1)
    console = Console(width=140)
    jobs = [
        (algo, seed, args.steps_scale, args.episodes, args.out)
        for algo in args.algos
        for seed in range(args.seeds)
    ]
    console.print(f"training {len(jobs)} runs ({args.seeds} seeds each), {args.workers} at once")
    with multiprocessing.get_context("spawn").Pool(args.workers, maxtasksperchild=1) as pool:
        results = pool.map(train_and_evaluate, jobs)
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "bench.json").write_text(json.dumps({"results": results}))
    table = Table(
        title=f"landing success, {args.episodes} seeded episodes, random platform+spawn, "
        f"training seeds 0..{args.seeds - 1}"
    )
    columns = ("algo", "seed 000", "landed: median [min, max]", "per seed", "target")
    for column in (*columns, "seeds met", "train steps", "train wall: median"):
        table.add_column(column, justify="right")
    for algo in args.algos:
        mine = [r for r in results if r["algo"] == algo]
        landed = np.array([r["landed_pct"] for r in mine])
        met = sum(r["landed_pct"] >= TARGETS[algo] and r["train_s"] <= TIME_LIMIT_S for r in mine)
        table.add_row(
            algo,
            SEED_FIGURES[algo],
            f"{np.median(landed):.1f} % [{landed.min():.1f}, {landed.max():.1f}]",
            " ".join(f"{x:.1f}" for x in landed),
            f">= {TARGETS[algo]:.0f} %, <= 15 min",
            f"{met} of {len(mine)}",
            f"{mine[0]['steps']:,}",
            f"{np.median([r['train_s'] for r in mine]):.0f} s",
        )
    console.print(table)
    speed = throughput(args.seconds)
    for name, value in speed.items():
        console.print(f"{name:28s}: {value:12,.0f} drone steps/s")
    console.print(
        f"batch / single raw: {speed['batch N=1024'] / speed['single, DroneEnv (raw)']:.0f}x; "
        "seed 000's socket server: about 300-1000 steps/s"
    )
    (args.out / "bench.json").write_text(json.dumps({"results": results, "throughput": speed}))


if __name__ == "__main__":
    main()
