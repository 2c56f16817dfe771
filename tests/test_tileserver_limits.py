"""The tile server and its client stay bounded and quiet under bad input: ``truth`` refuses a size it cannot
draw in one line, before any work; idle, half-sent and trickling connections are cut after the timeout and
cannot grow the thread count; a full disk or a vanished client is one line or none, never a traceback; and
a corrupt or cut PNG is refused before libpng sees it, so it prints nothing and is retried."""

from __future__ import annotations

import errno
import socket
import struct
import subprocess
import sys
import textwrap
import threading
import time
from collections.abc import Iterator
from pathlib import Path
from urllib.parse import urlsplit

import cv2
import mercantile
import numpy as np
import pytest
import requests

from pipeline.base.errors import TileFetchError
from pipeline.tiles import http
from pipeline.tiles.client import TileClient, decode_tile
from pipeline.tiles.png import png_problem
from pipeline.tileserver import EmbeddedTileServer, render
from pipeline.tileserver.__main__ import main as tileserver_main
from pipeline.tileserver.truth import TRUTH_BYTES_PER_PX
from tests.conftest import CARTO
from tests.flaky_server import FlakyTileServer
from tests.test_tile_client import PATH, TILE, expected_tile, settings_for

KOTKA_TILE = mercantile.Tile(75348, 37674, 17)
"""In the middle of the Kotka extract: streets, buildings, water."""
REAL_TILE = CARTO / "helsinki" / "tiles" / "20" / "596957" / "303507.png"
"""A real openstreetmap-carto tile (the busiest of the fixtures)."""


@pytest.fixture(scope="module")
def cache_dir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return tmp_path_factory.mktemp("tileserver-limits")


def serve(kotka_pbf: Path, cache_dir: Path, timeout_s: float, max_connections: int) -> EmbeddedTileServer:
    """A started Kotka server with these limits (the store is built once, in the module's cache)."""
    server = EmbeddedTileServer(kotka_pbf, cache_dir, timeout_s=timeout_s, max_connections=max_connections)
    return server.start()


@pytest.fixture
def quick_server(kotka_pbf: Path, cache_dir: Path) -> Iterator[EmbeddedTileServer]:
    """A server that gives each connection half a second and serves at most 16 at once."""
    server = serve(kotka_pbf, cache_dir, timeout_s=0.5, max_connections=16)
    yield server
    server.stop()


def address(server: EmbeddedTileServer) -> tuple[str, int]:
    host, port = server.url_template.removeprefix("http://").split("/")[0].split(":")
    return host, int(port)


def tile_url(server: EmbeddedTileServer, tile: mercantile.Tile = KOTKA_TILE) -> str:
    return server.url_template.format(z=tile.z, x=tile.x, y=tile.y)


def seconds_until_closed(sock: socket.socket, trickle: bytes = b"", limit_s: float = 3.0) -> float:
    """How long until the server closes ``sock``, sending ``trickle`` one byte per 0.1 s meanwhile."""
    start = time.monotonic()
    sock.settimeout(0.1)
    sent = 0
    while time.monotonic() - start < limit_s:
        try:
            if sock.recv(1024) == b"":
                return time.monotonic() - start
        except TimeoutError:
            if sent < len(trickle):
                try:
                    sock.send(trickle[sent : sent + 1])
                except (BrokenPipeError, ConnectionResetError):
                    return time.monotonic() - start
                sent += 1
        except ConnectionResetError:
            return time.monotonic() - start
    return float("inf")


# --- truth: a size is checked before any work ---------------------------------------------------------------


def truth_args(osm: Path, cache: Path, out: Path, bbox: list[str], size: list[str]) -> list[str]:
    """The ``truth`` command line, with ``bbox`` and ``size`` as a user types them."""
    files = ["--osm", str(osm), "--cache-dir", str(cache), "--out", str(out)]
    return ["truth", *files, "--bbox-3857", *bbox, "--size", *size]


@pytest.mark.parametrize(
    ("side", "gib"),
    [(100_000, "596.0"), (60_000, "214.6"), (20_000, "23.8")],  # a Mapnik RuntimeError, bad_alloc, 8.9 GiB
)
def test_truth_refuses_a_size_beyond_its_memory_limit_in_one_line(
    kotka_pbf: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str], side: int, gib: str
) -> None:
    cache, out = tmp_path / "cache", tmp_path / "out" / "classes.png"
    args = truth_args(kotka_pbf, cache, out, ["0", "0", "100", "100"], [str(side), str(side)])
    assert tileserver_main(args) == 2
    captured = capsys.readouterr()
    assert captured.out == ""
    assert captured.err == (
        f"error: --size {side} {side} needs {gib} GiB of memory ({side * side:,} px × {TRUTH_BYTES_PER_PX} "
        f"bytes), above the limit of 4 GiB: draw a smaller size, or pass --max-memory-gib "
        f"{int(float(gib)) + 1} if this machine has it\n"
    )
    assert not cache.exists() and not out.parent.exists()  # no store built, nothing written


@pytest.mark.parametrize(
    ("bbox", "size", "message"),
    [
        ("0 0 100 100", "0 300", "--size 0 300: width and height must be at least 1 px"),
        ("0 0 100 100", "300 -5", "--size 300 -5: width and height must be at least 1 px"),
        ("100 0 100 100", "300 300", "--bbox-3857 100 0 100 100: must be a non-empty box"),
        ("0 100 100 0", "300 300", "--bbox-3857 0 100 100 0: must be a non-empty box"),
        ("0 0 inf 100", "300 300", "--bbox-3857 0 0 inf 100: must be a non-empty box"),
        ("nan 0 100 100", "300 300", "--bbox-3857 nan 0 100 100: must be a non-empty box"),
    ],
)
def test_truth_refuses_an_empty_size_or_box_in_one_line(
    kotka_pbf: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str], bbox: str, size: str, message: str
) -> None:
    cache, out = tmp_path / "cache", tmp_path / "classes.png"
    assert tileserver_main(truth_args(kotka_pbf, cache, out, bbox.split(), size.split())) == 2
    err = capsys.readouterr().err
    assert err.startswith(f"error: {message}") and err.count("\n") == 1
    assert not cache.exists() and not out.exists()


def test_max_memory_gib_lets_a_user_who_means_it_draw_more(
    kotka_pbf: Path, cache_dir: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    x, y = mercantile.xy(26.94195, 60.53445)
    bbox = [str(v) for v in (x - 10, y - 10, x + 10, y + 10)]
    out = tmp_path / "classes.png"
    args = truth_args(kotka_pbf, cache_dir, out, bbox, ["64", "64"])  # 64 * 64 * 64 bytes: 0.00024 GiB
    assert tileserver_main([*args, "--max-memory-gib", "0.0001"]) == 2
    assert "above the limit of 0.0001 GiB" in capsys.readouterr().err and not out.exists()
    assert tileserver_main([*args, "--max-memory-gib", "0.001"]) == 0
    written = cv2.imread(str(out), cv2.IMREAD_UNCHANGED)
    assert written is not None and written.shape == (64, 64)


def test_the_memory_per_pixel_covers_a_real_truth_render(kotka_pbf: Path, cache_dir: Path) -> None:
    # The peak resident memory of a 1500 x 1500 render, in a fresh process (the kernel's high-water mark,
    # reset after warming up): TRUTH_BYTES_PER_PX must not undercount it, or the limit lets too much in.
    script = textwrap.dedent(f"""
        from pathlib import Path
        import mercantile
        from pipeline.tileserver import build_store, truth_raster
        store = build_store(Path({str(kotka_pbf)!r}), Path({str(cache_dir)!r}))
        x, y = mercantile.xy(26.94195, 60.53445)
        bbox = (x - 110, y - 110, x + 110, y + 110)
        kb = lambda field: next(int(l.split()[1]) for l in open("/proc/self/status") if l.startswith(field))
        truth_raster(store, bbox, (64, 64))  # loads Mapnik's style and fonts
        Path("/proc/self/clear_refs").write_text("5")
        before = kb("VmRSS:")
        truth_raster(store, bbox, (1500, 1500))
        print((kb("VmHWM:") - before) * 1024 / 1500**2)
    """)
    result = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True)
    assert result.returncode == 0, result.stderr
    bytes_per_px = float(result.stdout)
    assert 30 < bytes_per_px <= TRUTH_BYTES_PER_PX, bytes_per_px


# --- the server: bounded connections, timeouts, quiet socket errors ----------------------------------------


def test_half_open_connections_cannot_grow_the_thread_count(
    quick_server: EmbeddedTileServer, tmp_path: Path
) -> None:
    before = threading.active_count()
    holders = []
    for i in range(200):  # half send nothing, half send half a request line
        sock = socket.create_connection(address(quick_server), timeout=5)
        if i % 2:
            sock.sendall(b"GET /17/75348")
        holders.append(sock)
    time.sleep(0.2)  # the accept loop has seen them all
    try:
        assert threading.active_count() - before <= 16
        start = time.monotonic()
        settings = settings_for(quick_server.url_template, read_timeout_s=10, retries=6, backoff_s=0.3)
        with TileClient(settings, tmp_path) as client:
            image = client.tile(KOTKA_TILE)  # a 503 (Retry-After: 1) until the holders are cut, then the tile
        assert image.shape == (256, 256, 3) and time.monotonic() - start < 10
        assert all(seconds_until_closed(sock) < 1.5 for sock in holders)
    finally:
        for sock in holders:
            sock.close()


def test_a_connection_beyond_the_limit_hears_503_with_retry_after(kotka_pbf: Path, cache_dir: Path) -> None:
    """Every slot held by a request under way (half a request line sent): the newcomer hears 503."""
    server = serve(kotka_pbf, cache_dir, timeout_s=5.0, max_connections=2)
    holders = [socket.create_connection(address(server), timeout=5) for _ in range(2)]
    for sock in holders:
        sock.sendall(b"GET /17/75348")
    try:
        time.sleep(0.1)
        response = requests.get(tile_url(server), timeout=5)
        assert response.status_code == 503 and response.headers["Retry-After"] == "1"
        assert response.text == "too many connections, retry later\n"
        for sock in holders:
            sock.close()
        time.sleep(0.2)
        assert requests.get(tile_url(server), timeout=5).status_code == 200
    finally:
        for sock in holders:
            sock.close()
        server.stop()


def test_connections_that_send_nothing_cannot_keep_a_client_out(kotka_pbf: Path, cache_dir: Path) -> None:
    """A client holding every slot with connections that send nothing: each newcomer takes the slot of the
    one idle the longest (closed by the server), and is served at once."""
    server = serve(kotka_pbf, cache_dir, timeout_s=30.0, max_connections=4)
    holders = [socket.create_connection(address(server), timeout=5) for _ in range(4)]
    try:
        time.sleep(0.2)
        for _ in range(3):
            start = time.monotonic()
            assert requests.get(tile_url(server), timeout=5).status_code == 200
            assert time.monotonic() - start < 2.0  # not the 30 s timeout of the idle ones
        closed = [sock for sock in holders if seconds_until_closed(sock) < 0.5]
        assert len(closed) >= 1  # the longest idle were let go; the server never ran past its 4 slots
    finally:
        for sock in holders:
            sock.close()
        server.stop()


def test_the_tile_cache_stops_growing_at_its_limit_and_tiles_are_still_served(
    kotka_pbf: Path, tmp_path: Path, capfd: pytest.CaptureFixture[str]
) -> None:
    from pipeline.tileserver.render import folder_bytes

    cache = tmp_path / "cache"
    first = EmbeddedTileServer(kotka_pbf, cache, max_cache_gib=0.0)
    with first:
        response = requests.get(tile_url(first), timeout=30)
        assert response.status_code == 200 and decode_tile(response.content).shape == (256, 256, 3)
        assert folder_bytes(first.renderer.tile_dir) == 0  # drawn, served, not kept
        assert requests.get(tile_url(first), timeout=30).content == response.content  # drawn again alike
        assert first.renderer.metatiles_rendered == 2
    err = capfd.readouterr().err
    assert err.count("tileserver: the tile cache") == 1 and "its limit" in err and "Traceback" not in err
    with EmbeddedTileServer(kotka_pbf, cache) as second:  # the default limit: kept, then served from disk
        assert requests.get(tile_url(second), timeout=30).content == response.content
        assert folder_bytes(second.renderer.tile_dir) > 0
        requests.get(tile_url(second), timeout=30)
        assert second.renderer.metatiles_rendered == 1


@pytest.mark.parametrize(
    ("sent", "trickle"),
    [(b"", b""), (b"GET /17/75348/376", b""), (b"", b"GET /17/75348/37674.png HTTP/1.1\r\nHost: x\r\n")],
    ids=["silent", "half a request line", "a byte every 0.1 s"],
)
def test_a_request_that_does_not_arrive_is_cut_after_the_timeout(
    quick_server: EmbeddedTileServer, sent: bytes, trickle: bytes
) -> None:
    with socket.create_connection(address(quick_server), timeout=5) as sock:
        sock.sendall(sent)
        assert 0.4 < seconds_until_closed(sock, trickle) < 2.5  # the timeout is 0.5 s


def test_an_idle_keep_alive_connection_is_cut_and_the_pool_reconnects(
    quick_server: EmbeddedTileServer,
) -> None:
    session = http.session()  # the tile client's session, which retries nothing by itself
    neighbour = mercantile.Tile(KOTKA_TILE.x + 1, KOTKA_TILE.y, KOTKA_TILE.z)
    assert session.get(tile_url(quick_server), timeout=5).status_code == 200
    time.sleep(0.8)  # past the timeout: the server has closed the pooled connection
    assert session.get(tile_url(quick_server, neighbour), timeout=5).status_code == 200
    session.close()


def test_a_full_disk_is_one_line_and_a_500_not_a_traceback(
    quick_server: EmbeddedTileServer, monkeypatch: pytest.MonkeyPatch, capfd: pytest.CaptureFixture[str]
) -> None:
    def no_space(path: Path, data: bytes, fsync: bool = True) -> None:
        raise OSError(errno.ENOSPC, "No space left on device", str(path))

    monkeypatch.setattr(render, "write_bytes", no_space)
    cold = mercantile.Tile(KOTKA_TILE.x // 2, KOTKA_TILE.y // 2, 16)  # not rendered by any other test
    response = requests.get(tile_url(quick_server, cold), timeout=30)
    assert response.status_code == 500 and "No space left on device" in response.text
    err = capfd.readouterr().err
    assert err.count("\n") == 1 and "Traceback" not in err
    assert err.startswith("tileserver: request from 127.0.0.1:") and "[Errno 28] No space left" in err


def test_a_client_that_hangs_up_mid_request_leaves_no_trace(
    quick_server: EmbeddedTileServer, monkeypatch: pytest.MonkeyPatch, capfd: pytest.CaptureFixture[str]
) -> None:
    renderer = quick_server.renderer
    drawn = threading.Event()

    def slow_tile(z: int, x: int, y: int) -> bytes:
        time.sleep(0.3)  # long enough for the client's reset to arrive before the reply is written
        try:
            return type(renderer).tile(renderer, z, x, y)
        finally:
            drawn.set()

    monkeypatch.setattr(renderer, "tile", slow_tile)
    with socket.create_connection(address(quick_server), timeout=5) as sock:
        sock.sendall(f"GET {urlsplit(tile_url(quick_server)).path} HTTP/1.1\r\nHost: x\r\n\r\n".encode())
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_LINGER, struct.pack("ii", 1, 0))  # close = reset
    assert drawn.wait(10)
    time.sleep(0.2)  # the reply meets the reset
    assert capfd.readouterr().err == ""


# --- the client: bad PNGs never reach libpng ----------------------------------------------------------------


def damaged(kind: str) -> bytes:
    """The real tile with one kind of damage that a body can suffer on its way."""
    data = REAL_TILE.read_bytes()
    idat = data.index(b"IDAT")
    return {
        "cut in half": data[: len(data) // 2],
        "a flipped byte in IDAT": data[: idat + 20] + bytes([data[idat + 20] ^ 0xFF]) + data[idat + 21 :],
        "no IEND": data[:-12],
        "zeros after the signature": data[:8] + bytes(len(data) - 8),
        "garbage after IEND": data + b"<html>",
    }[kind]


@pytest.mark.parametrize(
    ("kind", "problem"),
    [
        ("cut in half", "cut short in chunk b'IDAT'"),
        ("a flipped byte in IDAT", "chunk b'IDAT' at byte 33 fails its CRC"),
        ("no IEND", "no IEND chunk"),
        ("zeros after the signature", "chunk b'\\x00\\x00\\x00\\x00' at byte 8 fails its CRC"),
        ("garbage after IEND", "6 bytes after IEND"),
    ],
)
def test_a_damaged_png_is_refused_before_libpng_prints_anything(
    kind: str, problem: str, capfd: pytest.CaptureFixture[str]
) -> None:
    assert decode_tile(damaged(kind)) is None  # before: "libpng error: IDAT: incorrect data check" etc.
    assert (png_problem(damaged(kind), (256, 256)) or "").startswith(problem)
    assert capfd.readouterr().err == ""


def test_a_whole_tile_passes_the_check_and_decodes_as_before() -> None:
    data = REAL_TILE.read_bytes()
    assert png_problem(data, (256, 256)) is None
    assert png_problem(data, (512, 512)) == "256x256 px, not 512x512"
    expected = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR)
    np.testing.assert_array_equal(decode_tile(data), expected)


@pytest.mark.parametrize("fault", ["corrupt", "truncate"])
def test_corrupt_and_cut_bodies_are_retried_without_a_word_on_stderr(
    tmp_path: Path, fault: str, capfd: pytest.CaptureFixture[str]
) -> None:
    with FlakyTileServer() as server, TileClient(settings_for(server.url_template), tmp_path) as client:
        server.script[PATH] = [fault, fault]
        image = client.tile(TILE)
        assert server.requests[PATH] == 3
    np.testing.assert_array_equal(image, expected_tile())
    assert capfd.readouterr().err == ""  # before: "[ERROR:0@...] ... IHDR chunk shall be first" per attempt


def test_a_body_that_stays_corrupt_fails_naming_what_is_wrong(tmp_path: Path) -> None:
    with FlakyTileServer() as server, TileClient(settings_for(server.url_template), tmp_path) as client:
        server.script[PATH] = ["corrupt"] * 10
        with pytest.raises(TileFetchError, match=r"is not a 256x256 PNG: chunk .* at byte 8 fails its CRC"):
            client.tile(TILE)


def test_a_damaged_cached_tile_is_drawn_again_not_served(quick_server: EmbeddedTileServer) -> None:
    tile = mercantile.Tile(KOTKA_TILE.x, KOTKA_TILE.y + 1, KOTKA_TILE.z)
    first = requests.get(tile_url(quick_server, tile), timeout=30).content
    path = quick_server.renderer.tile_path(tile.z, tile.x, tile.y)
    data = path.read_bytes()
    path.write_bytes(data[:100] + bytes([data[100] ^ 0xFF]) + data[101:])
    rendered = quick_server.renderer.metatiles_rendered
    again = requests.get(tile_url(quick_server, tile), timeout=30).content
    assert again == first and quick_server.renderer.metatiles_rendered == rendered + 1
