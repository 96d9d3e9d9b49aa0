"""Training steps per second with the C172s spread over 1, 2 and 3 bridges on separate hosts.

What ``skybridge agent train --remote`` does, in this process: PPO (the agent service's C172
settings, governor and shaping, torch on one thread) on one lockstep ``RemoteVectorEnv`` of
``--envs`` C172s. Configuration ``k`` spreads them over ``k`` bridge processes, bridge ``j``
on host ``j`` (a network namespace with its own address, see ``bench/hosts.py``; loopback
processes where namespaces cannot be made, or with ``--loopback``), all joined through one
router in this process. Each configuration has its own bridges, so the three trainers never
share an aircraft. Rounds of ``--updates`` updates alternate 1, 2, 3 bridges; reported are the
medians of each round's rates and of its ratios to one bridge, so machine noise shows.

The bridges of one host share its CPU cores with everything else on this machine: more
bridges than cores cannot step faster here, as they would on separate machines.

    python bench/scaleout.py [--envs 24] [--rounds 3] [--updates 3] [--loopback]
"""

from __future__ import annotations

import argparse
import os
import statistics
import subprocess
import time
from contextlib import ExitStack

import numpy as np
import torch
from hosts import simulated_hosts

from agent.agent_sims import AGENT_SIMS
from agent.governor import GovernedVectorEnv
from agent.trainer import Trainer, make_config
from bridge.client import RemoteVectorEnv
from bridge.session import open_session

CONFIGURATIONS = (1, 2, 3)
ROUTER_PORT = 17731


def service_trainer(envs: RemoteVectorEnv, num_envs: int) -> Trainer:
    """The trainer ``skybridge agent train --remote --algo ppo`` builds on ``envs``."""
    c172 = AGENT_SIMS["c172"]
    config = make_config("ppo", **{**c172.settings.get("ppo", {}), "num_envs": num_envs})
    return Trainer(
        GovernedVectorEnv(envs, c172.governor),
        "ppo",
        config,
        seed=0,
        observation_bounds=c172.observation_bounds,
        shaping=c172.shaping,
        magnitudes=c172.magnitudes,
    )


def train_rate(trainer: Trainer, updates: int) -> float:
    """Env steps per second over ``updates`` updates (rollouts and updates together)."""
    start_step, start = trainer.global_step, time.perf_counter()
    trainer.train(start_step + updates * trainer.config.batch_size)
    return (trainer.global_step - start_step) / (time.perf_counter() - start)


def step_rate(envs: RemoteVectorEnv, steps: int) -> float:
    """Env steps per second of ``steps`` vector steps at cruise, no learning in between."""
    actions = np.tile(np.array([0.0, 0.0, 0.0, 0.6], dtype=np.float32), (envs.num_envs, 1))
    start = time.perf_counter()
    for _ in range(steps):
        envs.step(actions)
    return steps * envs.num_envs / (time.perf_counter() - start)


def print_rates(title: str, rates: dict[int, list[float]], num_envs: int) -> None:
    """A table of the medians, and of the per-round ratios to one bridge."""
    print(title)
    print(
        f"{'bridges':>8} {'per bridge':>10} {'steps/s (median)':>17} {'x one bridge':>13}  rounds"
    )
    for k, rounds in rates.items():
        ratio = statistics.median(r / b for r, b in zip(rounds, rates[1], strict=True))
        each = " ".join(f"{r:,.0f}" for r in rounds)
        print(
            f"{k:>8} {num_envs // k:>10} {statistics.median(rounds):>17,.0f} {ratio:>13.2f}  {each}"
        )


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--envs", type=int, default=24, help="C172s in all (a multiple of 6)")
    parser.add_argument("--rounds", type=int, default=3)
    parser.add_argument("--updates", type=int, default=3, help="PPO updates per round")
    parser.add_argument("--loopback", action="store_true", help="no network namespaces")
    parser.add_argument("--port", type=int, default=ROUTER_PORT, help="the router's TCP port")
    args = parser.parse_args()
    if args.envs < 6 or args.envs % 6:
        parser.error("--envs must be a positive multiple of 6")
    torch.set_num_threads(1)  # as the trainer's CLI runs
    with ExitStack() as stack:
        hosts = stack.enter_context(simulated_hosts(max(CONFIGURATIONS), args.loopback))
        router = open_session("router", connect=[], listen=hosts.router_endpoints(args.port))
        stack.callback(router.close)
        for k in CONFIGURATIONS:
            for j in range(k):
                command = hosts.hosts[j].bridge_command(args.port, f"k{k}-b{j}", args.envs // k)
                bridge = subprocess.Popen(command, stderr=subprocess.DEVNULL)
                stack.callback(bridge.wait, 10)
                stack.callback(bridge.terminate)
        trainers, remotes = {}, {}
        for k in CONFIGURATIONS:
            envs = remotes[k] = RemoteVectorEnv(
                "c172",
                args.envs,
                connect=[f"tcp/127.0.0.1:{args.port}"],
                bridges=[f"k{k}-b{j}" for j in range(k)],
                discover_timeout=120,
            )
            stack.callback(envs.close)
            trainers[k] = service_trainer(envs, args.envs)
            train_rate(trainers[k], 1)  # warm up: the first resets, torch's first passes
        training: dict[int, list[float]] = {k: [] for k in CONFIGURATIONS}
        stepping: dict[int, list[float]] = {k: [] for k in CONFIGURATIONS}
        for _ in range(args.rounds):
            for k in CONFIGURATIONS:
                training[k].append(train_rate(trainers[k], args.updates))
        for _ in range(args.rounds):  # after the training rounds, which these steps would upset
            for k in CONFIGURATIONS:
                stepping[k].append(step_rate(remotes[k], trainers[k].config.n_steps))
    batch = trainers[1].config.batch_size
    print(
        f"scale-out: PPO (the agent service's C172 trainer, torch on 1 thread) on one lockstep "
        f"RemoteVectorEnv of {args.envs} C172s spread over 1-3 bridges on {hosts.description}; "
        f"one router, {os.cpu_count()} cores; {args.rounds} alternating rounds x "
        f"{args.updates} updates x {batch} env steps"
    )
    print_rates("training (rollouts and updates):", training, args.envs)
    print_rates("stepping alone (a rollout's vector steps, no learning):", stepping, args.envs)


if __name__ == "__main__":
    main()
