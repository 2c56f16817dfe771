"""The card of a dataset drawn over several cities (``python -m pipeline splits a b``, ``make train-data``).

Each city keeps its own shards and card; the joint dataset is their shards plus one splits table. Its card,
``README.md`` beside that table, gives the counts of every city at every step in one table, the episodes of
each split per city, and one page of maps, a row per city, so that what the cities look like can be compared
at a glance. The pictures lie in the same folder as the card, so the folder can be copied whole.
"""

from __future__ import annotations

import json
from collections import Counter
from collections.abc import Sequence
from pathlib import Path

import cv2
import numpy as np
import pyarrow.parquet as pq

from pipeline.base import atomic
from pipeline.base.atomic import file_sha256
from pipeline.base.images import write_png
from pipeline.frozen.dataset import Dataset, city_of
from pipeline.frozen.manifests import MANIFEST, SPLITS
from pipeline.stages.card import CARD, step_counts
from pipeline.stages.previews import draw_episode

MAPS_PER_CITY = 5
MAP_PX = 220
LABEL_PX = 150
GAP_PX = 4
PAGE = "maps.png"


def per_city_counts(city_dirs: Sequence[Path], splits_path: Path) -> dict[str, dict[str, int]]:
    """City name -> its counts at every step and its episodes in each split of the joint table (which
    labels every episode of the cities; ids are ``city/map/pair``)."""
    table = pq.read_table(splits_path, columns=["episode_id", "split"])
    cities = (city_of(e) for e in table["episode_id"].to_pylist())
    in_split = Counter(zip(cities, table["split"].to_pylist(), strict=True))
    return {d.name: {**step_counts(d), **{s: in_split[d.name, s] for s in SPLITS}} for d in city_dirs}


def maps_page(dataset: Dataset, cities: Sequence[str], per_city: int = MAPS_PER_CITY) -> np.ndarray:
    """A row per city: ``per_city`` of its episodes, one per map, spread over its maps, drawn on the map."""
    rows = []
    by_city: dict[str, list[str]] = {c: [] for c in cities}
    for episode_id in dataset.episode_ids():
        city = city_of(episode_id)
        if city in by_city and episode_id.endswith("/0"):  # one episode per map
            by_city[city].append(episode_id)
    for city in cities:
        ids = by_city[city]
        chosen = ids[:: max(1, len(ids) // per_city)][:per_city]
        row = np.full((MAP_PX, LABEL_PX + per_city * (MAP_PX + GAP_PX), 3), 255, np.uint8)
        font = cv2.FONT_HERSHEY_SIMPLEX
        scale = min(0.55, 0.55 * (LABEL_PX - 12) / cv2.getTextSize(city, font, 0.55, 1)[0][0])  # fit
        cv2.putText(row, city, (6, MAP_PX // 2), font, scale, (0, 0, 0), 1, cv2.LINE_AA)
        for i, episode_id in enumerate(chosen):
            left = LABEL_PX + i * (MAP_PX + GAP_PX)
            row[:, left : left + MAP_PX] = draw_episode(dataset.episode(episode_id), size_px=MAP_PX)
        rows.append(row)
    if not rows:
        return np.full((1, 1, 3), 255, np.uint8)
    gap = np.full((GAP_PX, rows[0].shape[1], 3), 255, np.uint8)
    return np.concatenate([part for row in rows for part in (gap, row)][1:])


def write_joint_card(city_dirs: Sequence[Path], splits_path: Path, settings: dict) -> Path:
    """Write ``README.md`` and the page of maps beside ``splits_path``; return the card's path."""
    out = splits_path.parent
    cities = [d.name for d in city_dirs]
    counts = per_city_counts(city_dirs, splits_path)
    dataset = Dataset([d / "shards" for d in city_dirs], splits=splits_path, verify=False)
    write_png(out / PAGE, maps_page(dataset, cities))
    columns = (
        ("viewpoints", "viewpoints"),
        ("below the minimum occupancy", "below min. occupancy"),
        ("without a valid pair", "no valid pair"),
        ("maps", "kept maps"),
        ("episodes", "episodes"),
        *((s, s) for s in ("train", "val", "test", "unseen")),
    )
    totals = {key: sum(c[key] for c in counts.values()) for key, _ in columns}
    lines = [
        f"# Dataset card: {' + '.join(cities)}",
        "",
        f"{len(cities)} cities' shards with one splits table (`{splits_path.name}`, sha256 "
        f"`{file_sha256(splits_path)[:16]}…`), grouped by {settings['group_by']}: no "
        f"{settings['group_by']} is in two splits. Splits: {json.dumps(settings, sort_keys=True)}.",
        "",
        "| city | " + " | ".join(label for _, label in columns) + " |",
        "|---|" + "---:|" * len(columns),
        *(
            f"| {city} | " + " | ".join(f"{c[key]:,}" for key, _ in columns) + " |"
            for city, c in counts.items()
        ),
        "| **all** | " + " | ".join(f"**{totals[key]:,}**" for key, _ in columns) + " |",
        "",
        "Each city's own card (counts at every step, histograms, episodes): `data/<city>/shards/README.md`.",
        "",
        "## Maps from every city",
        "",
        "A row per city; the first episode of maps spread over the city, its A* path (blue) from start "
        "(green) to goal (red) on the occupancy grid (dark = occupied):",
        "",
        f"![maps from every city]({PAGE})",
        "",
        "## Files",
        "",
        "| city | shards manifest sha256 |",
        "|---|---|",
        *(f"| {d.name} | `{file_sha256(d / 'shards' / MANIFEST)[:16]}…` |" for d in city_dirs),
        "",
        "Read with `pipeline.frozen.dataset.Dataset([...shard folders], splits=...)`.",
        "",
    ]
    card = out / CARD
    atomic.write_bytes(card, "\n".join(lines).encode())
    return card
