"""MovingAI export of the small real Kluuvi dataset, read back with a parser of the format written here from
its description (Sturtevant 2012), not with the exporter's code."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from pipeline.cli import main
from pipeline.frozen.dataset import Dataset
from pipeline.stages.pairs import footprint_free
from tests.test_astar import dijkstra_cost


def read_map(path: Path) -> np.ndarray:
    """A ``.map`` as a passable-cell grid: four header lines, then one character per cell."""
    lines = path.read_text().splitlines()
    assert lines[0] == "type octile" and lines[3] == "map"
    height, width = int(lines[1].split()[1]), int(lines[2].split()[1])
    rows = lines[4:]
    assert len(rows) == height and {len(r) for r in rows} == {width} and set("".join(rows)) <= set(".@")
    return np.array([[c == "." for c in row] for row in rows])


def read_scen(path: Path) -> list[tuple[int, str, int, int, tuple[int, int], tuple[int, int], float]]:
    """A ``.scen``: ``version 1``, then bucket, map, width, height, start x y, goal x y, optimal length."""
    lines = path.read_text().splitlines()
    assert lines[0] == "version 1"
    out = []
    for line in lines[1:]:
        bucket, name, width, height, sx, sy, gx, gy, length = line.split("\t")
        out.append((int(bucket), name, int(width), int(height), (int(sy), int(sx)), (int(gy), int(gx)),
                    float(length)))  # fmt: skip
    return out


@pytest.fixture(scope="module")
def shards(kluuvi_dataset: Dataset) -> Path:
    return kluuvi_dataset.shard_dirs[0]


def test_the_export_is_the_inflated_grid_with_the_shards_lengths(shards: Path, tmp_path: Path) -> None:
    assert main(["export", "movingai", str(shards), str(tmp_path), "--no-progress"]) == 0
    dataset = Dataset([shards])
    footprint = dataset.manifests[0]["settings"]["pairs"]["footprint_px"]
    episodes = {(e.start, e.goal): e for e in dataset.episodes()}
    seen = 0
    for map_file in sorted(tmp_path.glob("*.map")):
        free = read_map(map_file)
        rows = read_scen(map_file.with_suffix(".map.scen"))
        for bucket, name, width, height, start, goal, length in rows:
            episode = episodes[start, goal]
            assert name == map_file.name and (height, width) == free.shape == episode.map.occupied.shape
            assert np.array_equal(free, footprint_free(episode.map.occupied, footprint))
            assert free[start] and free[goal] and free[episode.path[:, 0], episode.path[:, 1]].all()
            assert length == pytest.approx(episode.path_length_m / episode.map.resolution_m, abs=1e-6)
            assert bucket == int(length // 4)
            seen += 1
    assert seen == len(episodes) > 0
    assert "ODbL" in (tmp_path / "README.md").read_text()


def test_the_raw_export_has_the_raw_grids_optimal_lengths(shards: Path, tmp_path: Path) -> None:
    assert main(["export", "movingai", str(shards), str(tmp_path), "--raw", "--no-progress"]) == 0
    dataset = Dataset([shards])
    map_file = sorted(tmp_path.glob("*.map"))[0]
    free = read_map(map_file)
    for *_, start, goal, length in read_scen(map_file.with_suffix(".map.scen"))[:2]:
        episode = next(e for e in dataset.episodes() if (e.start, e.goal) == (start, goal))
        assert np.array_equal(free, ~episode.map.occupied)
        assert length == pytest.approx(dijkstra_cost(free, start, goal), abs=1e-6)
        assert length <= episode.path_length_m / episode.map.resolution_m + 1e-9  # no footprint: shorter


def test_exporting_a_city_without_a_dataset_says_so(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    assert main(["--data-dir", str(tmp_path), "export", "movingai", "helsinki", str(tmp_path / "out")]) != 0
    assert "holds no dataset" in capsys.readouterr().err and not (tmp_path / "out").exists()
