"""The one retry loop the tile client and the extract download share (``pipeline.tiles.http.retrying``):
what it tries again, how long it waits, and what it gives up with. The servers that exercise it end to end
are in tests/test_tile_client.py, tests/test_faults.py and tests/test_extracts.py."""

from __future__ import annotations

import pytest
import requests

from pipeline.tiles import http


@pytest.fixture
def waits(monkeypatch: pytest.MonkeyPatch) -> list[float]:
    slept: list[float] = []
    monkeypatch.setattr(http.time, "sleep", slept.append)
    return slept


def test_a_retry_after_is_waited_and_otherwise_the_backoff_doubles(waits: list[float]) -> None:
    outcomes = [http.TryAgain("HTTP 429", 7.0), http.TryAgain("bad body"), http.TryAgain("bad body")]

    def attempt(n: int) -> str:
        if n < len(outcomes):
            raise outcomes[n]
        return f"done at {n}"

    assert http.retrying(attempt, retries=5, first_s=1.0, max_s=3.0) == "done at 3"
    assert waits[0] == 7.0
    assert 1.0 <= waits[1] <= 2.0 and 1.5 <= waits[2] <= 3.0  # 2 s then 4 s capped at 3, times 0.5..1


def test_transport_failures_are_retried_and_the_last_reason_is_given(waits: list[float]) -> None:
    def attempt(n: int) -> None:
        raise requests.ConnectionError("refused") if n == 0 else requests.Timeout("slow")

    with pytest.raises(http.GaveUp) as caught:
        http.retrying(attempt, retries=2, first_s=0.01, max_s=1.0)
    assert (caught.value.attempts, len(waits)) == (3, 2)
    assert caught.value.reason == "timed out (Timeout)"


def test_an_answer_that_says_no_is_not_retried(waits: list[float]) -> None:
    calls: list[int] = []

    def attempt(n: int) -> None:
        calls.append(n)
        raise ValueError("HTTP 404")

    with pytest.raises(ValueError, match="404"):
        http.retrying(attempt, retries=5, first_s=0.01, max_s=1.0)
    assert (calls, waits) == ([0], [])
