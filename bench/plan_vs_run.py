"""A region's plan beside its finished run, stage by stage: items, seconds and bytes, and their ratio.

The plan is what ``python -m pipeline plan CITY`` prints before the run (costs measured on ``--measured``,
default helsinki; for an embedded source, the filter's verdict from the extract's polygons). The run is what
its ledger and files record afterwards: items done per stage, the sum of their seconds (divided by the
workers, as the plan divides its projection) and the bytes of their outputs. Ratios off by more than 25 %
are marked: that is where the plan's model needs fixing.

Usage: ``.venv/bin/python bench/plan_vs_run.py CITY [--measured helsinki] [--workers 2]``
"""

from __future__ import annotations

import argparse
import json

from pipeline.base import environment
from pipeline.jobs.ledger import Ledger
from pipeline.jobs.stage import CACHE
from pipeline.tools.plan import MIB, plan_city


def ratio(run: float, plan: float) -> str:
    if plan == 0:
        return "–"
    value = run / plan
    return f"{value:.2f}" + (" **" if abs(value - 1) > 0.25 else "")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("city")
    parser.add_argument("--measured", default="helsinki")
    parser.add_argument("--workers", type=int, default=2)
    args = parser.parse_args()
    plan = plan_city(args.city, args.measured, environment.data_dir())
    recipe = plan.recipe
    city_dir = environment.data_dir() / recipe.name
    ledger = Ledger(city_dir / "ledger.sqlite")
    try:
        costs = ledger.item_costs()
    finally:
        ledger.close()
    tiles = list((city_dir / CACHE / "tiles").rglob("*.png"))
    manifest = json.loads((city_dir / "shards" / "manifest.json").read_text())
    past_filter = len(json.loads((city_dir / "filter" / "summary.json").read_text())["kept"])
    rows = [
        ("maps (viewpoints)", plan.maps, len(costs.get("fetch", []))),
        ("zoom-20 tiles", plan.tiles, len(tiles)),
        ("maps past the filter", plan.past_filter, past_filter),
        ("maps kept (with a pair)", plan.kept, manifest["counts"]["maps"]),
        ("episodes", plan.episodes, manifest["counts"]["episodes"]),
    ]
    print(f"{recipe.name}: plan (costs from {args.measured}) against the run, {args.workers} workers\n")
    print("| count | plan | run | run / plan |\n|---|---:|---:|---:|")
    for name, planned, ran in rows:
        print(f"| {name} | {planned:,.0f} | {ran:,} | {ratio(ran, planned)} |")
    tile_bytes = sum(p.stat().st_size for p in tiles)
    print("\n| stage | items plan | items run | s/item plan | s/item run | s plan | s run | ratio "
          "| MiB plan | MiB run | ratio |\n|---|" + "---:|" * 10)  # fmt: skip
    print(f"| tile cache | | | | | | | | {plan.tile_bytes / MIB:,.0f} | {tile_bytes / MIB:,.0f} "
          f"| {ratio(tile_bytes, plan.tile_bytes)} |")  # fmt: skip
    for stage in plan.stages:
        done = costs.get(stage.stage, [])
        seconds = sum(s for s, _ in done)
        size = sum((city_dir / o).stat().st_size for _, outs in done for o in outs if (city_dir / o).exists())
        workers = args.workers if stage.per_map else 1
        per_item = seconds / max(1, len(done))
        print(
            f"| {stage.stage} | {stage.items:,.0f} | {len(done):,} | {stage.seconds_per_item:.3f} "
            f"| {per_item:.3f} "
            f"| {stage.seconds / workers:,.0f} | {seconds / workers:,.0f} | {ratio(seconds, stage.seconds)} "
            f"| {stage.bytes / MIB:,.0f} | {size / MIB:,.0f} | {ratio(size, stage.bytes)} |"
        )
    print(
        f"\nprojected {plan.hours(args.workers):.2f} h on {args.workers} workers (the sum over stages above)"
    )


if __name__ == "__main__":
    main()
