"""Training records as TensorBoard scalars, in Stable-Baselines3's groups, so that
``tensorboard --logdir runs/`` shows every run beside the others.

A record is one of :class:`agent.trainer.Trainer`'s or :class:`agent.maddpg.MADDPG`'s history
entries; each becomes scalars at its ``global_step``:

* ``rollout/``: the episodes that ended in the update (return, length, time in band, failures,
  success rate), where the sim reports them;
* ``train/``: every loss, the learning rate and the Gaussian actor's standard deviation;
* ``time/steps_per_s``;
* ``agents/<agent>/``: MADDPG's figures per agent (return and losses).
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

from torch.utils.tensorboard import SummaryWriter

ROLLOUT_FIGURES = ("mean_return", "mean_length", "in_band_pct", "failures", "success_pct")
TRAIN_FIGURES = ("learning_rate", "action_std")


def scalars(record: dict[str, Any]) -> dict[str, float]:
    """The tagged scalars of one training record (figures the record has no value for left
    out)."""
    tagged = {f"rollout/{key}": record.get(key) for key in ROLLOUT_FIGURES}
    tagged |= {f"train/{key}": record.get(key) for key in TRAIN_FIGURES}
    tagged |= {f"train/{name}": value for name, value in record["losses"].items()}
    tagged["time/steps_per_s"] = record["steps_per_s"]
    for agent, figures in record.get("agents", {}).items():
        tagged |= {f"agents/{agent}/{name}": value for name, value in figures.items()}
    return {tag: float(value) for tag, value in tagged.items() if value is not None}


class TensorBoardLog:
    """Writes records into ``folder`` (an event file beside the run's others). TensorBoard
    drops the events that earlier files hold from ``purge_step`` on: a run resumed from its
    last checkpoint passes the step after it, so that the updates a killed try made past that
    checkpoint, which the resumed run makes again, are not plotted twice."""

    def __init__(self, folder: str | Path, purge_step: int | None = None) -> None:
        self.writer = SummaryWriter(str(folder), purge_step=purge_step, flush_secs=10)

    def __call__(self, record: dict[str, Any]) -> None:
        for tag, value in scalars(record).items():
            self.writer.add_scalar(tag, value, record["global_step"])

    def close(self) -> None:
        self.writer.close()
