"""The carto stack's wait for its first tile, against a local server that is slow to serve it, and the log
tails its errors carry (the real stack: tests/test_carto_stack.py)."""

from __future__ import annotations

import socket
from pathlib import Path

import pytest

from pipeline.tileserver.carto import stack
from tests.flaky_server import FlakyTileServer

Z0 = "/0/0/0.png"


@pytest.fixture(autouse=True)
def quick_retries(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(stack, "RETRY_S", 0.01)


def test_the_first_tile_is_asked_for_again_until_it_comes(server: FlakyTileServer) -> None:
    server.script[Z0] = ["404", "503", "html"]  # renderd still loading, busy, a page instead of a tile
    assert stack.first_tile(server.url_template, timeout_s=30) is None
    assert server.requests[Z0] == 4


def test_a_tile_that_never_comes_is_reported_with_the_last_answer(server: FlakyTileServer) -> None:
    server.script[Z0] = ["404"] * 10_000
    assert stack.first_tile(server.url_template, timeout_s=3) == "HTTP 404 with 0 bytes"
    assert server.requests[Z0] > 1


def test_a_server_that_is_not_there_is_reported_as_such() -> None:
    with socket.socket() as s:  # a port nothing listens on once it is closed
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    last = stack.first_tile(f"http://127.0.0.1:{port}/{{z}}/{{x}}/{{y}}.png", timeout_s=0.1)
    assert last is not None and last.startswith("ConnectionError")


def test_a_log_tail_is_the_last_lines_or_says_why_there_are_none(tmp_path: Path) -> None:
    log = tmp_path / "renderd.log"
    assert stack.log_tail(log) == f"({log} does not exist)"
    log.write_text("")
    assert stack.log_tail(log) == f"({log} is empty)"
    log.write_text("".join(f"line {i}\n" for i in range(40)))
    assert stack.log_tail(log, lines=3) == "line 37\nline 38\nline 39"
