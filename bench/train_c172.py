"""Our A2C and PPO against Stable-Baselines3's, on the same C172 env and step budget.

Every run trains on the same ``--num-envs`` envs (16) of ``c172:hold-short`` (the seed task,
one-minute episodes) for at most ``--budget`` steps. Every ``--check-every`` steps the clock
stops and the deterministic policy flies the criterion: 20 seeded S1 episodes (seeds 0..19, the
full 5-minute seed task) with 0 crashes and >= 95 % of the time in band (+-10 ft and +-15 deg).
The wall time to the criterion counts training only. At the end, each final policy flies S1-S3.

* ``ours-a2c``, ``ours-ppo``: :mod:`agent` with its defaults (``make_config``) and the C172's
  settings (``AGENT_SIMS["c172"].settings``, as ``skybridge agent train`` uses them) under any
  ``--a2c-set`` / ``--ppo-set KEY=JSON``, the C172 input bounds and the seed task's
  training-only shaping (progress and precision, ``c172_seed_task_shaping``) of
  :mod:`agent.agent_sims`.
* ``sb3-a2c``, ``sb3-ppo``: ``stable_baselines3.A2C`` / ``PPO("MlpPolicy", env)`` with default
  settings on a ``DummyVecEnv`` of the same envs; ``sb3-a2c-zoo``, ``sb3-ppo-zoo`` with
  rl-baselines3-zoo's tuned settings for a task of this size (:data:`SB3_ZOO_SETTINGS`).
* ``ours-ppo-bus``: our PPO over the bus: ``RemoteVectorEnv`` over two ``skybridge bridge``
  processes of ``--num-envs / 2`` aircraft each (both cores step), through an embedded
  router. Its steps/s is compared with ``ours-ppo``'s, both measured over training only.

    python bench/train_c172.py [--budget 600000] [--check-every 50000] [--final-episodes 10]
        [--num-envs 16] [--runs ours-a2c ours-ppo ours-ppo-bus sb3-a2c sb3-ppo sb3-a2c-zoo ...]
        [--a2c-set KEY=JSON ...] [--ppo-set KEY=JSON ...] [--full-budget]

A run stops at the first check that meets the criterion, or with ``--full-budget`` trains and
checks on to its budget; its final policy is then the one at the end of the budget.
"""

from __future__ import annotations

import argparse
import contextlib
import tempfile
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
import torch
from hosts import start_bridge
from rich.console import Console
from rich.table import Table

import sim
from agent.agent_sims import AGENT_SIMS, c172_seed_task_shaping
from agent.best_policy import CRITERION_EPISODES, CRITERION_IN_BAND_PCT, meets_criterion
from agent.evaluation import SCENARIOS, PolicySpec, evaluate, evaluate_suite, render_tables
from agent.policy import load_policy
from agent.trainer import Trainer, make_config, merge_settings, parse_overrides
from bridge.client import RemoteVectorEnv
from bridge.session import open_session

TASK = "hold-short"
CRITERION_SEEDS = list(range(CRITERION_EPISODES))


# rl-baselines3-zoo's tuned settings (hyperparams/a2c.yml and ppo.yml, "BipedalWalker-v3": a
# continuous-control task of the C172's size, 24 inputs and 4 actions). Their "normalize: true"
# is VecNormalize of the inputs and rewards; "lin_X" a learning rate falling linearly from X to
# 0. The envs stay the bench's 16 (the zoo's PPO uses 32).
SB3_ZOO_SETTINGS: dict[str, dict[str, Any]] = {
    "a2c": {
        "ent_coef": 0.0,
        "max_grad_norm": 0.5,
        "n_steps": 8,
        "gae_lambda": 0.9,
        "vf_coef": 0.4,
        "gamma": 0.99,
        "use_rms_prop": True,
        "normalize_advantage": False,
        "linear_learning_rate": 0.00096,
        "use_sde": True,
        "policy_kwargs": {"log_std_init": -2, "ortho_init": False},
    },
    "ppo": {
        "n_steps": 2048,
        "batch_size": 64,
        "gae_lambda": 0.95,
        "gamma": 0.999,
        "n_epochs": 10,
        "ent_coef": 0.0,
        "learning_rate": 3e-4,
        "clip_range": 0.18,
    },
}
SB3_LEARNERS = ("sb3-a2c", "sb3-ppo", "sb3-a2c-zoo", "sb3-ppo-zoo")


def normalizer_path(model_path: Path) -> Path:
    """Where an SB3 model's VecNormalize statistics are saved beside it."""
    return model_path.with_suffix(".vecnormalize.pkl")


class SB3Policy:
    """A Stable-Baselines3 model behind the ``act(obs, deterministic)`` interface, its inputs
    normalised by the VecNormalize statistics saved beside it, if any."""

    batched = True

    def __init__(self, path: str) -> None:
        import pickle

        from stable_baselines3 import A2C, PPO

        algo = A2C if Path(path).name.startswith("sb3-a2c") else PPO
        self.model = algo.load(path, device="cpu")
        self.normalizer = None
        if normalizer_path(Path(path)).is_file():
            with normalizer_path(Path(path)).open("rb") as file:
                self.normalizer = pickle.load(file)  # our own bench's file

    def act(self, obs: np.ndarray, deterministic: bool = True) -> np.ndarray:
        if self.normalizer is not None:
            obs = self.normalizer.normalize_obs(obs)
        action, _ = self.model.predict(obs, deterministic=deterministic)
        return np.clip(action, -1.0, 1.0)


def load_any(path: str):
    """Policy loader for the evaluation workers: our policy files, or SB3 zips."""
    torch.set_num_threads(1)
    return SB3Policy(path) if path.endswith(".zip") else load_policy(path)


@dataclass
class Run:
    name: str
    folder: Path
    train_s: float = 0.0
    steps: int = 0
    criterion_s: float | None = None
    criterion_steps: int | None = None
    checks: list[tuple[int, int, float]] = field(default_factory=list)  # steps, crashes, band

    @property
    def steps_per_s(self) -> float:
        return self.steps / self.train_s if self.train_s else 0.0


class Clock:
    """Training wall time, with the criterion checks left out."""

    def __init__(self) -> None:
        self.start, self.paused = time.perf_counter(), 0.0

    def elapsed(self) -> float:
        return time.perf_counter() - self.start - self.paused

    @contextlib.contextmanager
    def pause(self):
        t = time.perf_counter()
        yield
        self.paused += time.perf_counter() - t


def check(
    run: Run, clock: Clock, steps: int, save: Callable[[Path], Path], workers: int = 2
) -> bool:
    """Fly the criterion with the current policy (in ``workers`` processes); True once it is
    met."""
    with clock.pause():
        path = save(run.folder / f"{run.name}-{steps}")
        figures = evaluate(
            PolicySpec("file", str(path)),
            SCENARIOS["S1"],
            CRITERION_SEEDS,
            workers=workers,
            loader=load_any,
        ).figures
    run.checks.append((steps, figures.crashes, figures.in_band_pct))
    met = meets_criterion(figures.crashes, figures.in_band_pct)
    if met and run.criterion_s is None:
        run.criterion_s, run.criterion_steps = clock.elapsed(), steps
    print(
        f"  {run.name} {steps:>8,} steps {clock.elapsed():6.1f} s: {figures.crashes} crashes, "
        f"{figures.in_band_pct:5.1f} % in band{'  <- criterion' if met else ''}",
        flush=True,
    )
    return met


def local_envs(num_envs: int) -> gym.vector.VectorEnv:
    return gym.make_vec(sim.C172_ENV_ID, num_envs, vectorization_mode="sync", task=TASK)


def train_ours(run: Run, algo: str, envs: gym.vector.VectorEnv, args: argparse.Namespace) -> Path:
    agent_sim = AGENT_SIMS["c172"]
    trainer = Trainer(
        envs,
        algo,
        make_config(
            algo,
            **merge_settings(
                agent_sim.settings.get(algo, {}),
                {**args.settings.get(algo, {}), "num_envs": args.num_envs},
            ),
        ),
        seed=args.seed,
        observation_bounds=agent_sim.observation_bounds,
        shaping=c172_seed_task_shaping,  # the seed task's criterion: no governor, no steps
        magnitudes=agent_sim.magnitudes,
    )
    clock, next_check = Clock(), args.check_every
    done = False

    def on_update(record: dict[str, Any]) -> None:
        nonlocal next_check, done
        if record["global_step"] >= next_check:
            next_check += args.check_every
            met = check(
                run,
                clock,
                record["global_step"],
                lambda p: trainer.save_policy(p.with_suffix(".pt")),
                args.eval_workers,
            )
            if met:
                trainer.criterion_met()
            done = met and not args.full_budget

    trainer.train(args.budget, on_update, should_stop=lambda: done)
    run.train_s, run.steps = clock.elapsed(), trainer.global_step
    return trainer.save_policy(run.folder / f"{run.name}-final.pt")


def train_sb3(run: Run, learner: str, args: argparse.Namespace) -> Path:
    """``learner``: one of :data:`SB3_LEARNERS`, SB3's defaults or (``-zoo``) the zoo's."""
    from stable_baselines3 import A2C, PPO
    from stable_baselines3.common.callbacks import BaseCallback
    from stable_baselines3.common.env_util import make_vec_env
    from stable_baselines3.common.utils import get_linear_fn
    from stable_baselines3.common.vec_env import VecNormalize

    algo, tuned = learner.split("-")[1], learner.endswith("-zoo")
    envs = make_vec_env(
        sim.C172_ENV_ID,
        n_envs=args.num_envs,
        seed=args.seed,
        env_kwargs={"task": TASK, "render_mode": None},
    )
    settings = dict(SB3_ZOO_SETTINGS[algo]) if tuned else {}
    if "linear_learning_rate" in settings:
        settings["learning_rate"] = get_linear_fn(settings.pop("linear_learning_rate"), 0.0, 1.0)
    if tuned:
        envs = VecNormalize(envs, gamma=settings["gamma"])
    model = (A2C if algo == "a2c" else PPO)(
        "MlpPolicy", envs, seed=args.seed, device="cpu", **settings
    )
    clock = Clock()

    def save(path: Path) -> Path:
        model.save(path.with_suffix(".zip"))
        if tuned:
            envs.save(normalizer_path(path.with_suffix(".zip")))
        return path.with_suffix(".zip")

    class Criterion(BaseCallback):
        next_check = args.check_every

        def _on_step(self) -> bool:
            if self.num_timesteps < self.next_check:
                return True
            self.next_check += args.check_every
            met = check(run, clock, self.num_timesteps, save, args.eval_workers)
            return not met or args.full_budget

    model.learn(args.budget, callback=Criterion())
    run.train_s, run.steps = clock.elapsed(), model.num_timesteps
    envs.close()
    return save(run.folder / f"{run.name}-final")


@contextlib.contextmanager
def two_bridges(num_envs: int):
    """An embedded router and two bridge processes of ``num_envs / 2`` aircraft each."""
    with contextlib.ExitStack() as stack:
        port = 17447 + (int(time.time()) % 1000)
        endpoint = f"tcp/127.0.0.1:{port}"
        router = open_session("router", connect=[], listen=[endpoint])
        stack.callback(router.close)
        processes = [
            start_bridge(endpoint, f"bench-{k}", num_envs // 2, "--sim", f"c172:{TASK}")
            for k in range(2)
        ]
        for process in processes:
            stack.callback(process.wait, 10)
            stack.callback(process.terminate)
        envs = RemoteVectorEnv("c172", num_envs, connect=[endpoint], discover_timeout=30.0)
        stack.callback(envs.close)
        yield envs


def add_full_budget_argument(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "--full-budget",
        action="store_true",
        help="train on after the criterion, checking to the end (to see a collapse after it)",
    )


def add_settings_arguments(parser: argparse.ArgumentParser) -> None:
    for algo in ("a2c", "ppo"):
        parser.add_argument(
            f"--{algo}-set",
            action="append",
            default=[],
            metavar="KEY=JSON",
            help=f"override a setting of our {algo.upper()} (repeatable)",
        )


def settings_overrides(
    parser: argparse.ArgumentParser, args: argparse.Namespace
) -> dict[str, dict[str, Any]]:
    """``--a2c-set`` / ``--ppo-set`` as ``{algo: settings}``, each checked by make_config."""
    settings = {}
    for algo in ("a2c", "ppo"):
        flag = f"--{algo}-set"
        try:
            settings[algo] = parse_overrides(getattr(args, f"{algo}_set"), flag)
        except ValueError as exc:
            parser.error(str(exc))
        try:
            make_config(algo, **settings[algo])
        except (ValueError, TypeError) as exc:
            parser.error(f"{flag}: {exc}")
    return settings


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--budget", type=int, default=600_000, help="steps per run")
    parser.add_argument("--check-every", type=int, default=50_000)
    parser.add_argument("--final-episodes", type=int, default=10, help="per scenario")
    parser.add_argument("--seed", type=int, default=0)
    add_full_budget_argument(parser)
    parser.add_argument(
        "--eval-workers", type=int, default=2, help="processes for each criterion check"
    )
    parser.add_argument(
        "--num-envs", type=int, default=16, help="envs per run (an even number: two bridges)"
    )
    parser.add_argument(
        "--runs",
        nargs="+",
        default=["ours-a2c", "ours-ppo", "ours-ppo-bus", "sb3-a2c", "sb3-ppo"],
        choices=["ours-a2c", "ours-ppo", "ours-ppo-bus", *SB3_LEARNERS],
    )
    add_settings_arguments(parser)
    args = parser.parse_args()
    args.settings = settings_overrides(parser, args)
    if args.num_envs < 2 or args.num_envs % 2:
        parser.error(f"--num-envs must be an even number >= 2 (two bridges), got {args.num_envs}")
    torch.set_num_threads(1)
    folder = Path(tempfile.mkdtemp(prefix="train-c172-"))
    runs, finals = [], {}
    for name in args.runs:
        run = Run(name, folder)
        print(f"{name}: training (budget {args.budget:,} steps)", flush=True)
        if name == "ours-ppo-bus":
            with two_bridges(args.num_envs) as envs:
                finals[name] = train_ours(run, "ppo", envs, args)
        elif name.startswith("ours-"):
            envs = local_envs(args.num_envs)
            finals[name] = train_ours(run, name.removeprefix("ours-"), envs, args)
            envs.close()
        else:
            finals[name] = train_sb3(run, name, args)
        runs.append(run)
    console = Console(width=200)
    table = Table(
        title=f"criterion: 0 crashes and >= {CRITERION_IN_BAND_PCT:.0f} % in band over "
        f"S1 seeds 0..19; {args.num_envs} envs of c172:{TASK}; 2 cores"
    )
    for column in (
        "run",
        "criterion wall s",
        "criterion steps",
        "steps trained",
        "steps/s",
        "last check",
    ):
        table.add_column(column, justify="right")
    for run in runs:
        last = run.checks[-1] if run.checks else None
        table.add_row(
            run.name,
            "not met" if run.criterion_s is None else f"{run.criterion_s:.0f}",
            "-" if run.criterion_steps is None else f"{run.criterion_steps:,}",
            f"{run.steps:,}",
            f"{run.steps_per_s:,.0f}",
            "-" if last is None else f"{last[1]} crashes, {last[2]:.1f} % in band",
        )
    console.print(table)
    rates = {run.name: run.steps_per_s for run in runs}
    if "ours-ppo" in rates and "ours-ppo-bus" in rates:
        console.print(
            f"PPO over the bus / in-process: {rates['ours-ppo-bus']:,.0f} / "
            f"{rates['ours-ppo']:,.0f} steps/s = "
            f"{rates['ours-ppo-bus'] / rates['ours-ppo']:.2f}x"
        )
    suite = evaluate_suite(
        {name: PolicySpec("file", str(path)) for name, path in finals.items()},
        episodes=args.final_episodes,
        loader=load_any,
        progress=True,
    )
    console.print(*render_tables(suite))


if __name__ == "__main__":
    main()
