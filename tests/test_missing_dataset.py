"""A newcomer's first wrong turns with the data, each answered by what to run: a city not built yet (the
command that builds it, and the one for the nine training cities), and a city's folder given where its
shards folder is meant."""

from __future__ import annotations

import shutil
from pathlib import Path

import pytest

from hmp.__main__ import main as hmp_main
from pipeline.base.errors import DatasetError
from pipeline.frozen.dataset import Dataset


def test_a_city_not_built_yet_names_the_commands_that_build_it(tmp_path: Path) -> None:
    with pytest.raises(DatasetError, match=r"make dataset CITY=kotka.*make train-data"):
        Dataset([tmp_path / "kotka" / "shards"])


def test_a_city_folder_for_its_shards_is_pointed_to_them(tmp_path: Path, kluuvi_dataset: Dataset) -> None:
    city = tmp_path / "kluuvi"
    shutil.copytree(kluuvi_dataset.shard_dirs[0], city / "shards")
    with pytest.raises(DatasetError, match=rf"its dataset is {city / 'shards'}"):
        Dataset([city])


def test_the_cli_gives_the_same_advice_in_one_line(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    missing = tmp_path / "data" / "kotka" / "shards"
    code = hmp_main(["evaluate", "--data", str(missing), "--out", str(tmp_path / "out"), "--episodes", "1"])
    err = capsys.readouterr().err.strip().splitlines()
    assert code != 0 and len(err) == 1
    assert "make dataset CITY=kotka" in err[0] and "Traceback" not in err[0]
