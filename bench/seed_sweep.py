"""A learning claim is a distribution: each learner trained on ``--seeds`` seeds, side by side.

Every run is one of :mod:`train_c172`'s (the same envs, the same criterion: 0 crashes and
>= 95 % of the time in band over 20 seeded S1 episodes, checked every ``--check-every``
steps with the clock stopped), trained with training seed ``s`` for ``s`` in
``0 .. --seeds - 1``, up to its learner's budget (``--a2c-budget``, ``--ppo-budget``; SB3's
runs take their algorithm's). ``--workers`` runs train at once, each on one core.

Reported per learner, after Agarwal et al. 2021 ("Deep RL at the edge of the statistical
precipice"): how many seeds met the criterion within the budget; over those that did, the
interquartile mean of the steps and of the training wall time to it, with a 95 % bootstrap
interval (10 000 resamples of the seeds, seeded); and for every seed, whether its last check
stayed within 2 points of its best one (no collapse after the criterion). Written to
``--out``: ``sweep.json`` (every check of every run) and ``curves.png`` (the time in band at
each check, median and quartile band over seeds, one line per learner), rewritten after every
run. Each final policy then flies ``--final-episodes`` of each of S1-S3 from seed 5000 (seeds
the checks never flew).

SB3's learners (:mod:`train_c172`: defaults, or ``-zoo`` for rl-baselines3-zoo's tuned
settings) may train on fewer seeds (``--sb3-seeds``).

    python bench/seed_sweep.py [--seeds 10] [--learners ours-a2c ours-ppo sb3-a2c sb3-ppo
        sb3-a2c-zoo sb3-ppo-zoo] [--sb3-seeds N] [--a2c-budget 1000000] [--ppo-budget 400000]
        [--check-every 50000] [--workers 2] [--final-episodes 10]
        [--a2c-set KEY=JSON ...] [--ppo-set KEY=JSON ...] [--full-budget]
"""

from __future__ import annotations

import argparse
import json
import multiprocessing
import sys
import tempfile
from pathlib import Path
from typing import Any

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import numpy as np
import torch
import train_c172

from agent.evaluation import PolicySpec, evaluate_suite

COLLAPSE_POINTS = 2.0  # a last check more than this below the best is a collapse
BOOTSTRAP_RESAMPLES = 10_000
FINAL_FIRST_SEED = 5000  # the final policies fly seeds none of the checks saw
FINAL_FIGURES = ("episodes", "crashes", "in_band_pct", "altitude_rms_ft", "heading_rms_deg")
LEARNERS = ("ours-a2c", "ours-ppo", *train_c172.SB3_LEARNERS)


def train_one(job: dict[str, Any]) -> dict[str, Any]:
    """One learner on one seed (a worker process): its checks, time to the criterion and its
    final policy's figures in S1-S3."""
    torch.set_num_threads(1)
    learner, seed = job["learner"], job["seed"]
    args = argparse.Namespace(**job["args"], seed=seed)
    run = train_c172.Run(f"{learner}-seed{seed}", Path(job["folder"]))
    if learner.startswith("ours-"):
        envs = train_c172.local_envs(args.num_envs)
        final = train_c172.train_ours(run, learner.removeprefix("ours-"), envs, args)
        envs.close()
    else:
        final = train_c172.train_sb3(run, learner, args)
    suite = evaluate_suite(
        {learner: PolicySpec("file", str(final))},
        episodes=args.final_episodes,
        first_seed=FINAL_FIRST_SEED,
        workers=1,
        loader=train_c172.load_any,
    )
    return {
        "learner": learner,
        "seed": seed,
        "criterion_steps": run.criterion_steps,
        "criterion_s": run.criterion_s,
        "steps": run.steps,
        "train_s": run.train_s,
        "checks": [list(c) for c in run.checks],
        "final": {
            scenario: {key: getattr(results[learner].figures, key) for key in FINAL_FIGURES}
            for scenario, results in suite.results.items()
        },
    }


def iqm(values: np.ndarray) -> float:
    """The mean of the middle half (interquartile mean), as ``scipy.stats.trim_mean(x, 0.25)``."""
    ordered = np.sort(values)
    cut = int(np.floor(0.25 * len(ordered)))
    return float(np.mean(ordered[cut : len(ordered) - cut]))


def bootstrap_interval(values: np.ndarray, seed: int = 0) -> tuple[float, float]:
    """A 95 % percentile-bootstrap interval of the IQM, resampling the seeds."""
    rng = np.random.default_rng(seed)
    samples = rng.choice(values, size=(BOOTSTRAP_RESAMPLES, len(values)), replace=True)
    means = np.array([iqm(sample) for sample in samples])
    return float(np.percentile(means, 2.5)), float(np.percentile(means, 97.5))


def summarize(learner: str, runs: list[dict[str, Any]]) -> dict[str, Any]:
    met = [r for r in runs if r["criterion_steps"] is not None]
    summary: dict[str, Any] = {"learner": learner, "seeds": len(runs), "met": len(met)}
    for key in ("criterion_steps", "criterion_s"):
        values = np.array([r[key] for r in met], dtype=float)
        summary[key] = None
        if len(values):
            summary[key] = {
                "iqm": iqm(values),
                "interval": bootstrap_interval(values),
                "median": float(np.median(values)),
            }
    summary["no_collapse"] = sum(
        max(c[2] for c in r["checks"]) - r["checks"][-1][2] <= COLLAPSE_POINTS
        for r in runs
        if r["checks"]
    )
    summary["failed_seeds"] = [r["seed"] for r in runs if r["criterion_steps"] is None]
    summary["final"] = {
        scenario: {
            "crashes": sum(r["final"][scenario]["crashes"] for r in runs),
            "seeds_crashing": [r["seed"] for r in runs if r["final"][scenario]["crashes"]],
            **{
                f"median_{key}": float(np.median([r["final"][scenario][key] for r in runs]))
                for key in ("in_band_pct", "altitude_rms_ft", "heading_rms_deg")
            },
        }
        for scenario in runs[0]["final"]
    }
    return summary


def interval_text(figure: dict[str, Any] | None, spec: str) -> str:
    if figure is None:
        return "-"
    low, high = figure["interval"]
    return f"{figure['iqm']:{spec}} [{low:{spec}}, {high:{spec}}]"


def plot_curves(runs: list[dict[str, Any]], path: Path) -> None:
    fig, ax = plt.subplots(figsize=(12, 5))
    for learner in dict.fromkeys(r["learner"] for r in runs):
        mine = [r for r in runs if r["learner"] == learner and r["checks"]]
        steps = sorted({c[0] for r in mine for c in r["checks"]})
        # A run that stopped at the criterion holds its last value from then on.
        table = np.array(
            [[next((c[2] for c in r["checks"] if c[0] >= s), r["checks"][-1][2]) for s in steps]
             for r in mine]
        )  # fmt: skip
        low, median, high = np.percentile(table, [25, 50, 75], axis=0)
        seeds = f"median of {len(mine)} seeds" if len(mine) > 1 else "1 seed"
        (line,) = ax.plot(steps, median, label=f"{learner} ({seeds})")
        ax.fill_between(steps, low, high, color=line.get_color(), alpha=0.2)
    ax.axhline(train_c172.CRITERION_IN_BAND_PCT, color="grey", linestyle="--", linewidth=0.8)
    ax.set_xlabel("environment steps")
    ax.set_ylabel("time in band over 20 S1 episodes [%]")
    ax.set_ylim(0, 100)
    ax.legend(loc="upper left", bbox_to_anchor=(1.01, 1.0), fontsize="small")
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def write_results(runs: list[dict[str, Any]], args: argparse.Namespace) -> list[dict[str, Any]]:
    """``sweep.json`` and ``curves.png`` of the runs so far; the summaries per learner."""
    learners = [learner for learner in args.learners if any(r["learner"] == learner for r in runs)]
    summaries = [summarize(learner, [r for r in runs if r["learner"] == learner])
                 for learner in learners]  # fmt: skip
    (args.out / "sweep.json").write_text(
        json.dumps({"summaries": summaries, "runs": runs, "settings": vars(args)}, default=str)
    )
    plot_curves(runs, args.out / "curves.png")
    return summaries


def main() -> int:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--seeds", type=int, default=10)
    parser.add_argument("--learners", nargs="+", default=list(LEARNERS), choices=LEARNERS)
    parser.add_argument(
        "--sb3-seeds", type=int, default=None, help="seeds for SB3's learners (default: --seeds)"
    )
    parser.add_argument("--a2c-budget", type=int, default=1_000_000)
    parser.add_argument("--ppo-budget", type=int, default=400_000)
    parser.add_argument("--check-every", type=int, default=50_000)
    parser.add_argument("--num-envs", type=int, default=16)
    parser.add_argument(
        "--final-episodes", type=int, default=10, help="of each of S1-S3, for each final policy"
    )
    parser.add_argument("--workers", type=int, default=2, help="runs training at once")
    parser.add_argument("--out", type=Path, default=Path("runs/seed-sweep"))
    train_c172.add_settings_arguments(parser)
    train_c172.add_full_budget_argument(parser)
    args = parser.parse_args()
    settings = train_c172.settings_overrides(parser, args)
    sb3_seeds = args.seeds if args.sb3_seeds is None else args.sb3_seeds
    if min(args.seeds, sb3_seeds, args.workers, args.final_episodes) < 1:
        parser.error("--seeds, --sb3-seeds, --workers and --final-episodes must be >= 1")
    args.out.mkdir(parents=True, exist_ok=True)
    folder = tempfile.mkdtemp(prefix="seed-sweep-")
    jobs = [
        {
            "learner": learner,
            "seed": seed,
            "folder": folder,
            "args": {
                "budget": args.a2c_budget if "-a2c" in learner else args.ppo_budget,
                "check_every": args.check_every,
                "num_envs": args.num_envs,
                "full_budget": args.full_budget,
                "eval_workers": 1,
                "final_episodes": args.final_episodes,
                "settings": settings,
            },
        }
        for learner in args.learners
        for seed in range(sb3_seeds if learner.startswith("sb3-") else args.seeds)
    ]
    with multiprocessing.get_context("spawn").Pool(args.workers, maxtasksperchild=1) as pool:
        runs = []
        for done, run in enumerate(pool.imap(train_one, jobs), 1):
            runs.append(run)
            summaries = write_results(runs, args)  # after every run: a stopped sweep keeps them
            print(f"[{done}/{len(jobs)}] {run['learner']} seed {run['seed']}: criterion at "
                  f"{run['criterion_steps']} steps", flush=True)  # fmt: skip
    print(f"{'learner':<12} {'met':>7} {'steps to criterion: IQM [95 % CI]':>38} "
          f"{'wall s: IQM [95 % CI]':>28} {'no collapse':>12}")  # fmt: skip
    for s in summaries:
        steps = interval_text(s["criterion_steps"], ",.0f")
        wall = interval_text(s["criterion_s"], ".0f")
        print(
            f"{s['learner']:<12} {s['met']:>3}/{s['seeds']:<3} {steps:>38} {wall:>28} "
            f"{s['no_collapse']:>5}/{s['seeds']:<6}"
        )
    print(f"final policies, {args.final_episodes} episodes of each scenario from seed "
          f"{FINAL_FIRST_SEED}: median over seeds (crashes in all, seeds crashing)")  # fmt: skip
    for s in summaries:
        print(f"{s['learner']:<12}", "  ".join(
            f"{scenario} {f['median_in_band_pct']:5.1f} % in band, alt RMS "
            f"{f['median_altitude_rms_ft']:6.1f} ft ({f['crashes']}, {f['seeds_crashing']})"
            for scenario, f in s["final"].items()))  # fmt: skip
    print(f"wrote {args.out / 'sweep.json'} and {args.out / 'curves.png'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
