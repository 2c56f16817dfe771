"""Fault handling end to end, on real data (2 x 2 maps of Vaduz, from the Liechtenstein country extract):
behind a proxy that injects every kind of tile-server fault, with the server down, with a full disk or a
permission error, and with workers that die, every item ends either done or recorded as failed with its
reason, nothing partial is read as complete, and a re-run gives the clean run's dataset byte for byte."""

from __future__ import annotations

import errno
import os
import re
import socket
import time
import tomllib
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import mercantile
import pytest
import requests

from pipeline.base import atomic
from pipeline.frozen.manifests import MANIFEST
from pipeline.jobs.runner import Pipeline, StageReport
from pipeline.jobs.stage import Stage, StageContext
from pipeline.recipe import Recipe, parse_recipe
from pipeline.recipe.settings import SplitSettings
from pipeline.stages import all_stages
from pipeline.stages.fetch import FetchStage
from pipeline.stages.splits import target_counts
from pipeline.tileserver.server import EmbeddedTileServer
from tests.conftest import LIECHTENSTEIN_PBF, vaduz_recipe
from tests.fault_proxy import FAULT_KINDS, PNG_SIGNATURE, FaultProxy
from tests.test_kill_resume import FROZEN, outputs

VIEWPOINTS = ["r0000c0000", "r0000c0001", "r0001c0000", "r0001c0001"]
PATIENT = {"connect_timeout_s": 1.0, "read_timeout_s": 1.0, "retries": 8, "backoff_s": 0.1}
"""Tile settings of every run: short timeouts, and retries enough to outlast a 20 % fault rate."""
IMPATIENT = {"retries": 1}
"""For runs meant to fail some items (retries are no setting of the fetch fingerprint, so a patient
re-run retries exactly the failed items)."""
PROXY_BOUNDS = {"max_requests": 3000, "max_lifetime_s": 90.0}
SLOW_S = 2.0
"""How long a slow answer takes: longer than the read timeout."""
SEED = 1
"""The fault pattern is fixed by the seed (per tile and attempt), so runs repeat exactly; at 20 % a tile
outlasts 8 retries only after 9 faults in a row (0.2^9), and the test checks that every kind occurred."""
TILE = mercantile.tile(9.522, 47.139, 20)


def vaduz(directory: Path, source: str, **tiles: float) -> Recipe:
    """The Vaduz recipe with tiles from the URL template ``source``."""
    path = vaduz_recipe(directory)
    raw = tomllib.loads(path.read_text())
    raw["tiles"] = {"source": source, **PATIENT, **tiles}
    return parse_recipe(raw, path)


def run(
    recipe: Recipe, data_dir: Path, jobs: int = 2, stages: list[Stage] | None = None
) -> dict[str, StageReport]:
    """Run every stage in-process; the reports by stage."""
    pipeline = Pipeline(recipe, all_stages() if stages is None else stages, data_dir)
    return {report.stage: report for report in pipeline.run(jobs=jobs, progress=False)}


def failures(reports: dict[str, StageReport]) -> dict[str, dict[str, str]]:
    """Failed items and their reasons, by stage (stages without failures left out)."""
    return {name: {f.item: f.reason for f in r.failed} for name, r in reports.items() if r.failed}


def dataset(city_dir: Path, source: str) -> dict[str, bytes]:
    """Every frozen output (snapshots, maps, pairs, shards, splits; hidden files too), byte for byte, with
    the tile source's URL, which names this run's port, replaced by a placeholder, and so the shards'
    manifest's sha256 (which the splits' manifest names) too."""
    manifest = city_dir / "shards" / MANIFEST
    named = [(source.encode(), b"<source>")]
    if manifest.exists():
        named.append((atomic.file_sha256(manifest).encode(), b"<manifest sha256>"))

    def placed(data: bytes) -> bytes:
        for value, placeholder in named:
            data = data.replace(value, placeholder)
        return data

    return {name: placed(data) for name, data in outputs(city_dir, FROZEN).items()}


def partials(city_dir: Path) -> list[Path]:
    return sorted(city_dir.rglob(f"*{atomic.PARTIAL_SUFFIX}"))


def stages_holding(city_dir: Path, item: str) -> set[str]:
    """The stages with an output file of ``item``."""
    return {p.parent.name for p in city_dir.glob(f"*/{item}.*")}


def unused_port() -> int:
    with socket.socket() as probe:
        probe.bind(("127.0.0.1", 0))
        return probe.getsockname()[1]


@pytest.fixture(scope="module")
def tile_server(tmp_path_factory: pytest.TempPathFactory) -> Iterator[EmbeddedTileServer]:
    vaduz_recipe(tmp_path_factory.mktemp("recipe"))  # skips without the fixture
    with EmbeddedTileServer(LIECHTENSTEIN_PBF, cache_dir=tmp_path_factory.mktemp("tileserver")) as server:
        yield server


@pytest.fixture(scope="module")
def clean(tile_server: EmbeddedTileServer, tmp_path_factory: pytest.TempPathFactory) -> dict[str, bytes]:
    """The dataset of a run straight from the embedded server (which also warms its render cache)."""
    directory = tmp_path_factory.mktemp("clean")
    reports = run(vaduz(directory, tile_server.url_template), directory / "data")
    assert failures(reports) == {}
    return dataset(directory / "data" / "vaduz", tile_server.url_template)


@pytest.fixture
def start_proxy(tile_server: EmbeddedTileServer) -> Iterator[Callable[..., FaultProxy]]:
    """Starts fault proxies in front of the embedded server; each is stopped after the test."""
    proxies: list[FaultProxy] = []

    def start(**options: Any) -> FaultProxy:
        proxy = FaultProxy(tile_server.url_template, **{**PROXY_BOUNDS, "slow_s": SLOW_S, **options})
        proxies.append(proxy.start())
        return proxy

    yield start
    for proxy in proxies:
        proxy.stop()


def test_twenty_percent_faults_give_the_same_dataset(
    tmp_path: Path, clean: dict[str, bytes], start_proxy: Callable[..., FaultProxy]
) -> None:
    proxy = start_proxy(fault_rate=0.2, seed=SEED)
    reports = run(vaduz(tmp_path, proxy.url_template), tmp_path / "data")

    assert failures(reports) == {}
    assert dataset(tmp_path / "data" / "vaduz", proxy.url_template) == clean
    assert set(FAULT_KINDS) <= set(proxy.injected), proxy.injected
    faults = sum(proxy.injected[kind] for kind in FAULT_KINDS)
    assert 0.1 < faults / (faults + proxy.forwarded) < 0.35
    assert not proxy.exhausted


def test_faults_that_outlast_the_retries_fail_items_naming_the_tile_and_a_rerun_completes(
    tmp_path: Path, clean: dict[str, bytes], start_proxy: Callable[..., FaultProxy]
) -> None:
    # No flap windows and one process: which tiles fail then depends on the seed alone, not on timing.
    proxy = start_proxy(fault_rate=0.3, seed=SEED, kinds=[k for k in FAULT_KINDS if k != "flap"])
    city = tmp_path / "data" / "vaduz"
    impatient = vaduz(tmp_path, proxy.url_template, **IMPATIENT)
    fetch = run(impatient, tmp_path / "data", jobs=1)["fetch"]

    failed = {f.item: f.reason for f in fetch.failed}
    assert 0 < len(failed) < len(VIEWPOINTS) and fetch.completed == len(VIEWPOINTS) - len(failed)
    tile_url = re.escape(proxy.url_template.split("{z}")[0]) + r"20/\d+/\d+\.png"
    for item, reason in failed.items():
        assert re.fullmatch(rf"TileFetchError: tile {tile_url} failed after 2 attempt\(s\): .+", reason)
        assert stages_holding(city, item) == set()
    status = {s.stage: s for s in Pipeline(impatient, all_stages(), tmp_path / "data").status()}["fetch"]
    assert (status.done, status.failed, status.pending) == (fetch.completed, fetch.failed, 0)
    assert partials(city) == []

    proxy.fault_rate = 0.0
    rerun = run(vaduz(tmp_path, proxy.url_template), tmp_path / "data")["fetch"]
    assert (rerun.skipped, rerun.completed, rerun.failed) == (len(VIEWPOINTS) - len(failed), len(failed), [])
    assert dataset(city, proxy.url_template) == clean
    assert partials(city) == []


def test_fetch_fails_while_the_tile_server_is_down_and_a_rerun_once_it_is_up_completes(
    tmp_path: Path, clean: dict[str, bytes], tile_server: EmbeddedTileServer
) -> None:
    port = unused_port()
    source = f"http://127.0.0.1:{port}/{{z}}/{{x}}/{{y}}.png"
    fetch = run(vaduz(tmp_path, source, **IMPATIENT), tmp_path / "data")["fetch"]

    assert [f.item for f in fetch.failed] == VIEWPOINTS
    for failure in fetch.failed:
        assert f"tile http://127.0.0.1:{port}/20/" in failure.reason and "connection failed" in failure.reason

    with EmbeddedTileServer(tile_server.osm_path, cache_dir=tile_server.cache_dir, port=port):
        reports = run(vaduz(tmp_path, source), tmp_path / "data")
    assert failures(reports) == {} and reports["fetch"].completed == len(VIEWPOINTS)
    assert dataset(tmp_path / "data" / "vaduz", source) == clean


DISK_ERRORS = {
    ("fetch", "r0000c0001.png"): (OSError, errno.EIO),
    ("classify", "r0001c0000.json"): (PermissionError, errno.EACCES),
}
"""Writes that fail, by (stage, file): the disk fails under a snapshot, a sidecar may not be written. (A
full disk is no item's fault: it stops the run instead, see tests/test_disk_full.py.)"""


def failing_writes(errors: dict[tuple[str, str], tuple[type[OSError], int]]) -> Callable[..., None]:
    """``atomic.write_bytes``, except that the files named in ``errors`` fail half-way through."""
    write_bytes = atomic.write_bytes

    def write_or_fail(path: Path, data: bytes, *, fsync: bool = True) -> None:
        if (path.parent.name, path.name) not in errors:
            return write_bytes(path, data, fsync=fsync)
        error, code = errors[path.parent.name, path.name]
        with atomic.atomic_path(path, fsync=fsync) as tmp:
            tmp.write_bytes(data[: len(data) // 2])
            raise error(code, os.strerror(code), str(tmp))

    return write_or_fail


def test_disk_and_permission_errors_fail_only_their_items_and_a_rerun_completes(
    tmp_path: Path, clean: dict[str, bytes], tile_server: EmbeddedTileServer, monkeypatch: pytest.MonkeyPatch
) -> None:
    source, city = tile_server.url_template, tmp_path / "data" / "vaduz"
    with monkeypatch.context() as patch:
        patch.setattr(atomic, "write_bytes", failing_writes(DISK_ERRORS))
        reports = run(vaduz(tmp_path, source), tmp_path / "data", jobs=1)  # in-process: the patch applies

    failed = failures(reports)
    # Stages after them still run on what is there (splits share fractions by largest remainder).
    assert failed.keys() >= {"fetch", "classify"}
    assert failed["fetch"].keys() == {"r0000c0001"} and failed["classify"].keys() == {"r0001c0000"}
    partial = r"'[^']*/\.r\d{4}c\d{4}\.\w+\.[0-9a-f]{8}\.partial'"
    io_error = rf"OSError: \[Errno {errno.EIO}\] Input/output error: {partial}"
    assert re.fullmatch(io_error, failed["fetch"]["r0000c0001"])
    denied = rf"PermissionError: \[Errno {errno.EACCES}\] Permission denied: {partial}"
    assert re.fullmatch(denied, failed["classify"]["r0001c0000"])
    assert partials(city) == []
    # Nothing downstream of a failure holds the item (the classify snapshot written before its sidecar
    # failed is never read: the ledger does not list it as done).
    assert stages_holding(city, "r0000c0001") == set()
    assert stages_holding(city, "r0001c0000") <= {"fetch", "classify"}

    assert failures(run(vaduz(tmp_path, source), tmp_path / "data")) == {}
    assert dataset(city, source) == clean
    assert partials(city) == []


def test_split_fractions_fit_a_dataset_shrunk_by_failures() -> None:
    counts = target_counts(SplitSettings(train=0.5, val=0.25, test=0.25), 3)
    assert sum(counts.values()) <= 3


class FetchThatKillsItsWorker(FetchStage):
    """The fetch stage, except that while ``poison`` exists the worker running ``victim`` dies half-way
    through writing its snapshot, as under SIGKILL or the OOM killer. ``once``: the death removes the
    poison; else the other items wait (up to a second) for a death, so that they are surely in flight when
    it happens, as the neighbours of an item that runs out of memory are."""

    def __init__(self, victim: str, poison: Path, once: bool) -> None:
        self.victim, self.poison, self.once = victim, poison, once
        self.deaths = poison.parent / "deaths"
        self.deaths.mkdir(exist_ok=True)

    def run_item(self, ctx: StageContext, env: Any, item: str, payload: Any) -> list[Path]:
        if item == self.victim and self.poison.exists():
            if self.once:
                self.poison.unlink()
            (self.deaths / str(os.getpid())).touch()
            with atomic.atomic_path(ctx.stage_dir(self.name) / f"{item}.png") as tmp:
                tmp.write_bytes(PNG_SIGNATURE + b"half a snapshot")
                os._exit(1)
        if item != self.victim and not self.once and self.poison.exists():
            deaths, deadline = len(list(self.deaths.iterdir())), time.monotonic() + 1.0
            while len(list(self.deaths.iterdir())) == deaths and time.monotonic() < deadline:
                time.sleep(0.01)
        return super().run_item(ctx, env, item, payload)


def run_with_a_worker_killer(
    tmp_path: Path, source: str, victim: str, once: bool
) -> tuple[dict[str, StageReport], Path]:
    """A run (2 loky workers) whose fetch kills the worker that runs ``victim``; its reports and poison."""
    poison = tmp_path / "poison"
    poison.touch()
    killer = FetchThatKillsItsWorker(victim, poison, once)
    stages = [killer if stage.name == FetchStage.name else stage for stage in all_stages()]
    return run(vaduz(tmp_path, source), tmp_path / "data", stages=stages), poison


def test_a_worker_that_dies_mid_item_is_replaced_and_the_item_completes(
    tmp_path: Path, clean: dict[str, bytes], tile_server: EmbeddedTileServer
) -> None:
    source, city = tile_server.url_template, tmp_path / "data" / "vaduz"
    reports, poison = run_with_a_worker_killer(tmp_path, source, VIEWPOINTS[1], once=True)

    assert not poison.exists(), "the worker did not die"
    assert failures(reports) == {} and reports["fetch"].completed == len(VIEWPOINTS)
    # Only fetch temporaries are left, named so that nothing reads them as outputs: the dead worker's, and
    # maybe the other worker's, since loky stops the whole pool when one of its workers dies.
    temporaries = tuple(f".{viewpoint}.png." for viewpoint in VIEWPOINTS)
    assert all(p.name.startswith(temporaries) for p in partials(city)), partials(city)

    assert failures(run(vaduz(tmp_path, source), tmp_path / "data")) == {}
    assert partials(city) == []
    assert dataset(city, source) == clean


def test_an_item_that_kills_every_worker_is_recorded_as_failed_and_a_rerun_completes(
    tmp_path: Path, clean: dict[str, bytes], tile_server: EmbeddedTileServer
) -> None:
    source, city = tile_server.url_template, tmp_path / "data" / "vaduz"
    reports, poison = run_with_a_worker_killer(tmp_path, source, VIEWPOINTS[0], once=False)

    fetch = reports["fetch"]
    failed = {f.item: f.reason for f in fetch.failed}
    assert VIEWPOINTS[0] in failed and fetch.completed + len(failed) == len(VIEWPOINTS)
    assert all(reason.startswith("its worker died while it ran") for reason in failed.values())
    assert all(stages_holding(city, item) <= {"fetch"} for item in failed)  # a lost result is never read

    poison.unlink()
    assert failures(run(vaduz(tmp_path, source), tmp_path / "data")) == {}
    assert partials(city) == []
    assert dataset(city, source) == clean


def test_an_item_that_kills_every_worker_fails_alone(tmp_path: Path, tile_server: EmbeddedTileServer) -> None:
    reports, _ = run_with_a_worker_killer(tmp_path, tile_server.url_template, VIEWPOINTS[0], once=False)
    fetch = reports["fetch"]
    assert [f.item for f in fetch.failed] == [VIEWPOINTS[0]] and fetch.completed == len(VIEWPOINTS) - 1


def tile_statuses(proxy: FaultProxy, wait_s: float = 0.0) -> list[int]:
    """The statuses of two requests for one Vaduz tile, ``wait_s`` apart."""
    url = proxy.url_template.format(z=TILE.z, x=TILE.x, y=TILE.y)
    first = requests.get(url, timeout=30).status_code
    time.sleep(wait_s)
    return [first, requests.get(url, timeout=30).status_code]


def test_the_proxy_answers_503_once_its_request_budget_is_spent(
    start_proxy: Callable[..., FaultProxy],
) -> None:
    proxy = start_proxy(fault_rate=0.0, max_requests=1)
    assert tile_statuses(proxy) == [200, 503] and proxy.exhausted


def test_the_proxy_answers_503_once_its_lifetime_is_over(start_proxy: Callable[..., FaultProxy]) -> None:
    proxy = start_proxy(fault_rate=0.0, max_lifetime_s=1.0)
    assert tile_statuses(proxy, wait_s=1.1) == [200, 503] and proxy.exhausted
