"""The comparison table of an evaluation, as the paper prints it, in every form a reader needs.

One column per policy, one row per metric (:data:`hmp.evaluation.metrics.TABLE_ROWS`): ``table.md``
(Markdown), ``table.csv``, ``table.tex`` (booktabs, the best value of each row in bold as in the paper),
``metrics.json`` (every number, with the 95 % Wilson intervals of the rates and the sample counts) and
``bars.png`` (SR, CR and WS per policy, the rates with their intervals). Best means highest for SR, DD
and WS (a larger danger distance keeps the robot farther from the agent it is close to) and lowest for the
collision and timeout rates and the time to goal; ties are all bold, NaN never is.
"""

from __future__ import annotations

import csv
import io
import math
from pathlib import Path

import numpy as np
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure

from hmp.evaluation.metrics import ROW_LABELS, TABLE_ROWS, Metrics, markdown_table, per_city_table
from hmp.sim.rollout import EpisodeResult
from pipeline.base.atomic import atomic_path, write_bytes, write_json

HIGHER_IS_BETTER = {"SR", "DD(A)", "DD(B)", "DD(C)", "WS"}
"""Rows whose best value is the largest; every other row's best is the smallest."""
LATEX_NAMES = {**ROW_LABELS, "timeout": "Timeout"}


def best_of(values: list[float], row: str) -> set[int]:
    """Column indices holding a row's best value (none if every value is NaN)."""
    finite = [v for v in values if not math.isnan(v)]
    if not finite:
        return set()
    best = max(finite) if row in HIGHER_IS_BETTER else min(finite)
    return {i for i, v in enumerate(values) if v == best}


def latex_table(by_policy: dict[str, Metrics], caption: str) -> str:
    """A booktabs table, best of each row in bold (as the paper's Table 1)."""
    names = list(by_policy)
    rows = {name: m.row() for name, m in by_policy.items()}
    lines = [
        r"\begin{table}[t]",
        r"\centering",
        rf"\caption{{{caption}}}",
        r"\begin{tabular}{l" + "r" * len(names) + "}",
        r"\toprule",
        "Metric & " + " & ".join(n.replace("_", r"\_") for n in names) + r" \\",
        r"\midrule",
    ]
    for key in TABLE_ROWS:
        values = [rows[n][key] for n in names]
        bold = best_of(values, key)
        cells = [
            "--" if math.isnan(v) else (rf"\textbf{{{v:.3f}}}" if i in bold else f"{v:.3f}")
            for i, v in enumerate(values)
        ]
        lines.append(f"{LATEX_NAMES.get(key, key)} & " + " & ".join(cells) + r" \\")
    lines += [r"\bottomrule", r"\end{tabular}", r"\end{table}"]
    return "\n".join(lines) + "\n"


def csv_table(by_policy: dict[str, Metrics]) -> str:
    names = list(by_policy)
    rows = {name: m.row() for name, m in by_policy.items()}
    buffer = io.StringIO()
    writer = csv.writer(buffer, lineterminator="\n")
    writer.writerow(["metric", *names])
    for key in ("episodes", *TABLE_ROWS):
        writer.writerow([key, *(repr(rows[n][key]) for n in names)])
    return buffer.getvalue()


def numbers(by_policy: dict[str, Metrics]) -> dict:
    """Every number of the table with intervals and counts, for ``metrics.json``."""
    out = {}
    for name, m in by_policy.items():
        rates = {"SR": m.success, "CR": m.collision, "timeout": m.timeout}
        rates |= {f"CR({e})": rate for e, rate in m.collision_by_type.items()}
        out[name] = {
            "metrics": {k: (None if math.isnan(v) else v) for k, v in m.row().items()},
            "intervals_95": {k: list(r.interval) for k, r in rates.items()},
            "counts": {k: r.count for k, r in rates.items()},
            "danger_samples": m.danger_samples,
        }
    return out


def bar_chart(by_policy: dict[str, Metrics], path: Path, title: str) -> None:
    """SR, CR and WS per policy; the rates with their 95 % Wilson intervals."""
    names = list(by_policy)
    figure = Figure(figsize=(max(5.0, 1.6 * len(names) + 2), 3.6), dpi=120)
    FigureCanvasAgg(figure)
    ax = figure.subplots()
    x = np.arange(len(names))
    width = 0.26
    for offset, (label, colour) in zip((-width, 0.0, width), (("SR", "#59a14f"), ("CR", "#e15759"),
                                                              ("WS", "#4e79a7")), strict=True):  # fmt: skip
        values = np.array([by_policy[n].row()[label] for n in names])
        errors = None
        if label != "WS":
            rate = {n: by_policy[n].success if label == "SR" else by_policy[n].collision for n in names}
            low = np.array([rate[n].interval[0] for n in names])
            high = np.array([rate[n].interval[1] for n in names])
            errors = np.clip(np.vstack([values - low, high - values]), 0.0, None)  # rounding at 0 and 1
        ax.bar(x + offset, values, width, yerr=errors, capsize=3, color=colour, label=label)
    ax.axhline(0.0, color="black", lw=0.8)
    ax.set_xticks(x, names)
    ax.set_ylabel("rate / score")
    ax.set_title(title, fontsize=10)
    ax.legend(fontsize=8, ncols=3)
    ax.grid(axis="y", alpha=0.3)
    figure.tight_layout()
    with atomic_path(path) as tmp:
        figure.savefig(tmp, format="png")


def write_report(
    by_policy: dict[str, Metrics],
    out: Path,
    title: str,
    results: dict[str, list[EpisodeResult]] | None = None,
) -> dict[str, Path]:
    """Every form of the table into ``out``; the paths written, by form. With the ``results`` the table
    came from, ``table.md`` also has a row per city (SR / CR / timeout)."""
    paths = {kind: out / name for kind, name in (("markdown", "table.md"), ("csv", "table.csv"),
             ("latex", "table.tex"), ("json", "metrics.json"), ("chart", "bars.png"))}  # fmt: skip
    cities = "" if results is None else "\n\nPer city (SR / CR / timeout):\n\n" + per_city_table(results)
    write_bytes(paths["markdown"], (f"{title}\n\n" + markdown_table(by_policy) + cities + "\n").encode())
    write_bytes(paths["csv"], csv_table(by_policy).encode())
    write_bytes(paths["latex"], latex_table(by_policy, title).encode())
    write_json(paths["json"], {"title": title, "policies": numbers(by_policy)})
    bar_chart(by_policy, paths["chart"], title)
    return paths
