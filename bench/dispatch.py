"""What the runner pays per item to hand work to a pool, with and without the upstream listing.

A stage's items are listed from its upstream stages' done items (``StageContext.upstream_done``); the runner
used to send that whole context with every task, so at 7 700 maps each batch pickled the listing of all
7 700 (two stages' worth here), and a stage paid O(n²) in the parent. Now workers get the context without
it. This sends n no-op items through a 2-worker loky pool both ways, one task per batch (as for real items),
in one process, and prints seconds per 1 000 items and the ratio.

Usage: ``.venv/bin/python bench/dispatch.py [--items 28,1000,7688]``
"""

from __future__ import annotations

import argparse
import dataclasses
import time
from pathlib import Path

from joblib import Parallel, delayed

from pipeline.jobs.stage import StageContext
from pipeline.recipe import load_recipe


def no_op(ctx: StageContext, item: str) -> str:
    return item


def dispatch_seconds(ctx: StageContext, items: list[str]) -> float:
    start = time.perf_counter()
    # One task per batch, as joblib's auto-batching settles on for items of a tenth of a second or more.
    pool = Parallel(n_jobs=2, backend="loky", batch_size=1, return_as="generator_unordered")
    for _ in pool(delayed(no_op)(ctx, item) for item in items):
        pass
    return time.perf_counter() - start


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--items", default="28,1000,7688")
    args = parser.parse_args()
    recipe = load_recipe("helsinki")
    warm = StageContext(recipe, Path("data") / recipe.name, {}, workers=2)
    Parallel(n_jobs=2, backend="loky")(delayed(no_op)(warm, "warm") for _ in range(4))  # start the pool
    print(f"{'items':>6} {'with listing s/1000':>20} {'without s/1000':>15} {'ratio':>6}")
    for n in (int(v) for v in args.items.split(",")):
        ids = [f"r{i // 62:04d}c{i % 62:04d}" for i in range(n)]
        listing = {stage: {m: [f"{stage}/{m}.png", f"{stage}/{m}.json"] for m in ids} for stage in ("a", "b")}
        full = StageContext(recipe, Path("data") / recipe.name, listing, workers=2)
        bare = dataclasses.replace(full, upstream_done={})
        with_listing = dispatch_seconds(full, ids)
        without = dispatch_seconds(bare, ids)
        per_1000 = f"{1000 * with_listing / n:>20.3f} {1000 * without / n:>15.3f}"
        print(f"{n:>6} {per_1000} {with_listing / without:>6.1f}")


if __name__ == "__main__":
    main()
