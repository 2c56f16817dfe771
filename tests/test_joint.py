"""Splits over several cities: counts first and the rest by fraction, no map in two splits, and the joint
card with every city's counts and a row of its maps."""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import pyarrow.parquet as pq
import pytest

from pipeline.base.errors import PipelineError
from pipeline.cli import main
from pipeline.frozen.splits_tables import leave_city_out
from pipeline.tools.joint import MAP_PX, PAGE


def test_joint_splits_take_counts_first_and_keep_maps_whole(
    two_cities: tuple[Path, list[Path]], capsys: pytest.CaptureFixture[str]
) -> None:
    data, recipes = two_cities
    out = data / "joint"
    capsys.readouterr()
    argv = ["--data-dir", str(data), "splits", *map(str, recipes), "--out", str(out)]
    assert main([*argv, "--test", "6", "--val", "0.0", "--train", "1.0"]) == 0
    report = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    rows = pq.read_table(out / "splits.parquet").to_pylist()
    total = len(rows)
    assert report["episodes"]["test"] >= 6 and report["episodes"]["val"] == 0
    assert report["episodes"]["train"] == total - report["episodes"]["test"]  # 1.0: all that is left
    split_of_map: dict[str, set[str]] = {}
    for row in rows:
        split_of_map.setdefault(row["map_id"], set()).add(row["split"])
    assert all(len(s) == 1 for s in split_of_map.values())
    assert {m.split("/")[0] for m in split_of_map} == {"kluuvi", "kaartinkaupunki"}
    assert report["card"] == str(out / "README.md")


def test_the_joint_card_counts_every_city_and_shows_its_maps(two_cities: tuple[Path, list[Path]]) -> None:
    data, recipes = two_cities
    out = data / "joint-card"
    assert main(["--data-dir", str(data), "splits", *map(str, recipes), "--out", str(out)]) == 0
    card = (out / "README.md").read_text()
    rows = pq.read_table(out / "splits.parquet").to_pylist()
    per_city = {
        c: sum(1 for r in rows if r["episode_id"].startswith(c + "/")) for c in ("kluuvi", "kaartinkaupunki")
    }
    for city, episodes in per_city.items():
        line = next(line for line in card.splitlines() if line.startswith(f"| {city} |"))
        cells = [c.strip() for c in line.strip("|").split("|")]
        assert cells[1] == "4" and int(cells[5]) == episodes  # viewpoints, episodes
        assert sum(int(c) for c in cells[6:9]) == episodes  # train + val + test
    assert "| **all** | **8** |" in card and f"**{len(rows)}**" in card
    page = cv2.imread(str(out / PAGE))
    assert page.shape[0] == 2 * MAP_PX + 4  # a row per city, a gap between
    assert f"]({PAGE})" in card


def test_every_splits_table_lives_in_a_splits_folder(two_cities: tuple[Path, list[Path]]) -> None:
    """One rule for one city and several: data/<name>/splits/, <name> the cities joined by '+'."""
    data, recipes = two_cities
    assert main(["--data-dir", str(data), "splits", *map(str, recipes)]) == 0
    folder = data / "kluuvi+kaartinkaupunki" / "splits"
    assert {p.name for p in folder.iterdir()} >= {"splits.parquet", "counts.json", "README.md"}
    assert (data / "kluuvi" / "splits" / "splits.parquet").exists()  # each city's own, by its stage


def test_a_held_out_city_is_unseen_whole_and_a_fresh_test_keeps_off_the_retired_test_maps(
    two_cities: tuple[Path, list[Path]], capsys: pytest.CaptureFixture[str]
) -> None:
    data, recipes = two_cities
    argv = ["--data-dir", str(data), "splits", *map(str, recipes)]
    retired = data / "retired"
    assert main([*argv, "--test", "0.5", "--val", "0.0", "--train", "0.5", "--out", str(retired)]) == 0
    retired_test = {
        r["map_id"] for r in pq.read_table(retired / "splits.parquet").to_pylist() if r["split"] == "test"
    }
    assert retired_test
    fresh = data / "fresh"
    capsys.readouterr()
    assert main([*argv, "--stratify", "city", "--test", "0.5", "--val", "0.0", "--train", "0.5", "--hold-out",
                 "kaartinkaupunki", "--fresh-from", str(retired / "splits.parquet"),
                 "--out", str(fresh)]) == 0  # fmt: skip
    rows = pq.read_table(fresh / "splits.parquet").to_pylist()
    by_city: dict[str, set[str]] = {}
    for row in rows:
        by_city.setdefault(row["episode_id"].split("/")[0], set()).add(row["split"])
    assert by_city["kaartinkaupunki"] == {"unseen"}  # the whole city, in no other split
    fresh_test = {r["map_id"] for r in rows if r["split"] == "test"}
    assert not fresh_test & retired_test  # no map a decision saw in the retired test
    manifest = json.loads((fresh / "splits.json").read_text())
    assert manifest["fresh_from"]["test_maps"] == len(retired_test)
    assert manifest["counts"]["unseen"] == sum(r["split"] == "unseen" for r in rows)
    assert "| unseen |" in (fresh / "README.md").read_text()  # the card's column
    assert main([*argv, "--hold-out", "nowhere", "--out", str(data / "bad")]) == 2
    assert "hold_out names nowhere, which the shards do not hold" in capsys.readouterr().err


def test_a_city_left_out_keeps_every_other_label_and_its_own_test_and_sets_its_train_and_val_aside(
    two_cities: tuple[Path, list[Path]], capsys: pytest.CaptureFixture[str]
) -> None:
    data, recipes = two_cities
    argv = ["--data-dir", str(data), "splits", *map(str, recipes), "--stratify", "city",
            "--test", "0.25", "--val", "0.25", "--train", "0.5"]  # fmt: skip
    assert main([*argv, "--out", str(data / "all")]) == 0
    assert main([*argv, "--leave-out", "kluuvi", "--out", str(data / "loco")]) == 0
    drawn, loco = (
        {r["episode_id"]: r["split"] for r in pq.read_table(data / d / "splits.parquet").to_pylist()}
        for d in ("all", "loco")
    )
    assert drawn.keys() == loco.keys()
    for episode, split in drawn.items():
        left = episode.startswith("kluuvi/") and split in ("train", "val")
        assert loco[episode] == ("reserved" if left else split)
    set_aside = sum(e.startswith("kluuvi/") and s in ("train", "val") for e, s in drawn.items())
    assert set_aside and set(drawn.values()) >= {"train", "val", "test"}  # a case that can tell
    manifest = json.loads((data / "loco" / "splits.json").read_text())
    assert manifest["counts"]["reserved"] == set_aside and manifest["settings"]["leave_out"] == ["kluuvi"]
    capsys.readouterr()
    assert main([*argv, "--leave-out", "nowhere", "--out", str(data / "bad")]) == 2
    assert "leave_out names nowhere, which the shards do not hold" in capsys.readouterr().err
    assert main([*argv, "--leave-out", "kluuvi", "--hold-out", "kluuvi", "--out", str(data / "bad")]) == 2
    assert "unseen whole already" in capsys.readouterr().err


def test_a_city_left_out_of_a_drawn_table_is_the_table_the_leave_out_draw_gives(
    two_cities: tuple[Path, list[Path]],
) -> None:
    """``make reproduce``'s leave-one-city-out tables are derived from the splits it is given; they must be
    the very table ``pipeline splits --leave-out`` draws (labels, counts, settings and Parquet bytes)."""
    data, recipes = two_cities
    argv = ["--data-dir", str(data), "splits", *map(str, recipes), "--stratify", "city",
            "--test", "0.25", "--val", "0.25", "--train", "0.5"]  # fmt: skip
    assert main([*argv, "--out", str(data / "whole")]) == 0
    assert main([*argv, "--leave-out", "kaartinkaupunki", "--out", str(data / "drawn")]) == 0
    assert main([*argv, "--hold-out", "kluuvi", "--out", str(data / "held")]) == 0
    shards = [data / name / "shards" for name in ("kluuvi", "kaartinkaupunki")]
    derived = data / "derived" / "splits.parquet"
    manifest = leave_city_out(data / "whole" / "splits.parquet", shards, "kaartinkaupunki", derived)
    drawn = json.loads((data / "drawn" / "splits.json").read_text())
    assert manifest["counts"]["reserved"] > 0 and manifest["counts"]["test"] > 0
    assert json.loads((derived.parent / "splits.json").read_text()) == drawn
    assert derived.read_bytes() == (data / "drawn" / "splits.parquet").read_bytes()
    before = derived.stat().st_mtime_ns
    leave_city_out(data / "whole" / "splits.parquet", shards, "kaartinkaupunki", derived)
    assert derived.stat().st_mtime_ns == before  # the table it holds already is not written again
    with pytest.raises(PipelineError, match="holds no episode of nowhere"):
        leave_city_out(
            data / "whole" / "splits.parquet", shards, "nowhere", data / "refused" / "splits.parquet"
        )
    with pytest.raises(PipelineError, match=r"held out of .* whole already"):
        leave_city_out(
            data / "held" / "splits.parquet", shards, "kluuvi", data / "refused" / "splits.parquet"
        )
    assert not (data / "refused").exists()
