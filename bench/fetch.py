"""Fetch throughput from the embedded tile server, as ratios to a bare ``requests.get`` loop.

Machines here are noisy, so every number is paired with a reference measured in the same run: a plain
sequential ``requests.get`` loop over the same tiles once the server has them cached (the cheapest thing
an HTTP client can do against this server). Phases, on the first ``--snapshots`` viewpoints of a recipe:

- cold:   the server renders (empty render cache), the client fetches and stitches;
- warm:   the server serves from its cache, the client fetches and stitches (empty client cache);
- cached: the client reads its own disk cache (a re-run of the fetch stage), and stitches.

Usage: ``.venv/bin/python bench/fetch.py [--city helsinki] [--snapshots 4] [--concurrency 8]``
"""

from __future__ import annotations

import argparse
import shutil
import tempfile
import time
from pathlib import Path

import requests

from pipeline.recipe import load_recipe
from pipeline.stages.fetch import stitch
from pipeline.stages.viewpoints import viewpoint_grid
from pipeline.tiles.client import ClientSettings, TileClient
from pipeline.tiles.tilemath import snapshot_window
from pipeline.tileserver.extracts import resolve_extract
from pipeline.tileserver.server import EmbeddedTileServer


def fetch_snapshots(settings: ClientSettings, cache: Path, windows: list) -> tuple[float, int]:
    """Seconds to fetch and stitch every window with a fresh client; tiles fetched over HTTP."""
    start = time.perf_counter()
    with TileClient(settings, cache) as client:
        for window in windows:
            stitch(window, client.tiles(window.tiles()))
        return time.perf_counter() - start, client.fetched


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--city", default="helsinki")
    parser.add_argument("--snapshots", type=int, default=4)
    parser.add_argument("--concurrency", type=int, default=8)
    args = parser.parse_args()

    recipe = load_recipe(args.city)
    grid = viewpoint_grid(recipe.bbox(), recipe.snapshot.size_m, recipe.snapshot.stride_m)[: args.snapshots]
    windows = [snapshot_window(v.lat, v.lon, recipe.snapshot.size_m, recipe.tiles.zoom) for v in grid]
    tiles = list(dict.fromkeys(t for w in windows for t in w.tiles()))
    work = Path(tempfile.mkdtemp(prefix="bench-fetch-"))
    try:
        with EmbeddedTileServer(resolve_extract(recipe), cache_dir=work / "render") as server:
            settings = ClientSettings(server.url_template, concurrency=args.concurrency)
            cold_s, cold_n = fetch_snapshots(settings, work / "client-cold", windows)
            warm_s, warm_n = fetch_snapshots(settings, work / "client-warm", windows)
            cached_s, cached_n = fetch_snapshots(settings, work / "client-warm", windows)
            start = time.perf_counter()
            for tile in tiles:
                response = requests.get(settings.url(tile), timeout=30)
                response.raise_for_status()
            reference_s = time.perf_counter() - start
    finally:
        shutil.rmtree(work, ignore_errors=True)

    assert cold_n == warm_n == len(tiles) and cached_n == 0
    n_tiles, n_snap = len(tiles), len(windows)
    reference = n_tiles / reference_s
    size, zoom = recipe.snapshot.size_m, recipe.tiles.zoom
    print(f"{args.city}: {n_snap} snapshots of {size:g} m, {n_tiles} zoom-{zoom} tiles")
    print(f"{'phase':<30}{'tiles/s':>10}{'snapshots/s':>13}{'x reference':>13}")
    print(f"{'reference: bare requests.get':<30}{reference:>10.1f}{'':>13}{1.0:>13.2f}")
    phases = {"cold (server renders)": cold_s, "warm (server cache)": warm_s, "cached (disk)": cached_s}
    for name, seconds in phases.items():
        rate = n_tiles / seconds
        print(f"{name:<30}{rate:>10.1f}{n_snap / seconds:>13.2f}{rate / reference:>13.2f}")


if __name__ == "__main__":
    main()
