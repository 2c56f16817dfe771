"""V-learning settings compared on the validation split from one start (the speed-ups that change results).

Seeds one run folder in V-learning: the shipped HMP-DRL's weights (``reports/models/hmp-drl.pt``, the
protocol's imitation and 200 V-learning episodes), a replay memory and stored choices from the protocol's
100 ORCA demonstrations and its three DAgger rounds of 100 greedy episodes labelled by the ORCA robot. Each
``--variant NAME KEY=VALUE…`` copies that folder and runs the protocol's V-learning (600 episodes,
validations of 60 val episodes every 200, the best by WS kept) with those ``[train]`` settings through
``hmp train``, one after the other on the whole machine, timing each. Then every variant's kept network is
evaluated on the whole val split (``hmp evaluate --split val``; the test split is never read) with the
protocol's crowd, and the table, the Wilson intervals and each variant's paired comparison with the first
are printed.

Usage: ``.venv/bin/python bench/v_settings.py --out runs/v-settings --variant protocol --variant fast
collect_while_learning=true rl_rank_states=16`` after ``make train-data``; it resumes where it stopped.
"""

from __future__ import annotations

import argparse
import json
import shutil
import subprocess
import sys
import time
import tomllib
from pathlib import Path

from hmp.data import DataSpec
from hmp.learning.config import HmpConfig, load_config
from hmp.learning.runs import load_checkpoint
from hmp.learning.saved import load_model
from hmp.learning.train import Run
from pipeline.base.backends import Backend, session

PROTOCOL = "configs/protocol.toml"
DATA = [f"data/{c}/shards" for c in ("helsinki", "kotka", "andorra", "london", "monaco", "moscow", "munich",
                                      "stockholm", "liechtenstein-country")]  # fmt: skip
SPLITS = "data/train-data/splits/splits.parquet"


def seed(out: Path, data: DataSpec, config: HmpConfig, model: Path) -> None:
    """A run folder whose checkpoint is V-learning's start: the model's weights, the demonstrations'
    memory and choices, the DAgger rounds' choices."""
    if load_checkpoint(out / "checkpoints") is not None:
        return
    cfg = config.train
    with session(Backend(jobs=cfg.workers or 2)):
        run = Run(out, data, config, Backend(jobs=cfg.workers or 2), progress=True)
        out.mkdir(parents=True, exist_ok=True)
        weights = load_model(model).net.state_dict()
        run.net.load_state_dict(weights)
        run.target.load_state_dict(weights)
        run.demonstrations()
        for round_ in range(cfg.dagger_rounds):
            run.label_greedy(
                2, round_ * cfg.dagger_episodes, cfg.dagger_episodes, f"DAgger {round_ + 1}", "dagger"
            )
        run.phase, run.dagger_done = "rl", cfg.dagger_rounds
        run.il_epochs_done = cfg.il_epochs + cfg.dagger_rounds * cfg.dagger_epochs
        run.optimiser = run._optimiser(cfg.rl_lr)
        run.save()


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
    path = out / f"{name}.toml"
    path.write_text(text)
    return path


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument(
        "--out", type=Path, required=True, help="the folder of the seed and the variants' runs"
    )
    parser.add_argument("--model", type=Path, default=Path("reports/models/hmp-drl.pt"))
    parser.add_argument("--variant", nargs="+", action="append", required=True, metavar="NAME [KEY=VALUE]")
    parser.add_argument("--jobs", type=int, default=2)
    args = parser.parse_args()
    data = DataSpec(tuple(Path(d) for d in DATA), Path(SPLITS))
    protocol = load_config(PROTOCOL)
    start = args.out / "start"
    seed(start, data, protocol, args.model)
    python = [sys.executable, "-m", "hmp"]
    policies = []
    for name, *pairs in args.variant:
        run = args.out / name
        config = variant_config(args.out, name, pairs)
        if not (run / "final.pt").exists():
            if not run.exists():
                shutil.copytree(start / "checkpoints", run / "checkpoints")
            began = time.perf_counter()
            subprocess.run([*python, "train", "--config", str(config), "--data", *DATA, "--splits", SPLITS,
                            "--out", str(run), "--jobs", str(args.jobs)], check=True)  # fmt: skip
            minutes = (time.perf_counter() - began) / 60
            (run / "minutes.txt").write_text(f"{minutes:.1f}\n")
        print(f"{name}: {' '.join(pairs) or 'the protocol'}: V-learning took "
              f"{(run / 'minutes.txt').read_text().strip()} min")  # fmt: skip
        policies.append(f"{name}={run / 'best.pt'}")
    subprocess.run([*python, "evaluate", "--config", PROTOCOL, "--data", *DATA, "--splits", SPLITS, "--split",
                    "val", "--agents", "12", "--policies", *policies, "--compare", args.variant[0][0],
                    "--out", str(args.out / "val"), "--jobs", str(args.jobs)], check=True)  # fmt: skip


if __name__ == "__main__":
    main()
