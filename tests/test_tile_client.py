"""The tile client survives a flaky server, fails clearly on a dead one, and never fetches a tile twice."""

from __future__ import annotations

import socket
import time
from pathlib import Path

import cv2
import mercantile
import numpy as np
import pytest

from pipeline.base.errors import TileFetchError
from pipeline.tiles.client import ClientSettings, TileClient, decode_tile
from pipeline.tiles.http import USER_AGENT
from tests.flaky_server import FlakyTileServer, solid_tile_png

TILE = mercantile.Tile(596931, 303519, 20)
PATH = f"/{TILE.z}/{TILE.x}/{TILE.y}.png"


def settings_for(url: str, **overrides: float) -> ClientSettings:
    base = {"connect_timeout_s": 0.5, "read_timeout_s": 0.5, "retries": 3, "backoff_s": 0.01}
    return ClientSettings(url_template=url, **(base | overrides))  # type: ignore[arg-type]


def expected_tile() -> np.ndarray:
    image = cv2.imdecode(np.frombuffer(solid_tile_png(TILE.z, TILE.x, TILE.y), np.uint8), cv2.IMREAD_COLOR)
    assert image is not None
    return image


@pytest.mark.parametrize("fault", ["500", "503", "429", "hang", "truncate", "html", "corrupt"])
def test_client_retries_through_each_fault(tmp_path: Path, fault: str) -> None:
    with FlakyTileServer() as server, TileClient(settings_for(server.url_template), tmp_path) as client:
        server.script[PATH] = [fault, fault]
        image = client.tile(TILE)
        assert server.requests[PATH] == 3
    np.testing.assert_array_equal(image, expected_tile())


def test_client_gives_up_with_the_url_and_reason(tmp_path: Path) -> None:
    with FlakyTileServer() as server, TileClient(settings_for(server.url_template), tmp_path) as client:
        server.script[PATH] = ["503"] * 10
        with pytest.raises(
            TileFetchError, match=r"tile http://127\.0\.0\.1:\d+/20/596931/303519\.png.*HTTP 503"
        ):
            client.tile(TILE)
        assert server.requests[PATH] == 4  # the first try and 3 retries
        assert not client.cache_path(TILE).exists()


def test_client_does_not_retry_a_missing_tile(tmp_path: Path) -> None:
    with FlakyTileServer() as server, TileClient(settings_for(server.url_template), tmp_path) as client:
        server.script[PATH] = ["404"]
        with pytest.raises(TileFetchError, match="HTTP 404"):
            client.tile(TILE)
        assert server.requests[PATH] == 1


def test_client_fails_clearly_when_the_server_is_down(tmp_path: Path) -> None:
    with socket.socket() as probe:  # a port that nothing listens on
        probe.bind(("127.0.0.1", 0))
        port = probe.getsockname()[1]
    url = f"http://127.0.0.1:{port}/{{z}}/{{x}}/{{y}}.png"
    start = time.monotonic()
    with TileClient(settings_for(url), tmp_path) as client, pytest.raises(TileFetchError) as info:
        client.tile(TILE)
    assert f"127.0.0.1:{port}" in str(info.value) and "connection failed" in str(info.value)
    assert time.monotonic() - start < 10


def test_cache_makes_a_rerun_fetch_nothing(tmp_path: Path) -> None:
    tiles = [mercantile.Tile(596931 + dx, 303519 + dy, 20) for dx in range(3) for dy in range(3)]
    with FlakyTileServer() as server:
        with TileClient(settings_for(server.url_template), tmp_path) as first:
            images = first.tiles(tiles)
            assert first.fetched == 9
        with TileClient(settings_for(server.url_template), tmp_path) as second:
            again = second.tiles(tiles)
            assert second.fetched == 0
        assert sum(server.requests.values()) == 9
    for tile in tiles:
        np.testing.assert_array_equal(images[tile], again[tile])


def test_a_corrupt_cache_entry_is_fetched_again(tmp_path: Path) -> None:
    with FlakyTileServer() as server, TileClient(settings_for(server.url_template), tmp_path) as client:
        client.tile(TILE)
        client.cache_path(TILE).write_bytes(b"\x89PNG\r\n\x1a\n broken")
        np.testing.assert_array_equal(client.tile(TILE), expected_tile())
        assert server.requests[PATH] == 2


def test_decode_tile_rejects_what_is_not_a_256px_png() -> None:
    assert decode_tile(b"GIF89a") is None
    _, small = cv2.imencode(".png", np.zeros((128, 128, 3), np.uint8))
    assert decode_tile(small.tobytes()) is None
    assert decode_tile(solid_tile_png(20, 1, 2)) is not None


def test_requests_name_the_project() -> None:
    assert USER_AGENT.startswith("hmp-drl-pipeline/")
