"""Speed-up from 1 to 2 workers with each backend (loky, Dask LocalCluster), in one run.

Re-runs every stage after fetch (classify, occupancy, filter, previews, pairs, shards, splits, card) on a
copy of the Helsinki dataset with ``--force classify``, so that the work is the same CPU-bound work each
time and no tile server is involved. Reported: wall seconds and the speed-up over 1 loky worker. Dask's
times include starting its local cluster (about a second), which a long run amortises.

Needs ``make dataset CITY=helsinki`` first. Usage: ``.venv/bin/python bench/scale.py``
"""

from __future__ import annotations

import shutil
import tempfile
import time
from pathlib import Path

from pipeline.base.backends import Backend
from pipeline.jobs.runner import Pipeline
from pipeline.recipe import load_recipe
from pipeline.stages import all_stages


def main() -> None:
    source = Path("data/helsinki")
    if not (source / "ledger.sqlite").exists():
        raise SystemExit("run `make dataset CITY=helsinki` first")
    recipe = load_recipe("helsinki")
    work = Path(tempfile.mkdtemp(prefix="bench-scale-"))
    try:
        shutil.copytree(source, work / "helsinki", ignore=shutil.ignore_patterns("cache"))
        pipeline = Pipeline(recipe, all_stages(), work)
        times = {}
        for name in ("loky", "dask"):
            for workers in (1, 2):
                start = time.perf_counter()
                reports = pipeline.run(
                    force=["classify"], progress=False, backend=Backend(name, None, workers)
                )
                times[name, workers] = time.perf_counter() - start
                assert all(not r.failed for r in reports)
    finally:
        shutil.rmtree(work, ignore_errors=True)
    reference = times["loky", 1]
    print("stages classify..card on 28 Helsinki maps (2000 x 2000), forced")
    print(f"{'backend':<10}{'workers':>8}{'seconds':>10}{'speed-up':>10}")
    for (name, workers), seconds in times.items():
        print(f"{name:<10}{workers:>8}{seconds:>10.1f}{reference / seconds:>10.2f}")


if __name__ == "__main__":
    main()
