"""Random access into the frozen shards: one episode with its decoded map, by id, with cold caches.

Reference in the same run: reading the whole episodes shard with ``pyarrow.parquet.read_table`` (what a
reader without row-group indexing would do for every lookup).

Needs ``make dataset CITY=helsinki`` first. Usage: ``.venv/bin/python bench/dataset.py [--lookups 200]``
"""

from __future__ import annotations

import argparse
import random
import time
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq

from pipeline.frozen import dataset as ds


def clear_caches() -> None:
    for cached in (ds._row_group, ds._map_record):  # open files stay open, as in a long-lived reader
        cached.cache_clear()


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--lookups", type=int, default=200)
    parser.add_argument("--shards", type=Path, default=Path("data/helsinki/shards"))
    args = parser.parse_args()
    start = time.perf_counter()
    dataset = ds.Dataset([args.shards])
    open_ms = 1000 * (time.perf_counter() - start)
    ids = dataset.episode_ids()
    rng = random.Random(0)
    cold, warm = [], []
    for _ in range(args.lookups):
        episode_id = rng.choice(ids)
        clear_caches()
        start = time.perf_counter()
        dataset.episode(episode_id)
        cold.append(time.perf_counter() - start)
        start = time.perf_counter()
        dataset.episode(episode_id)
        warm.append(time.perf_counter() - start)
    shard = next(args.shards / s["file"] for s in dataset.manifests[0]["shards"] if s["table"] == "episodes")
    whole = []
    for _ in range(5):
        start = time.perf_counter()
        pq.read_table(shard)
        whole.append(time.perf_counter() - start)
    reference = 1000 * min(whole)
    print(f"{len(ids)} episodes; open and verify {open_ms:.1f} ms")
    print(f"{'read':<40}{'median ms':>10}{'x whole shard':>15}")
    for name, times in (("one episode + map, cold caches", cold), ("the same again (cached)", warm)):
        ms = 1000 * float(np.median(times))
        print(f"{name:<40}{ms:>10.2f}{ms / reference:>15.3f}")
    print(f"{'whole episodes shard (read_table)':<40}{reference:>10.2f}{1.0:>15.3f}")


if __name__ == "__main__":
    main()
