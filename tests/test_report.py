"""The comparison table in Markdown, CSV, LaTeX (best in bold), JSON and a chart, from known records."""

from __future__ import annotations

import json
from pathlib import Path

import imageio.v2 as imageio

from hmp.evaluation.metrics import summarise
from hmp.evaluation.report import best_of, latex_table, write_report
from tests.test_metrics import episode


def tables():
    careful = summarise(
        [episode("success", time_s=70.0), episode("success", time_s=90.0), episode("timeout")]
    )
    reckless = summarise(
        [episode("success", time_s=50.0), episode("collision", "C"), episode("collision", "A")]
    )
    return {"careful": careful, "reckless": reckless}


def test_the_best_of_each_row_is_bold_in_the_direction_that_row_is_better() -> None:
    tex = latex_table(tables(), "demo")
    lines = {line.split(" & ")[0]: line for line in tex.splitlines() if " & " in line}
    assert r"\textbf{0.667}" in lines["SR"].split(" & ")[1]  # higher success wins
    assert r"\textbf{0.000}" in lines["CR"].split(" & ")[1]  # lower collisions win
    assert r"\textbf{50.000}" in lines["Time (s)"].split(" & ")[2]  # the faster successes win
    assert lines["DD(A) (m)"].count("--") == 2  # no danger interaction: neither value, nothing bold
    assert tex.startswith(r"\begin{table}") and r"\toprule" in tex and r"\bottomrule" in tex


def test_ties_are_all_bold_and_nan_never() -> None:
    assert best_of([0.5, 0.5, 0.2], "SR") == {0, 1}
    assert best_of([float("nan"), 3.0], "Time") == {1}
    assert best_of([float("nan")] * 2, "WS") == set()


def test_every_form_is_written(tmp_path: Path) -> None:
    paths = write_report(tables(), tmp_path, "test split, 3 episodes")
    numbers = json.loads(paths["json"].read_text())["policies"]
    assert numbers["reckless"]["counts"]["CR(C)"] == 1 and numbers["careful"]["metrics"]["Time"] == 80.0
    low, high = numbers["careful"]["intervals_95"]["SR"]
    assert low < 2 / 3 < high
    assert numbers["careful"]["metrics"]["DD(A)"] is None  # NaN is written as null, valid JSON
    assert "| SR | 0.667 | 0.333 |" in paths["markdown"].read_text()
    assert paths["csv"].read_text().splitlines()[0] == "metric,careful,reckless"
    assert imageio.imread(paths["chart"]).ndim == 3
