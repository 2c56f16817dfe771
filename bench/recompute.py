"""Redo a sample of a finished run's items in a scratch folder and compare the outputs byte for byte.

A run that was killed and resumed must leave the outputs an uninterrupted run would: this checks it at any
size without a second whole run. The scratch city folder links the stage's upstream folders to the run's,
so each sampled item reads exactly what it read in the run; the stage's own outputs are written afresh and
compared with the run's files. For stages without a per-run environment (classify, occupancy, filter,
previews, pairs).

Usage: ``.venv/bin/python bench/recompute.py CITY [--stages classify,occupancy,pairs] [--sample 100]``
"""

from __future__ import annotations

import argparse
import shutil
import tempfile
from pathlib import Path

import numpy as np

from pipeline.base import environment
from pipeline.jobs.ledger import Ledger
from pipeline.jobs.runner import Pipeline
from pipeline.jobs.stage import StageContext
from pipeline.recipe import load_recipe
from pipeline.stages import all_stages
from pipeline.tileserver.extracts import with_extract_region


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("city")
    parser.add_argument("--stages", default="classify,occupancy,pairs")
    parser.add_argument("--sample", type=int, default=100)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--items", default="", help="these items (comma-separated) as well as the sample")
    args = parser.parse_args()
    recipe = with_extract_region(load_recipe(args.city))
    pipeline = Pipeline(recipe, all_stages(), environment.data_dir())
    city_dir = pipeline.city_dir
    ledger = Ledger(city_dir / "ledger.sqlite")
    scratch = Path(tempfile.mkdtemp(prefix="recompute-"))
    try:
        for name in args.stages.split(","):
            stage = pipeline.by_name[name]
            upstream = {up: ledger.done(up, pipeline.fingerprints[up]) for up in stage.upstream}
            done = ledger.done(name, pipeline.fingerprints[name])
            work = scratch / name / recipe.name
            work.mkdir(parents=True)
            for folder in city_dir.iterdir():
                if folder.is_dir() and folder.name != name:
                    (work / folder.name).symlink_to(folder.resolve())
            ctx = StageContext(recipe, work, upstream)
            items = stage.items(ctx)
            rng = np.random.default_rng(args.seed)
            sample = sorted(rng.choice(sorted(done), size=min(args.sample, len(done)), replace=False))
            sample = sorted({*sample, *(i for i in args.items.split(",") if i in done)})
            same = 0
            for item in sample:
                outputs = stage.run_item(ctx, None, item, items[item])
                for path in outputs:
                    original = city_dir / path.relative_to(work)
                    if original.read_bytes() != path.read_bytes():
                        raise SystemExit(f"{name}: {item}: {original} differs from a fresh run")
                same += 1
            print(f"{name}: {same} of {len(done)} items redone, every output byte-identical to the run's")
    finally:
        ledger.close()
        shutil.rmtree(scratch)


if __name__ == "__main__":
    main()
