"""Each environment variable is read when it is used, not when a module is imported: every variable here is
set after the modules that honour it were imported, and each of them sees it."""

from __future__ import annotations

import hashlib
import json
from pathlib import Path

import pytest

from pipeline.base import environment
from pipeline.base.backends import Backend
from pipeline.cli import build_parser
from pipeline.semantics.colour_table import lut_path
from pipeline.semantics.palette import DEFAULT_PALETTE, get_palette
from pipeline.tileserver.carto.stack import load_state
from pipeline.tileserver.extracts import default_cache_dir as extract_cache_dir
from pipeline.tileserver.extracts import fetch_extract
from pipeline.tileserver.server import EmbeddedTileServer
from pipeline.tileserver.store import default_cache_dir as store_cache_dir


def test_the_cache_dir_moves_every_cache(monkeypatch: pytest.MonkeyPatch, tmp_path: Path) -> None:
    monkeypatch.setenv("HMP_CACHE_DIR", str(tmp_path))
    assert lut_path(get_palette(DEFAULT_PALETTE), 8).parent == tmp_path / "lut"
    assert extract_cache_dir() == tmp_path / "osm"
    assert store_cache_dir() == tmp_path / "tileserver"
    assert EmbeddedTileServer(tmp_path / "city.osm.pbf").cache_dir == tmp_path / "tileserver"


def test_unset_variables_take_their_defaults(monkeypatch: pytest.MonkeyPatch) -> None:
    for name in ("HMP_CACHE_DIR", "HMP_DATA_DIR", "HMP_CARTO_DIR", "HMP_OSM_FILE", "HMP_OSM_DIR"):
        monkeypatch.delenv(name, raising=False)
    monkeypatch.delenv("HMP_BACKEND", raising=False)
    monkeypatch.setenv("HMP_SCHEDULER", "")  # empty counts as unset
    assert environment.cache_dir() == Path.home() / ".cache" / "hmp-drl"
    assert environment.data_dir() == Path("data")
    assert environment.carto_dir() == Path("/var/lib/hmp-drl-carto")
    assert environment.osm_file_override() is None and environment.osm_dir() is None
    assert (Backend().name, Backend().scheduler) == ("loky", None)


def test_the_data_dir_is_the_cli_default(monkeypatch: pytest.MonkeyPatch, tmp_path: Path) -> None:
    monkeypatch.setenv("HMP_DATA_DIR", str(tmp_path))
    assert build_parser().parse_args(["status", "helsinki"]).data_dir == tmp_path


def test_the_backend_and_scheduler_are_defaults(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("HMP_BACKEND", "dask")
    monkeypatch.setenv("HMP_SCHEDULER", "tcp://127.0.0.1:8786")
    assert (Backend().name, Backend().scheduler) == ("dask", "tcp://127.0.0.1:8786")
    args = build_parser().parse_args(["run", "helsinki"])
    assert (args.backend, args.scheduler) == ("dask", "tcp://127.0.0.1:8786")


def test_the_carto_dir_holds_the_stack_state(monkeypatch: pytest.MonkeyPatch, tmp_path: Path) -> None:
    monkeypatch.setenv("HMP_CARTO_DIR", str(tmp_path))
    assert load_state() is None
    (tmp_path / "state.json").write_text(json.dumps({"port": 8080, "osm": "x.osm.pbf", "osm_sha256": "0"}))
    state = load_state()
    assert state is not None and state.port == 8080


def test_the_osm_file_replaces_a_download(monkeypatch: pytest.MonkeyPatch, tmp_path: Path) -> None:
    local = tmp_path / "local.osm.pbf"
    local.write_bytes(b"not a real extract, but its own bytes")
    monkeypatch.setenv("HMP_OSM_FILE", str(local))
    sha256 = hashlib.sha256(local.read_bytes()).hexdigest()
    url = "https://unreachable.invalid/city.osm.pbf"
    cached = fetch_extract(url, sha256, tmp_path / "cache", progress=False)
    assert cached == tmp_path / "cache" / f"{sha256}.osm.pbf" and cached.read_bytes() == local.read_bytes()


def test_the_osm_dir_replaces_a_download(monkeypatch: pytest.MonkeyPatch, tmp_path: Path) -> None:
    folder = tmp_path / "extracts"
    folder.mkdir()
    (folder / "any-name.osm.pbf").write_bytes(b"a folder's extract")
    monkeypatch.delenv("HMP_OSM_FILE", raising=False)
    monkeypatch.setenv("HMP_OSM_DIR", str(folder))
    assert environment.osm_dir() == folder
    sha256 = hashlib.sha256(b"a folder's extract").hexdigest()
    url = "https://unreachable.invalid/city.osm.pbf"
    cached = fetch_extract(url, sha256, tmp_path / "cache", progress=False)
    assert cached.read_bytes() == b"a folder's extract"
