"""V-learning settings compared on the validation split from one start (the speed-ups that change results,
and the SGD steps per episode at equal wall time).

The start is the protocol's imitation, trained once: ``hmp train`` with ``rl_episodes = 0`` (its 100 ORCA
demonstrations, imitation epochs and three DAgger rounds of 100 greedy episodes labelled by the ORCA robot),
a run folder whose V-learning has not begun, so that every V-learning setting may still change
(:data:`hmp.learning.runs.V_LEARNING_SETTINGS`). Each ``--variant NAME KEY=VALUE…`` copies that folder and
runs the protocol's V-learning (600 episodes, validations of 60 val episodes every 200, the best by WS kept)
with those ``[train]`` settings through ``hmp train``, one after the other on the whole machine, timing
each. Then every variant's kept network is evaluated on the whole val split against 3 crowds an episode
(``hmp evaluate --split val --crowds 3``, the 792 trials a decision takes: docs/learning.md; the test split
is never read) with the protocol's crowd, and the table, the Wilson intervals and each
variant's paired comparison with the first are printed.

Usage, after ``make train-data`` (it resumes where it stopped)::

    .venv/bin/python bench/v_settings.py --out runs/v-settings --variant protocol \
        --variant paper-steps train_batches=800 rl_episodes=96 validation_interval=32 \
        epsilon_decay_episodes=96 --variant stored-targets rl_targets=stored

(the paper's 100 SGD steps an episode, in the time the protocol's 6.25 take for 600 episodes; and
Algorithm 2's TD targets, stored when an episode ends, against the protocol's recomputed when sampled).
"""

from __future__ import annotations

import argparse
import csv
import json
import shutil
import subprocess
import sys
import time
import tomllib
from pathlib import Path

PROTOCOL = "configs/protocol.toml"
DATA = [f"data/{c}/shards" for c in ("helsinki", "kotka", "andorra", "london", "monaco", "moscow", "munich",
                                      "stockholm", "liechtenstein-country")]  # fmt: skip
SPLITS = "data/train-data/splits/splits.parquet"


def seed(out: Path, jobs: int) -> None:
    """The protocol's imitation in ``out``, V-learning not begun: ``hmp train`` without V-learning."""
    if (out / "final.pt").exists():
        return
    config = variant_config(out.parent, out.name, ["rl_episodes = 0"])
    train(config, out, jobs)


def train(config: Path, out: Path, jobs: int) -> None:
    """``hmp train`` of ``config`` into ``out`` (resumed if begun), on the train and val splits."""
    subprocess.run([sys.executable, "-m", "hmp", "train", "--config", str(config), "--data", *DATA,
                    "--splits", SPLITS, "--out", str(out), "--jobs", str(jobs)], check=True)  # fmt: skip


def toml_value(value: object) -> str:
    """A setting as TOML writes it: ``true``, ``800``, ``"stored"`` (a string in JSON's quotes, which TOML's
    basic strings read the same)."""
    if isinstance(value, bool):
        return str(value).lower()
    return json.dumps(value) if isinstance(value, str) else str(value)


def variant_config(out: Path, name: str, pairs: list[str]) -> Path:
    """The protocol with ``pairs`` in its ``[train]`` section, as a config file beside the runs."""
    changes = tomllib.loads("\n".join(pairs))
    text = f'base = "{Path(PROTOCOL).resolve()}"\n\n[train]\n' + "".join(
        f"{key} = {toml_value(value)}\n" for key, value in changes.items()
    )
    out.mkdir(parents=True, exist_ok=True)
    path = out / f"{name}.toml"
    path.write_text(text)
    return path


def round_minutes(run: Path) -> float:
    """The minutes of a run's V-learning rounds (collection and SGD), from its ``train.csv``: one row a
    round, kept through a resume (a checkpoint holds the rows), so a run killed and resumed is timed as
    one."""
    with (run / "train.csv").open(newline="") as rows:
        return sum(float(r["seconds"]) for r in csv.DictReader(rows) if r["phase"] == "rl") / 60


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument(
        "--out", type=Path, required=True, help="the folder of the seed and the variants' runs"
    )
    parser.add_argument("--variant", nargs="+", action="append", required=True, metavar="NAME [KEY=VALUE]")
    parser.add_argument("--jobs", type=int, default=2)
    parser.add_argument(
        "--crowds", type=int, default=3, help="crowds per val episode (3: the 792 trials a decision takes)"
    )
    args = parser.parse_args()
    start = args.out / "start"
    seed(start, args.jobs)
    policies = []
    for name, *pairs in args.variant:
        run = args.out / name
        config = variant_config(args.out, name, pairs)
        if not (run / "final.pt").exists() or not (run / "minutes.txt").exists():
            if not run.exists():
                # best.pt stays: the imitation is a candidate for the kept weights, as in the start
                shutil.copytree(start, run, ignore=shutil.ignore_patterns("final.pt"))
            began = time.perf_counter()
            train(config, run, args.jobs)
            minutes = (time.perf_counter() - began) / 60
            (run / "minutes.txt").write_text(f"{minutes:.1f}\n")
        print(f"{name}: {' '.join(pairs) or 'the protocol'}: V-learning's rounds took "
              f"{round_minutes(run):.1f} min, {(run / 'minutes.txt').read_text().strip()} min with its "
              "validations (the last call's wall time)")  # fmt: skip
        policies.append(f"{name}={run / 'best.pt'}")
    python = [sys.executable, "-m", "hmp"]
    subprocess.run([*python, "evaluate", "--config", PROTOCOL, "--data", *DATA, "--splits", SPLITS, "--split",
                    "val", "--agents", "12", "--policies", *policies, "--compare", args.variant[0][0],
                    "--crowds", str(args.crowds), "--out", str(args.out / "val"), "--jobs", str(args.jobs)],
                   check=True)  # fmt: skip


if __name__ == "__main__":
    main()
