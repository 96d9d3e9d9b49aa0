"""Keeping the best policy of a training run by a deterministic evaluation in S1, as
Stable-Baselines3's ``EvalCallback`` keeps its best model (``skybridge agent train
--eval-every``)."""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from agent.evaluation import SCENARIOS, PolicySpec, evaluate
from agent.policy import load_policy
from agent.save_util import atomic_write_text
from agent.trainer import Trainer

BEST_POLICY_NAME = "best.pt"
EVALUATIONS_NAME = "evaluations.json"
# The seed task's criterion, over 20 seeded S1 episodes (seeds 0-19): no crash, and at least
# this much of the time within the band.
CRITERION_EPISODES = 20
CRITERION_IN_BAND_PCT = 95.0


def meets_criterion(crashes: int, in_band_pct: float) -> bool:
    return crashes == 0 and in_band_pct >= CRITERION_IN_BAND_PCT


@dataclass
class BestPolicy:
    """Every ``every`` steps the deterministic policy flies ``episodes`` seeded S1 episodes (seeds
    0 ..), and the best so far is kept as ``folder / BEST_POLICY_NAME``: fewest crashes, then
    most time in band, as Stable-Baselines3's ``EvalCallback`` keeps its best model. Every
    evaluation is appended to ``folder / EVALUATIONS_NAME``, from which a resumed run goes on.
    An evaluation of at least :data:`CRITERION_EPISODES` that meets the criterion tells the
    trainer (:meth:`agent.trainer.Trainer.criterion_met`)."""

    folder: Path
    every: int
    episodes: int
    metadata: dict[str, Any]
    evaluations: list[dict[str, Any]] = field(default_factory=list)

    @classmethod
    def resumed(
        cls, folder: Path, every: int, episodes: int, metadata: dict[str, Any]
    ) -> BestPolicy:
        """Going on from ``folder``'s evaluations: the best of the run's first part stays."""
        path = folder / EVALUATIONS_NAME
        evaluations = json.loads(path.read_text()) if path.is_file() else []
        return cls(folder, every, episodes, metadata, evaluations)

    @staticmethod
    def score(evaluation: dict[str, Any]) -> tuple[int, float]:
        return -evaluation["crashes"], evaluation["in_band_pct"]

    def due(self, global_step: int) -> bool:
        done = self.evaluations[-1]["global_step"] // self.every if self.evaluations else 0
        return global_step // self.every > done

    def __call__(self, trainer: Trainer) -> dict[str, Any]:
        """Evaluate ``trainer``'s policy now; the evaluation's record."""
        path = trainer.save_policy(self.folder / "evaluated.pt", **self.metadata)
        figures = evaluate(
            PolicySpec("file", str(path)),
            SCENARIOS["S1"],
            range(self.episodes),
            workers=1,
            loader=load_policy,
        ).figures
        record = {
            "global_step": trainer.global_step,
            "crashes": figures.crashes,
            "in_band_pct": figures.in_band_pct,
        }
        if self.episodes >= CRITERION_EPISODES and meets_criterion(
            figures.crashes, figures.in_band_pct
        ):
            trainer.criterion_met()
        record["best"] = all(self.score(record) > self.score(e) for e in self.evaluations)
        self.evaluations.append(record)
        atomic_write_text(json.dumps(self.evaluations), self.folder / EVALUATIONS_NAME)
        if record["best"]:
            path.replace(self.folder / BEST_POLICY_NAME)
        else:
            path.unlink()
        return record
