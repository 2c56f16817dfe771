"""Training curves like the paper's figure: success rate, collision rate, reward and weighted score, for the
training episodes (a moving average over rounds) and for each validation on the val split."""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure

PANELS = (
    ("SR", "success rate"),
    ("CR", "collision rate"),
    ("reward", "episode reward"),
    ("WS", "weighted score"),
)


def moving_average(values: np.ndarray, window: int) -> np.ndarray:
    """Trailing mean over up to ``window`` values (shorter at the start, so the curve starts at round 1)."""
    sums = np.cumsum(np.insert(values, 0, 0.0))
    counts = np.minimum(np.arange(1, len(values) + 1), window)
    return (sums[1:] - sums[np.maximum(np.arange(1, len(values) + 1) - window, 0)]) / counts


def draw_curves(
    log: Sequence[dict[str, Any]], validations: Sequence[dict[str, Any]], path: Path, title: str
) -> None:
    """Four panels over V-learning episodes; validation points at their episode counts."""
    rounds = [row for row in log if row["phase"] == "rl"]
    figure = Figure(figsize=(10, 6.5), dpi=100)
    FigureCanvasAgg(figure)
    axes = figure.subplots(2, 2, sharex=True)
    x = np.array([row["episodes"] for row in rounds], dtype=float)
    for ax, (key, label) in zip(axes.flat, PANELS, strict=True):
        if len(rounds):
            values = np.array([row.get(key, np.nan) for row in rounds], dtype=float)
            ax.plot(x, moving_average(values, 10), color="#4e79a7", label="train (10-round mean)")
        checked = [v for v in validations if key in v]
        if checked:
            ax.plot([v["episodes"] for v in checked], [v[key] for v in checked], "o-", color="#e15759",
                    label="validation", ms=4)  # fmt: skip
        ax.set_ylabel(label)
        ax.grid(alpha=0.3)
    for ax in axes[1]:
        ax.set_xlabel("V-learning episodes")
    axes[0, 0].legend(fontsize=8, loc="lower right")
    figure.suptitle(f"{title}: training curves")
    figure.tight_layout()
    figure.savefig(path, format="png")
