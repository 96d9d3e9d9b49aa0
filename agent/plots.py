"""Training curves as a PNG."""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path
from typing import Any

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt


def plot_training(history: Sequence[dict[str, Any]], path: str | Path, title: str) -> Path:
    """Return, time in band (or, for envs that report ``is_success``, the success rate) and the
    losses against environment steps."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    steps = [record["global_step"] for record in history]

    def series(key: str) -> tuple[list[int], list[float]]:
        pairs = [(s, r[key]) for s, r in zip(steps, history, strict=True) if r.get(key) is not None]
        return [s for s, _ in pairs], [v for _, v in pairs]

    figure, axes = plt.subplots(3, 1, figsize=(9, 8), sharex=True)
    axes[0].plot(*series("mean_return"), ".", markersize=3)
    axes[0].set_ylabel("episode return")
    success = any(r.get("success_pct") is not None for r in history)
    key, label = ("success_pct", "success %") if success else ("in_band_pct", "time in band %")
    axes[1].plot(*series(key), ".", markersize=3, color="tab:green")
    axes[1].set_ylabel(label)
    axes[1].set_ylim(-2, 102)
    for name in sorted(history[0]["losses"]) if history else ():
        axes[2].plot(steps, [r["losses"][name] for r in history], label=name, linewidth=0.8)
    axes[2].set_yscale("symlog", linthresh=1e-3)
    axes[2].set_ylabel("losses")
    axes[2].legend(fontsize=7, ncol=3)
    axes[2].set_xlabel("environment steps")
    figure.suptitle(title)
    figure.tight_layout()
    figure.savefig(path, dpi=110)
    plt.close(figure)
    return path
