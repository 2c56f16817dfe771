"""Why a trained policy times out or collides: its timed-out (or ``--outcome collision``) trials of an
evaluation, replayed (episodes and crowds are seeded, so the replay is the trial), each put down to the cause
of its longest stall (:func:`hmp.learning.diagnose.stall_cause`: a checkpoint's edge, a wall, the open), or
to none, with how many of each stood where a building hid the next checkpoint
(:func:`~hmp.learning.diagnose.checkpoint_hidden`: the straight drive to it hits an obstacle, so the way
round is on none of the paper's inputs), and, where each longest stall began, the robot's clearance to the
nearest obstacle, how many of the 81 look-ahead steps collide and by how much standing outscores the best
moving step; for collisions, what was hit, whether the checkpoint was hidden from where the last step
began, and whether the look-ahead foresaw the hit and ranked it above a step it kept clear
(:class:`~hmp.learning.failures.HitLook`: the network's choice, or a robot cornered). The shards are those
the shipped model's JSON records, unless ``--data`` names others; the network is shown its checkpoints as
it was trained to see them.

Usage, after ``make train-data`` and an evaluation of the policy on the val split (decisions are made on
val: docs/learning.md), e.g. ``hmp evaluate --split val --policies orca hmp-drl --out runs/val-hmp-drl``:
``.venv/bin/python bench/stalls.py --evaluation runs/val-hmp-drl [--policy hmp-drl]
[--model reports/models/hmp-drl.pt] [--config configs/protocol.toml] [--outcome timeout|collision]
[--limit N] [--jobs 2]``
"""

from __future__ import annotations

import argparse
import json
from collections import Counter
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq

from hmp.data import DataSpec
from hmp.learning.config import load_config
from hmp.learning.failures import replayed
from hmp.sim.config import AGENTS_PER_SPAWN, with_agents_per_spawn
from pipeline.base.backends import Backend


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--policy", default="hmp-drl")
    parser.add_argument(
        "--evaluation", type=Path, required=True, help="a val-split evaluation folder, e.g. runs/val-hmp-drl"
    )
    parser.add_argument("--model", type=Path, default=None, help="default: reports/models/<policy>.pt")
    parser.add_argument("--config", default="configs/protocol.toml")
    parser.add_argument("--outcome", default="timeout", help="which trials to replay")
    parser.add_argument("--limit", type=int, default=None, help="the first N of them")
    parser.add_argument("--jobs", type=int, default=2)
    parser.add_argument("--data", type=Path, nargs="+", default=None, help="default: the model's own shards")
    parser.add_argument("--splits", type=Path, default=Path("data/train-data/splits/splits.parquet"))
    args = parser.parse_args()
    settings = json.loads((args.evaluation / "evaluation.json").read_text())
    per_type = {each: agents for agents, each in AGENTS_PER_SPAWN.items()}
    agents = per_type[settings["config"]["crowd"]["adults_per_spawn"]]
    config = with_agents_per_spawn(load_config(args.config), agents)
    records = pq.read_table(args.evaluation / "records" / f"{args.policy}.parquet").to_pylist()
    trials = [(r["episode_id"], r["crowd"]) for r in records if r["outcome"] == args.outcome][: args.limit]
    model = args.model or Path(f"reports/models/{args.policy}.pt")
    shards = args.data or json.loads(model.with_suffix(".json").read_text())["dataset"]["shards"]
    data = DataSpec(tuple(Path(s) for s in shards), args.splits)
    results = replayed(data, config, model, trials, settings["seed"], Backend(jobs=args.jobs))
    causes = Counter(r.cause or "no stall" for r in results)
    hidden = Counter(r.cause for r in results if r.cause is not None and r.hidden)
    same = sum(r.outcome == args.outcome for r in results)
    print(f"{args.policy}: {len(results)} {args.outcome} trials of {len(records)} in {args.evaluation}, "
          f"{agents} agents; {same} replayed to the same outcome")  # fmt: skip
    print(f"  {'cause':16s} {'n':>4s} share  next checkpoint behind an obstacle")
    for cause, n in causes.most_common():
        behind = f"{hidden[cause]:4d}" if cause != "no stall" else ""
        print(f"  {cause:16s} {n:4d}  {n / max(1, len(results)):.2f}  {behind}")
    lengths = [r.length for r in results if r.cause is not None]
    if lengths:
        print(f"  longest stall: median {int(np.median(lengths))} steps, min {min(lengths)}")
    for cause in causes:
        looks = [r.look for r in results if r.cause == cause and r.look is not None]
        if looks:
            clearance, colliding, margin = (
                np.median([getattr(k, f) for k in looks]) for f in ("clearance_m", "colliding", "margin")
            )
            aimed = [k.aim_m for k in looks if k.aimed]
            aim = f", aim {np.median(aimed):.1f} m away" if aimed else ""
            print(
                f"  {cause} stalls where they began (medians): clearance {clearance:.2f} m, "
                f"{colliding:.0f} of 81 steps collide, standing outscores the best move by {margin:.3f}; "
                f"{len(aimed)} of {len(looks)} aimed at a visible path point{aim}"
            )
    hits = Counter(r.hit for r in results if r.hit is not None)
    for hit, n in hits.most_common():
        hid = sum(r.hidden_at_end for r in results if r.hit == hit)
        print(f"  hit {hit}: {n}, {hid} with the next checkpoint behind an obstacle before the last step")
        looks = [r.hit_look for r in results if r.hit == hit and r.hit_look is not None]
        chosen = [k for k in looks if k.foreseen and not np.isnan(k.margin)]
        margin = f" (by a median {np.median([k.margin for k in chosen]):.3f})" if chosen else ""
        print(f"    the look-ahead foresaw the hit in {sum(k.foreseen for k in looks)} of {len(looks)}; in "
              f"{len(chosen)} it ranked the hit above a step it kept clear{margin}; a median "
              f"{np.median([k.colliding for k in looks]):.0f} of 81 steps collided")  # fmt: skip


if __name__ == "__main__":
    main()
