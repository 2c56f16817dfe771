"""Failures put down to causes: every cause on hand-made replays, the worst chosen as documented, and the
shipped HMP-DRL's failures on the small real Kluuvi dataset replayed to their records, kept, and drawn."""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path
from types import SimpleNamespace

import cv2
import numpy as np
import pytest

from hmp.__main__ import main
from hmp.data import DataSpec
from hmp.errors import EvaluationError
from hmp.evaluation.evaluate import evaluate
from hmp.learning import failures as module
from hmp.learning.config import load_config
from hmp.learning.failures import CAUSES, Failure, Replayed, cause_of, cause_table, draw, failures, worst
from hmp.learning.saved import policy_source
from hmp.sim.config import with_agents_per_spawn
from hmp.sim.controllers import Baseline
from hmp.sim.rollout import EpisodeResult
from pipeline.base.backends import Backend
from pipeline.frozen.dataset import Dataset

SHIPPED = Path(__file__).resolve().parents[1] / "reports" / "models" / "hmp-drl.pt"


def replayed(outcome: str, cause: str | None = None, hidden: bool = False, hit: str | None = None,
             hidden_at_end: bool = False) -> Replayed:  # fmt: skip
    return Replayed(outcome, cause, 40 if cause else 0, hidden, hit, hidden_at_end, None)


@pytest.mark.parametrize(
    ("replay", "cause"),
    [
        (replayed("collision", hit="O", hidden_at_end=True), "hit a building the path turns behind"),
        (replayed("collision", hit="O"), "hit a building"),
        (replayed("collision", hit="A", hidden_at_end=True), "hit an adult"),
        (replayed("collision", hit="B"), "hit a bicycle"),
        (replayed("collision", hit="C"), "hit a child"),
        (replayed("timeout", "wall", hidden=True), "stalled at a building the path turns behind"),
        (replayed("timeout", "wall"), "stalled at a wall"),
        (replayed("timeout", "checkpoint edge", hidden=True), "stalled at a checkpoint's edge"),
        (replayed("timeout", "open"), "stalled in the open"),
        (replayed("timeout"), "out of time, no stall"),
    ],
)
def test_each_failure_is_put_down_to_one_cause(replay: Replayed, cause: str) -> None:
    assert cause_of(replay) == cause and cause in CAUSES


def test_the_worst_are_the_teacher_s_successes_first_then_the_costliest_one_of_each_cause_first() -> None:
    def failure(episode: str, outcome: str, hit: str | None, cause: str, stall: int = 0) -> Failure:
        return Failure((episode, 0), EpisodeResult(episode, outcome, hit, 10.0, 40), cause, stall)

    found = [
        failure("e0", "collision", "C", "hit a child"),  # the costliest, but the teacher fails here too
        failure("e1", "timeout", None, "stalled at a wall", 30),
        failure("e2", "timeout", None, "stalled at a wall", 90),
        failure("e3", "collision", "O", "hit a building"),
        failure("e4", "collision", "B", "hit a bicycle"),
        failure("e5", "collision", "B", "hit a bicycle"),
    ]
    teacher = [EpisodeResult(f"e{i}", "collision" if i == 0 else "success", None, 10.0, 40) for i in range(6)]
    chosen = [f.trial[0] for f in worst(found, teacher, n=4)]
    assert chosen == ["e4", "e3", "e2", "e0"]  # bicycle (cost 3), building (1.5), the longer stall, then e0
    assert [f.trial[0] for f in worst(found, teacher, n=5)] == ["e4", "e5", "e3", "e2", "e0"]
    table = cause_table({"net": found}, {"net": 12})
    assert "| stalled at a wall | 2 (0.167) |" in table and table[-1] == "| failures | 6 of 12 |"


class Scored:
    """A policy of fixed scores and look-ahead collisions: what :class:`~hmp.learning.failures.Remembering`
    reads of a network."""

    def __init__(self, scores: list[float], collision: list[bool]) -> None:
        self.last = np.array(scores), SimpleNamespace(collision=np.array(collision))

    def scored(self, env: object) -> tuple[np.ndarray, SimpleNamespace]:
        return self.last


@pytest.mark.parametrize(
    ("scores", "collision", "look"),
    [
        ([0.5, 0.9, 0.2], [False, True, False], (1, True, 0.4)),  # the network's choice: 0.9 − 0.5
        ([0.5, 0.9, 0.2], [True, False, True], (2, False, 0.0)),  # unforeseen: the chosen step was clear
        ([-1.0, -0.8, -1.0], [True, True, True], (3, True, None)),  # cornered: no step is clear
    ],
)
def test_a_hit_s_look_says_whether_the_network_chose_it_over_a_clear_step(
    scores: list[float], collision: list[bool], look: tuple[int, bool, float | None]
) -> None:
    acting = module.Remembering(Scored(scores, collision))
    assert acting.act(None) == int(np.argmax(scores))
    found = acting.hit_look()
    assert (found.colliding, found.foreseen) == look[:2]
    assert np.isnan(found.margin) if look[2] is None else found.margin == pytest.approx(look[2])


def test_a_state_a_watch_scored_is_not_scored_again_for_the_choice() -> None:
    policy = Scored([0.1, 0.7, 0.3], [False, False, False])
    calls = 0

    def counted(env: object) -> tuple[np.ndarray, SimpleNamespace]:
        nonlocal calls
        calls += 1
        return policy.last

    policy.scored = counted  # type: ignore[method-assign]
    acting = module.Remembering(policy)
    acting.scored(None)  # the stall watch's look where a stall began
    assert acting.act(None) == 1 and calls == 1
    assert acting.act(None) == 1 and calls == 2  # the next state is scored afresh


@pytest.fixture(scope="module")
def data(kluuvi_dataset: Dataset) -> DataSpec:
    return DataSpec(kluuvi_dataset.shard_dirs, kluuvi_dataset.splits_path)


def test_the_shipped_network_s_failures_replay_to_their_records_are_kept_and_the_worst_drawn(
    data: DataSpec, tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    config = with_agents_per_spawn(load_config("protocol"), 12)
    policies = [Baseline("orca"), policy_source(f"hmp-drl={SHIPPED}")]
    results = evaluate(data, policies, tmp_path / "eval", config, split=None, crowds=2, progress=False,
                       backend=Backend(jobs=2))  # fmt: skip
    ours, kept = results["hmp-drl"], tmp_path / "eval" / "failures" / "hmp-drl.json"  # where the CLI keeps it
    found = failures(data, config, SHIPPED, ours, 0, Backend(jobs=2), kept)
    assert len(found) == sum(r.outcome != "success" for r in ours) > 0  # a case that can tell
    for f in found:
        assert f.cause.startswith("hit") == (f.result.outcome == "collision")
    hits = [f.trial for f in found if f.result.outcome == "collision"]
    for look, trial in zip(module.replay(data, config, SHIPPED, hits, 0), hits, strict=True):
        assert look.hit_look is not None and 0 <= look.hit_look.colliding <= 81, trial
        assert look.hit_look.foreseen or look.hit != "O", trial  # a building never moves: always foreseen
    monkeypatch.setattr(module, "replayed", lambda *a, **k: pytest.fail("replayed again"))
    assert failures(data, config, SHIPPED, ours, 0, Backend(jobs=2), kept) == found  # read back
    chosen = worst(found, results["orca"], n=2)
    pictures = draw(data, config, SHIPPED, chosen, 0, tmp_path / "worst")
    assert len(pictures) == len(chosen) and all(cv2.imread(str(p)).shape[2] == 3 for p in pictures)
    index = json.loads((tmp_path / "worst" / "failures.json").read_text())
    assert [(e["episode"], e["crowd"], e["cause"]) for e in index] == [(*f.trial, f.cause) for f in chosen]
    monkeypatch.setattr(module, "render_still", lambda *a, **k: pytest.fail("drawn again"))
    assert draw(data, config, SHIPPED, chosen, 0, tmp_path / "worst") == pictures
    # The command line: the causes read back, the worst drawn beside the records; refusals in one line.
    monkeypatch.undo()
    argv = ["failures", "--evaluation", str(tmp_path / "eval"), "--data", *map(str, data.shards),
            "--splits", str(data.splits), "--draw", "1", "--jobs", "2"]  # fmt: skip
    assert main(argv) == 0
    out = capsys.readouterr().out
    assert f"hmp-drl: {len(found)} of {len(ours)} trials failed in {tmp_path / 'eval'}" in out
    assert f"| failures | {len(found)} of {len(ours)} |" in out
    (picture,) = (tmp_path / "eval" / "worst-hmp-drl").glob("*.jpg")
    assert f"{picture}: {chosen[0].cause}" in out  # the same first choice as above
    assert main([*argv, "--policy", "orca"]) == 2
    assert "only a trained network's failures are replayed" in capsys.readouterr().err
    other = tmp_path / "other.pt"
    other.write_bytes(SHIPPED.with_name("sarl.pt").read_bytes())
    assert main([*argv, "--policy", f"hmp-drl={other}"]) == 2
    assert "holds no records of hmp-drl made by" in capsys.readouterr().err
    assert main([*argv[:1], "--evaluation", str(tmp_path), *argv[3:]]) == 2
    assert "no evaluation.json, so no evaluation folder" in capsys.readouterr().err
    # A record the replay does not end as: another evaluation's (other crowd, config or seed).
    first = found[0].result
    other = "timeout" if first.outcome == "collision" else "collision"
    upto = next(i for i, r in enumerate(ours) if r is first) + 1  # the trials up to it: a short replay
    changed = [dataclasses.replace(r, outcome=other) if r is first else r for r in ours[:upto]]
    with pytest.raises(EvaluationError, match=r"replayed to .* recorded .*: the evaluation was run with"):
        failures(data, config, SHIPPED, changed, 0, Backend(jobs=2), tmp_path / "other.json")
