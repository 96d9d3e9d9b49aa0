"""Training curves as a PNG."""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path
from typing import Any

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt


def plot_training(history: Sequence[dict[str, Any]], path: str | Path, title: str) -> Path:
    """Return, time in band (or, for envs that report ``is_success``, the success rate; neither
    where the records have none) and the losses against environment steps."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    steps = [record["global_step"] for record in history]

    def series(key: str) -> tuple[list[int], list[float]]:
        pairs = [(s, r[key]) for s, r in zip(steps, history, strict=True) if r.get(key) is not None]
        return [s for s, _ in pairs], [v for _, v in pairs]

    # Time in band is the C172's figure, success % the drone's; the swarm's records have neither.
    success = any(r.get("success_pct") is not None for r in history)
    key, label = ("success_pct", "success %") if success else ("in_band_pct", "time in band %")
    rate = any(r.get(key) is not None for r in history)
    figure, axes = plt.subplots(2 + rate, 1, figsize=(9, 5.5 + 2.5 * rate), sharex=True)
    axes[0].plot(*series("mean_return"), ".", markersize=3)
    axes[0].set_ylabel("episode return")
    if rate:
        axes[1].plot(*series(key), ".", markersize=3, color="tab:green")
        axes[1].set_ylabel(label)
        axes[1].set_ylim(-2, 102)
    # The last record names every loss (MADDPG's first records, before it learns, have none).
    for name in sorted(history[-1]["losses"]) if history else ():
        losses = [r["losses"].get(name, float("nan")) for r in history]
        axes[-1].plot(steps, losses, label=name, linewidth=0.8)
    axes[-1].set_yscale("symlog", linthresh=1e-3)
    axes[-1].set_ylabel("losses")
    axes[-1].legend(fontsize=7, ncol=3)
    axes[-1].set_xlabel("environment steps")
    figure.suptitle(title)
    figure.tight_layout()
    figure.savefig(path, dpi=110)
    plt.close(figure)
    return path
