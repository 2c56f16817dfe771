"""A training run's records as it goes: a row per imitation epoch and per collection round
(``train.csv``), a row per validation (``validation.csv``), and their curves (``curves.png``). Each file is
rewritten whole and atomically after every row, so a killed run leaves them readable; a checkpoint holds
both lists, so a resumed run goes on writing where it stopped."""

from __future__ import annotations

import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from hmp.evaluation.curves import draw_curves
from hmp.evaluation.metrics import summarise
from hmp.learning.collect import Trajectory
from hmp.learning.runs import LOG_FIELDS, VALIDATION_FIELDS, write_csv
from pipeline.base.atomic import atomic_path


@dataclass
class RunLog:
    """The rows of one run folder's ``train.csv`` and ``validation.csv``."""

    out: Path
    variant: str
    """The network's variant, in the curves' title."""
    rounds: list[dict[str, Any]] = field(default_factory=list)
    validations: list[dict[str, Any]] = field(default_factory=list)

    def epoch(self, value_loss: float, rank_loss: float, started: float) -> None:
        """An imitation epoch's mean losses."""
        seconds = time.perf_counter() - started
        self.rounds.append({"phase": "il", "episodes": 0, "epsilon": 0.0, "loss": float(value_loss),
                            "rank_loss": float(rank_loss), "seconds": seconds})  # fmt: skip
        write_csv(self.out / "train.csv", LOG_FIELDS, self.rounds)  # imitation-only runs have no later round

    def round(
        self,
        phase: str,
        episodes: int,
        trajectories: Sequence[Trajectory],
        losses: Sequence[tuple[float, float]],
        started: float,
        epsilon: float = 0.0,
    ) -> None:
        """A collection round's outcomes and the mean losses of the SGD steps after it (none: NaN), with
        ``episodes`` of V-learning done."""
        metrics = summarise(t.result for t in trajectories)
        value_loss, rank_loss = np.mean(losses, axis=0) if len(losses) else (np.nan, np.nan)
        self.rounds.append({"phase": phase, "episodes": episodes, "epsilon": epsilon,
                            "loss": float(value_loss), "rank_loss": float(rank_loss),
                            "SR": metrics.success.value, "CR": metrics.collision.value,
                            "timeout": metrics.timeout.value, "WS": metrics.weighted_score,
                            "reward": float(np.mean([t.reward.sum() for t in trajectories])),
                            "seconds": time.perf_counter() - started})  # fmt: skip
        write_csv(self.out / "train.csv", LOG_FIELDS, self.rounds)

    def validation(self, row: dict[str, Any]) -> None:
        """A validation's metrics, and the curves drawn again."""
        self.validations.append(row)
        write_csv(self.out / "validation.csv", VALIDATION_FIELDS, self.validations)
        self.draw()

    def draw(self) -> None:
        """``curves.png`` from the rows so far."""
        with atomic_path(self.out / "curves.png") as tmp:
            draw_curves(self.rounds, self.validations, tmp, self.variant)
