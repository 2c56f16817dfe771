"""The Dask backend (a LocalCluster of 2 workers) writes the same dataset as loky, byte for byte."""

from __future__ import annotations

from pathlib import Path

import pytest

from pipeline.base.backends import Backend
from pipeline.base.errors import PipelineError
from pipeline.jobs.runner import Pipeline
from pipeline.recipe import load_recipe
from pipeline.stages import all_stages
from tests.conftest import vaduz_recipe

FROZEN = ("fetch", "classify", "occupancy", "pairs", "shards", "splits")


def frozen_files(city_dir: Path) -> dict[str, bytes]:
    files = (p for s in FROZEN for p in sorted((city_dir / s).rglob("*")) if p.is_file())
    return {str(p.relative_to(city_dir)): p.read_bytes() for p in files}  # the card's pictures too


def test_dask_local_cluster_gives_the_loky_dataset(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """On Vaduz, from the whole-country Liechtenstein extract."""
    recipe = load_recipe(vaduz_recipe(tmp_path, monkeypatch))
    runs = {}
    for name in ("loky", "dask"):
        pipeline = Pipeline(recipe, all_stages(), tmp_path / name)
        reports = pipeline.run(progress=False, backend=Backend(name, None, 2))
        assert all(not r.failed for r in reports), name
        runs[name] = frozen_files(pipeline.city_dir)
    assert "shards/manifest.json" in runs["loky"]
    assert runs["dask"] == runs["loky"]


def test_backend_settings_are_checked() -> None:
    with pytest.raises(PipelineError, match="unknown backend 'spark'"):
        Backend("spark")
    with pytest.raises(PipelineError, match="needs the dask backend"):
        Backend("loky", "tcp://127.0.0.1:8786")


_GROWN: list = []


def _grow(megabytes: int) -> int:
    """A worker's item that keeps ``megabytes`` more (as the workers' caches do) and names its process."""
    import os
    import time

    import numpy as np

    _GROWN.append(np.ones(megabytes << 20, np.uint8))
    time.sleep(1.2)  # loky checks a worker's size at most once a second
    return os.getpid()


def test_workers_that_keep_caches_are_not_replaced_as_leaking() -> None:
    """loky replaces a worker that grew by 300 MB since its first item (with a warning); ours keep their
    caches (envs, maps, a network), so two workers serve every item, however much they keep."""
    import warnings

    from joblib import delayed

    from pipeline.base.backends import parallel

    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        pids = list(parallel(Backend("loky", None, 2), 12)(delayed(_grow)(m) for m in [0, 0] + [150] * 10))
    assert len(set(pids)) == 2
    assert not [w for w in caught if "worker stopped" in str(w.message)]
