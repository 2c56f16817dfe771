"""The pipeline against the real openstreetmap-carto stack (PostGIS, osm2pgsql, carto 5.7.0, renderd,
mod_tile from Debian's packages), compared with the embedded server on the same Helsinki region.

Needs root and apt (``make test-carto``; ``.ci/run`` runs it). The stack is stopped afterwards, also when
a test fails.

Thresholds, from the first measurement here (28 maps): occupancy agreement per map mean 99.89 %, worst
99.70 %; unclaimed share mean 1.58 % (embedded) vs 1.80 % (carto), max 3.66 %; 84 episodes on both. The
asserts leave room for renderd's per-tile quantisation: mean >= 99.5 %, worst >= 99 %, unclaimed <= 5 %,
episode counts within 10 %.
"""

from __future__ import annotations

import os
import shutil
import socket
import subprocess
import sys
import tempfile
import tomllib
from pathlib import Path

import numpy as np
import pytest

from pipeline.base.errors import TileServerError
from pipeline.base.images import read_json, read_occupancy
from pipeline.jobs.runner import Pipeline
from pipeline.recipe import load_recipe, parse_recipe
from pipeline.stages import all_stages
from pipeline.tileserver.carto.stack import down, up
from pipeline.tileserver.extracts import resolve_extract

REPO = Path(__file__).resolve().parent.parent
pytestmark = [
    pytest.mark.carto,
    pytest.mark.skipif(os.geteuid() != 0 or shutil.which("apt-get") is None, reason="needs root and apt-get"),
]


def free_port() -> int:
    with socket.socket() as probe:
        probe.bind(("127.0.0.1", 0))
        return probe.getsockname()[1]


@pytest.fixture(scope="module")
def stack():
    # Not under pytest's private tmp folder: renderd runs as _renderd and must read its configuration.
    state_dir = Path(tempfile.mkdtemp(prefix="hmp-carto-test-", dir="/var/tmp"))
    osm = resolve_extract(load_recipe("helsinki"))
    try:
        state = up(osm, free_port(), state_dir)
        yield state, state_dir
    finally:
        down(state_dir)
        shutil.rmtree(state_dir, ignore_errors=True)


def test_up_is_idempotent_and_serves_label_free_png256_tiles(stack) -> None:
    state, state_dir = stack
    again = up(Path(state.osm), state.port, state_dir)
    assert (again.renderd_pid, again.apache_pid) == (state.renderd_pid, state.apache_pid)
    import requests

    tile = requests.get(state.url_template.format(z=20, x=596931, y=303519), timeout=60)
    assert tile.status_code == 200 and tile.content[25] == 3  # PNG colour type 3: a 256-colour palette
    style = (state_dir / "style" / "style.xml").read_text()
    assert "TextSymbolizer" not in style and "ShieldSymbolizer" not in style and "patterns/" not in style
    assert "MAXZOOM=20" in (state_dir / "renderd.conf").read_text()
    assert requests.get(state.url_template.format(z=21, x=0, y=0), timeout=30).status_code == 404


def test_the_cli_reports_a_taken_port(stack) -> None:
    state, _ = stack
    osm = state.osm
    run = subprocess.run(
        [
            sys.executable,
            "-m",
            "pipeline.tileserver.carto",
            "--state-dir",
            str(REPO / "data" / "no-such-stack"),
            "up",
            "--osm",
            osm,
            "--port",
            str(state.port),
        ],
        capture_output=True,
        text=True,
        cwd=REPO,
    )
    assert run.returncode == 2 and f"127.0.0.1:{state.port} is taken" in run.stderr


def test_pipeline_on_carto_matches_the_embedded_server(stack, tmp_path: Path) -> None:
    state, _ = stack
    carto_file = REPO / "datasets" / "helsinki-carto.toml"
    raw = tomllib.loads(carto_file.read_text())
    raw["tiles"]["source"] = state.url_template
    carto = Pipeline(parse_recipe(raw, carto_file), all_stages(), tmp_path)
    embedded = Pipeline(load_recipe("helsinki"), all_stages(), tmp_path)
    assert all(not r.failed for r in embedded.run(jobs=2, progress=False))
    # mod_tile answers 404 when renderd drops or times out a render under load (seen once in CI): those
    # snapshots are recorded as failed with the tile's URL, and a re-run, as a user would do, completes.
    first = {r.stage: r.failed for r in carto.run(jobs=2, progress=False)}
    if first["fetch"]:
        assert all("HTTP 404" in f.reason or "HTTP 5" in f.reason for f in first["fetch"])
        assert all(not r.failed for r in carto.run(jobs=2, progress=False))

    maps = sorted(p.name for p in (embedded.city_dir / "occupancy").glob("*.png"))
    assert maps == sorted(p.name for p in (carto.city_dir / "occupancy").glob("*.png")) and len(maps) == 28
    agreement = np.array(
        [
            (
                read_occupancy(embedded.city_dir / "occupancy" / m)
                == read_occupancy(carto.city_dir / "occupancy" / m)
            ).mean()
            for m in maps
        ]
    )
    print(
        f"\n  occupancy agreement carto vs embedded: mean {agreement.mean():.4f}, worst {agreement.min():.4f}"
    )
    assert agreement.mean() >= 0.995 and agreement.min() >= 0.99
    unclaimed = [read_json(p)["unclaimed_share"] for p in (carto.city_dir / "classify").glob("*.json")]
    assert max(unclaimed) <= 0.05
    counts = [
        read_json(p.city_dir / "shards" / "manifest.json")["counts"]["episodes"] for p in (carto, embedded)
    ]
    assert abs(counts[0] - counts[1]) <= 0.1 * counts[1]


def test_an_import_error_is_named_and_leaves_nothing_running(stack, tmp_path: Path) -> None:
    """(Uses the running stack so that PostgreSQL is up: its own failure must stop only what it started.)"""
    broken = tmp_path / "broken.osm.pbf"
    broken.write_bytes(b"this is not an OSM extract")
    state_dir = Path(tempfile.mkdtemp(prefix="hmp-carto-broken-", dir="/var/tmp"))
    before = subprocess.run(["pgrep", "-c", "renderd"], capture_output=True, text=True).stdout.strip()
    try:
        with pytest.raises(TileServerError, match=r"import the extract \(osm2pgsql\)"):
            up(broken, free_port(), state_dir)
        assert not (state_dir / "state.json").exists()
        after = subprocess.run(["pgrep", "-c", "renderd"], capture_output=True, text=True).stdout.strip()
        assert after == before
    finally:
        shutil.rmtree(state_dir, ignore_errors=True)
