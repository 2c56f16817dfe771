"""A minimal recipe (name, region, tiles.source, tiles.osm, tiles.osm_sha256) runs through to the dataset
card on a real extract found offline in a folder of extracts, and later commands need no offline setting.

The extract is Stockholm's Södermalm corner (73 kB) from tests/fixtures/osm, the smallest real one: a
region of 2 x 2 maps of 200 m, so the splits come from the default fractions. 12 s on 2 idle cores (26 s on
busy ones), so it runs in the default suite.
"""

from __future__ import annotations

import textwrap
from pathlib import Path

import pytest

from pipeline.base import environment
from pipeline.cli import main
from pipeline.frozen.dataset import Dataset
from tests.conftest import FIXTURES

OSM_DIR = FIXTURES / "osm"
SHA256 = "f7daa5c61db024c9d185e738b47ce692674db2d85eac8d515cf860293895dda6"
MINIMAL = f"""
name = "sodermalm"
[region]
center_lat = 59.31595
center_lon = 18.06447
width_km = 0.42
height_km = 0.42
[tiles]
source = "embedded"
osm = "https://raw.githubusercontent.com/valhalla/valhalla/def435072072adaf2647cf6aecc3a81dc18746a5/bench/mjolnir/pbf/stockholm.osm.pbf"
osm_sha256 = "{SHA256}"
"""


@pytest.fixture
def offline(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> Path:
    """A fresh cache and data folder, the fixtures' folder of extracts, and no single-file override."""
    monkeypatch.setenv(environment.CACHE_DIR, str(tmp_path / "cache"))
    monkeypatch.setenv(environment.OSM_DIR, str(OSM_DIR))
    monkeypatch.delenv(environment.OSM_FILE, raising=False)
    path = tmp_path / "sodermalm.toml"
    path.write_text(textwrap.dedent(MINIMAL))
    return path


def test_a_minimal_recipe_runs_to_the_card_offline(
    offline: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    data = tmp_path / "data"
    assert main(["--data-dir", str(data), "run", str(offline), "--jobs", "2", "--no-progress"]) == 0
    city = data / "sodermalm"
    card = (city / "shards" / "README.md").read_text()
    assert "| maps | 4 |" in card
    dataset = Dataset([city / "shards"], splits=city / "splits" / "splits.parquet")
    splits = {episode.split for episode in dataset.episodes()}
    assert len(dataset) >= 4 and {"train", "test"} <= splits
    assert (tmp_path / "cache" / "osm" / f"{SHA256}.osm.pbf").is_file()
    monkeypatch.delenv(environment.OSM_DIR)  # the extract now lies in the cache: no setting needed
    capsys.readouterr()
    assert main(["--data-dir", str(data), "status", str(offline)]) == 0
    assert main(["--data-dir", str(data), "run", str(offline), "--jobs", "1", "--no-progress"]) == 0
    out = "".join(capsys.readouterr())
    assert "fetch: 0 done now, 4 already done, 0 failed" in out and "card: 0 done now, 1 already done" in out
