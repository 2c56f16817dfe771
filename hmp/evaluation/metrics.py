"""The paper's navigation metrics from per-episode records, with 95 % Wilson intervals for the rates.

SR, CR and the timeout rate are fractions of all episodes; CR(e) is the fraction of all episodes that
ended hitting type e, so CR = CR(A) + CR(B) + CR(C) + CR(O). Time is the mean time to goal over the
successful episodes only. DD(e) is the mean robot–agent gap over every danger sample of type e (a step
whose smallest gap to that type was in [0, 0.30 m), see :mod:`hmp.sim.rollout`), pooled over episodes. Where
nothing is averaged (no success, no danger interaction) the value is NaN, never 0, so a table cannot show
a perfect time or distance that was never measured.

WS = SR − CR(A) − 4·CR(C) − 2·CR(B) − 0.5·CR(O) weights collisions by how bad they are (children worst).
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Sequence
from dataclasses import dataclass

import numpy as np
from scipy.stats import binomtest

from hmp.sim.rollout import LETTERS, EpisodeResult
from pipeline.frozen.dataset import city_of

WS_WEIGHTS = {"A": 1.0, "B": 2.0, "C": 4.0, "O": 0.5}
"""The weighted score's penalty per collision type."""
Z_95 = 1.959963984540054
"""The standard normal quantile of a two-sided 95 % interval."""


def wilson_interval(successes: int, n: int) -> tuple[float, float]:
    """The 95 % Wilson score interval of a binomial rate: sound at 0 and 1, unlike the normal
    approximation."""
    if n == 0:
        return (math.nan, math.nan)
    interval = binomtest(successes, n).proportion_ci(0.95, method="wilson")
    return (float(interval.low), float(interval.high))


@dataclass(frozen=True)
class Paired:
    """Two policies on the same trials: how many trials only one of them ended with an outcome, and the
    exact two-sided McNemar p-value of that split. Every policy of an evaluation meets the same crowds, so
    this sees a difference that two overlapping Wilson intervals cannot."""

    only_first: int
    only_second: int
    trials: int

    @property
    def p_value(self) -> float:
        """The exact McNemar test: the discordant trials' split against a fair coin."""
        n = self.only_first + self.only_second
        return float(binomtest(self.only_first, n, 0.5).pvalue) if n else 1.0


def paired(first: Sequence[EpisodeResult], second: Sequence[EpisodeResult], outcome: str) -> Paired:
    """Compare two policies' ``outcome`` (success, collision, timeout) trial by trial: their results in the
    same trial order, as :func:`hmp.evaluation.evaluate.evaluate` returns them."""
    pairs = [(x.outcome == outcome, y.outcome == outcome) for x, y in same_trials(first, second)]
    return Paired(sum(x and not y for x, y in pairs), sum(y and not x for x, y in pairs), len(pairs))


@dataclass(frozen=True)
class ScoreGap:
    """How much higher one policy's WS is than another's on the same trials, with the 95 % interval of that
    difference. WS is a mean of per-trial scores (:func:`trial_score`), so the paired differences' standard
    error tells an order of two weighted scores apart from the trials' noise."""

    difference: float
    interval: tuple[float, float]

    @property
    def apart(self) -> bool:
        """Whether the interval excludes 0: the order of the two scores is not the trials' noise."""
        low, high = self.interval
        return low > 0 or high < 0

    @property
    def span(self) -> str:
        """The interval as the reports print it: ``95 % -0.073 to +0.021``."""
        return "95 % {:+.3f} to {:+.3f}".format(*self.interval)


def trial_score(result: EpisodeResult) -> float:
    """One trial's share of WS: 1 for a success, minus the weight of what it hit (0 for no hit)."""
    return float(result.outcome == "success") - WS_WEIGHTS.get(result.hit or "", 0.0)


def score_gap(first: Sequence[EpisodeResult], second: Sequence[EpisodeResult]) -> ScoreGap:
    """``first``'s WS minus ``second``'s, trial by trial (results in the same trial order)."""
    gaps = np.array([trial_score(x) - trial_score(y) for x, y in same_trials(first, second)])
    half = Z_95 * float(gaps.std(ddof=1)) / math.sqrt(len(gaps)) if len(gaps) > 1 else math.nan
    mean = float(gaps.mean()) if len(gaps) else math.nan
    return ScoreGap(mean, (mean - half, mean + half))


def same_trials(
    first: Sequence[EpisodeResult], second: Sequence[EpisodeResult]
) -> list[tuple[EpisodeResult, EpisodeResult]]:
    """The two policies' results paired trial by trial; refused unless they are of the same trials."""
    if [r.episode_id for r in first] != [r.episode_id for r in second]:
        raise ValueError("a paired comparison needs both policies' results on the same trials, in order")
    return list(zip(first, second, strict=True))


@dataclass(frozen=True)
class Rate:
    """A fraction of episodes and its 95 % Wilson interval."""

    count: int
    n: int

    @property
    def value(self) -> float:
        return self.count / self.n if self.n else math.nan

    @property
    def interval(self) -> tuple[float, float]:
        return wilson_interval(self.count, self.n)


@dataclass(frozen=True)
class Metrics:
    """The paper's metrics of one policy over a set of episodes."""

    episodes: int
    success: Rate
    collision: Rate
    collision_by_type: dict[str, Rate]
    """CR(A), CR(B), CR(C), CR(O)."""
    timeout: Rate
    time_s: float
    """Mean time to goal of the successes (NaN without any)."""
    danger_m: dict[str, float]
    """DD(A), DD(B), DD(C) (NaN where no danger interaction happened)."""
    danger_samples: dict[str, int]

    @property
    def weighted_score(self) -> float:
        """WS = SR − CR(A) − 4·CR(C) − 2·CR(B) − 0.5·CR(O)."""
        penalty = sum(w * self.collision_by_type[e].value for e, w in WS_WEIGHTS.items())
        return self.success.value - penalty

    def row(self) -> dict[str, float]:
        """Flat numbers by the paper's column names (SR, CR, CR(A), ..., Time, DD(A), ..., WS)."""
        out = {"episodes": float(self.episodes), "SR": self.success.value, "CR": self.collision.value}
        out |= {f"CR({e})": rate.value for e, rate in self.collision_by_type.items()}
        out |= {"timeout": self.timeout.value, "Time": self.time_s}
        out |= {f"DD({e})": d for e, d in self.danger_m.items()}
        out["WS"] = self.weighted_score
        return out


def summarise(results: Iterable[EpisodeResult]) -> Metrics:
    """The metrics of a set of episode results (of one policy)."""
    results = list(results)
    n = len(results)
    outcomes = [r.outcome for r in results]
    by_type = {e: Rate(sum(r.hit == e for r in results), n) for e in LETTERS}
    times = [r.elapsed_s for r in results if r.outcome == "success"]
    agent_letters: Sequence[str] = LETTERS[:-1]
    danger = {e: [g for r in results for g in r.danger_m.get(e, ())] for e in agent_letters}
    return Metrics(
        episodes=n,
        success=Rate(outcomes.count("success"), n),
        collision=Rate(outcomes.count("collision"), n),
        collision_by_type=by_type,
        timeout=Rate(outcomes.count("timeout"), n),
        time_s=float(np.mean(times)) if times else math.nan,
        danger_m={e: float(np.mean(g)) if g else math.nan for e, g in danger.items()},
        danger_samples={e: len(g) for e, g in danger.items()},
    )


TABLE_ROWS = (
    "SR",
    "CR",
    "CR(A)",
    "CR(B)",
    "CR(C)",
    "CR(O)",
    "timeout",
    "Time",
    "DD(A)",
    "DD(B)",
    "DD(C)",
    "WS",
)
"""The table's rows in the paper's order (timeout added)."""
ROW_LABELS = {"Time": "Time (s)", "DD(A)": "DD(A) (m)", "DD(B)": "DD(B) (m)", "DD(C)": "DD(C) (m)"}
"""How a table prints a row: with its unit where it has one (the rates have none)."""


def table_cell(value: float) -> str:
    """A metric as the tables print it: three decimals, a dash where nothing was measured (NaN)."""
    return "—" if math.isnan(value) else f"{value:.3f}"


def markdown_table(by_policy: dict[str, Metrics]) -> str:
    """One column per policy, one row per metric, as in the paper's tables."""
    names = list(by_policy)
    rows = {name: m.row() for name, m in by_policy.items()}
    lines = ["| metric | " + " | ".join(names) + " |", "|---|" + "---:|" * len(names)]
    lines.append("| episodes | " + " | ".join(str(by_policy[n].episodes) for n in names) + " |")
    for key in TABLE_ROWS:
        cells = (table_cell(rows[n][key]) for n in names)
        lines.append(f"| {ROW_LABELS.get(key, key)} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def per_city_table(results: dict[str, list[EpisodeResult]]) -> str:
    """Under a pooled table: each city's SR / CR / timeout for every policy, with its trials (a pooled rate
    over cities of very different sizes says little of any one of them)."""
    names = list(results)
    by_city: dict[str, dict[str, list[EpisodeResult]]] = {}
    for name in names:
        for r in results[name]:
            by_city.setdefault(city_of(r.episode_id), {}).setdefault(name, []).append(r)
    lines = ["| city | trials | " + " | ".join(names) + " |", "|---|---:|" + "---:|" * len(names)]
    for city in sorted(by_city):
        cells = [summarise(by_city[city][n]).row() for n in names]
        text = " | ".join(f"{c['SR']:.3f} / {c['CR']:.3f} / {c['timeout']:.3f}" for c in cells)
        lines.append(f"| {city} | {len(by_city[city][names[0]])} | {text} |")
    return "\n".join(lines)
