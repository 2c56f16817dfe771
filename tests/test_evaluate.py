"""Evaluation on a small real Helsinki dataset: same crowds for every policy, resumable, settings kept."""

from __future__ import annotations

import dataclasses
import inspect
import json
from pathlib import Path

import numpy as np
import pyarrow.compute as pc
import pyarrow.parquet as pq
import pytest

from hmp.__main__ import main
from hmp.data import DataSpec
from hmp.errors import EvaluationError
from hmp.evaluation.evaluate import (
    chunk_file,
    chunks_of,
    done_chunks,
    evaluate,
    packed_file,
    run_chunk,
    select_episodes,
)
from hmp.evaluation.metrics import summarise
from hmp.learning.saved import policy_source
from hmp.sim.config import SimConfig, with_agents_per_spawn
from hmp.sim.controllers import Baseline
from hmp.sim.crowd import Crowd
from pipeline.base.backends import Backend
from pipeline.frozen.dataset import Dataset

THREE = with_agents_per_spawn(SimConfig(), 3)
"""The paper's second scenario (1 + 1 + 1 per spawn): quick episodes."""


@pytest.fixture(scope="module")
def data(kluuvi_dataset: Dataset) -> DataSpec:
    return DataSpec(kluuvi_dataset.shard_dirs, kluuvi_dataset.splits_path)


def test_every_policy_meets_the_same_crowd(data: DataSpec, monkeypatch) -> None:
    """The first spawn (t = 0, before any action) is the same for every policy under the evaluation's
    seeds, and differs between seeds; later spawns are placed ahead of wherever each robot is."""
    spawned: list[tuple[str, int, list]] = []
    original = Crowd.spawn

    def recording(self, robot_position, goal):
        before = len(self.ids)
        original(self, robot_position, goal)
        if self.steps == 0:
            spawned.append((policy, seed, self.positions[before:].round(9).tolist()))

    monkeypatch.setattr(Crowd, "spawn", recording)
    ids = data.open().episode_ids()[:2]
    for policy, seed in (("orca", 5), ("path", 5), ("path", 6)):
        run_chunk(data, THREE, Baseline(policy), ids, seed)
    by_run = {(p, s): [c for q, t, c in spawned if (q, t) == (p, s)] for p, s, _ in spawned}
    assert by_run[("orca", 5)] == by_run[("path", 5)] != by_run[("path", 6)]
    assert all(len(crowd) > 0 for crowd in by_run[("orca", 5)])


def test_a_killed_evaluation_resumes_to_the_same_table(data: DataSpec, tmp_path: Path) -> None:
    policies = [Baseline("path"), Baseline("orca")]
    whole = evaluate(data, policies, tmp_path / "whole", THREE, split=None, episodes=4, progress=False)
    assert sorted(p.name for p in (tmp_path / "whole" / "records").iterdir()) == [
        "orca.parquet",
        "path.parquet",
    ]  # one packed file per policy, the chunk files gathered into it
    partial_out = tmp_path / "partial"
    evaluate(data, policies, partial_out, THREE, split=None, episodes=4, progress=False)
    ids = select_episodes(data.open(), None, 4, 0)
    chunks = chunks_of(data.open(), ids)
    assert len(chunks) > 1
    lost, doubled = (chunk_file(partial_out, "orca", c) for c in chunks[:2])
    packed = pq.read_table(packed_file(partial_out, "orca"))
    pq.write_table(packed.filter(pc.not_equal(packed["chunk"], lost.stem)), packed_file(partial_out, "orca"))
    assert lost.stem not in done_chunks(partial_out, "orca")  # as if killed before this chunk was written
    doubled.parent.mkdir(parents=True)  # and as if killed after packing, before removing a chunk file
    pq.write_table(packed.filter(pc.equal(packed["chunk"], doubled.stem)).drop_columns("chunk"), doubled)
    resumed = evaluate(data, policies, partial_out, THREE, split=None, episodes=4, progress=False)
    assert lost.stem in done_chunks(partial_out, "orca") and not doubled.exists()
    for name in ("path", "orca"):
        assert resumed[name] == whole[name] and len(whole[name]) == 4
        assert summarise(resumed[name]).row() == summarise(whole[name]).row()


def test_an_output_folder_of_other_settings_is_refused(data: DataSpec, tmp_path: Path) -> None:
    evaluate(data, [Baseline("path")], tmp_path, THREE, split=None, episodes=2, progress=False)
    with pytest.raises(EvaluationError, match="seed"):
        evaluate(data, [Baseline("path")], tmp_path, THREE, split=None, episodes=2, seed=1, progress=False)


def test_an_output_folder_of_an_older_version_is_still_its_settings(data: DataSpec, tmp_path: Path) -> None:
    """Records written before a setting existed, with the training part the config used to carry, are
    taken up again; another simulation setting is still refused."""
    evaluate(data, [Baseline("path")], tmp_path, THREE, split=None, episodes=2, progress=False)
    recorded = json.loads((tmp_path / "evaluation.json").read_text())
    recorded["config"]["train"] = {"seed": 0}  # as the versions that recorded the default training part
    del recorded["config"]["robot"]["speed_samples"]  # as if the setting were new
    (tmp_path / "evaluation.json").write_text(json.dumps(recorded))
    again = evaluate(data, [Baseline("path")], tmp_path, THREE, split=None, episodes=2, progress=False)
    assert len(again["path"]) == 2
    slower = dataclasses.replace(THREE, robot=dataclasses.replace(THREE.robot, v_pref_m_s=2.0))
    with pytest.raises(EvaluationError, match="config"):
        evaluate(data, [Baseline("path")], tmp_path, slower, split=None, episodes=2, progress=False)


def test_bad_policy_names_are_refused() -> None:
    """A name that is no baseline and no shipped network (``sarl`` is one: tests/test_saved.py)."""
    with pytest.raises(EvaluationError, match="orca"):
        policy_source("dqn")
    assert policy_source("sarl=runs/x/best.pt").checkpoint == Path("runs/x/best.pt")


def test_records_carry_consistent_distances(data: DataSpec) -> None:
    """A collision's type has a negative smallest gap, danger samples lie in [0, 0.30 m), and a robot that
    reached its goal drove at least the straight distance."""
    dataset = data.open()
    ids = dataset.episode_ids()[:4]
    results = run_chunk(data, SimConfig(), Baseline("path"), ids, seed=0)
    assert any(r.outcome == "collision" for r in results)  # the paper's crowd runs into a blind follower
    for result in results:
        if result.outcome == "collision":
            assert result.min_gap_m[result.hit] < 0
        assert all(0.0 <= g < 0.30 for samples in result.danger_m.values() for g in samples)
        episode = dataset.episode(result.episode_id)
        straight = float(np.hypot(*(episode.path[-1] - episode.path[0]))) * episode.map.resolution_m
        if result.outcome == "success":
            assert result.path_length_m >= straight - 0.3


def test_more_crowds_add_trials_and_keep_the_first_crowds_records(
    data: DataSpec, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    import hmp.evaluation.evaluate as evaluation

    ran: list[int] = []

    def counting(*args, **kwargs):
        ran.append(inspect.signature(run_chunk).bind(*args, **kwargs).arguments["crowd"])
        return run_chunk(*args, **kwargs)

    monkeypatch.setattr(evaluation, "run_chunk", counting)

    def run(crowds: int) -> list:
        kept = {"split": None, "episodes": 2, "progress": False, "backend": Backend(jobs=1)}
        return evaluate(data, [Baseline("path")], tmp_path, THREE, crowds=crowds, **kept)["path"]

    one = run(1)
    assert ran and set(ran) == {0}
    ran.clear()
    three = run(3)
    assert ran and set(ran) == {1, 2}  # crowd 0 was not run again
    assert [r.episode_id for r in three] == sorted(r.episode_id for r in one for _ in range(3))
    assert three[::3] == one  # each episode's crowd 0 comes first and is the single-crowd trial
    trials = [(r.outcome, r.steps, r.path_length_m) for r in three]
    assert len(set(trials)) > 2, "other crowds gave the same episodes"
    assert run(1) == one  # a single-crowd reading of the folder ignores the extra crowds
    with pytest.raises(EvaluationError, match="at least one crowd"):
        run(0)


def test_the_command_line_compares_one_policy_with_the_others_trial_by_trial(
    data: DataSpec, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    from hmp.__main__ import main
    from hmp.evaluation.evaluate import load_results
    from hmp.evaluation.metrics import paired, score_gap

    common = ["evaluate", "--data", *map(str, data.shards), "--splits", str(data.splits), "--split", "test",
              "--policies", "orca", "path", "--episodes", "4", "--agents", "3", "--jobs", "1"]  # fmt: skip
    assert main([*common, "--compare", "hmp-drl", "--out", str(tmp_path / "refused")]) == 2
    assert "--compare hmp-drl: not one of the policies (orca, path)" in capsys.readouterr().err
    assert not (tmp_path / "refused").exists()
    assert main([*common, "--compare", "orca", "--out", str(tmp_path / "out")]) == 0
    printed = capsys.readouterr().out
    results = load_results(tmp_path / "out", ["orca", "path"])
    split = paired(results["orca"], results["path"], "success")
    assert split.trials == len(results["orca"]) > 0
    expected = f"success: {split.only_first} trials with orca alone, {split.only_second} with path alone, "
    assert f"{expected}of {split.trials} (McNemar p = " in printed
    assert "collision: " in printed and "timeout: " in printed
    gap = score_gap(results["orca"], results["path"])
    assert f"WS: orca − path = {gap.difference:+.3f} (95 % {gap.interval[0]:+.3f} to " in printed
    # Per city under the pooled table: Kluuvi's trials, each policy's SR / CR / timeout
    orca = summarise(results["orca"]).row()
    row = (
        f"| kluuvi | {len(results['orca'])} | {orca['SR']:.3f} / {orca['CR']:.3f} / {orca['timeout']:.3f} | "
    )
    assert row in printed and row in (tmp_path / "out" / "table.md").read_text()


def test_records_of_a_name_made_by_other_weights_are_refused_or_made_again(
    data: DataSpec, tmp_path: Path
) -> None:
    """A policy name is not what made its records: weights saved again under the same name and path make
    the folder stale for that name (and only that name)."""
    import torch

    from hmp.learning.config import HmpConfig, TrainConfig
    from hmp.learning.model import network_from
    from hmp.learning.saved import save_model

    weights, out = tmp_path / "net.pt", tmp_path / "eval"
    kept = {"split": None, "episodes": 2, "progress": False}
    policies = [Baseline("path"), policy_source(f"sarl={weights}")]
    torch.manual_seed(1)
    save_model(weights, network_from("sarl").eval(), HmpConfig(train=TrainConfig(variant="sarl")))
    first = evaluate(data, policies, out, THREE, **kept)
    path_records = {packed_file(out, "path"): packed_file(out, "path").stat().st_mtime_ns}
    torch.manual_seed(2)
    save_model(weights, network_from("sarl").eval(), HmpConfig(train=TrainConfig(variant="sarl")))
    with pytest.raises(EvaluationError, match="sarl made by other weights"):
        evaluate(data, policies, out, THREE, **kept)
    again = evaluate(data, policies, out, THREE, replace_stale=True, **kept)
    assert {f: f.stat().st_mtime_ns for f in path_records} == path_records  # the baseline's were kept
    assert again["path"] == first["path"] and len(again["sarl"]) == 2
    assert evaluate(data, policies, out, THREE, **kept) == again  # now they are the weights' records
    # Records deleted by hand make room for other weights without ``replace_stale``.
    torch.manual_seed(3)
    save_model(weights, network_from("sarl").eval(), HmpConfig(train=TrainConfig(variant="sarl")))
    packed_file(out, "sarl").unlink()
    third = evaluate(data, policies, out, THREE, **kept)
    assert third["path"] == first["path"] and len(third["sarl"]) == 2


def test_the_help_names_the_baselines_and_a_split_without_a_splits_table_is_refused_first(
    data: DataSpec, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    from hmp.__main__ import main

    with pytest.raises(SystemExit):
        main(["evaluate", "--help"])
    text = " ".join(capsys.readouterr().out.split())
    assert "orca (the ORCA robot, the imitation teacher), path (the blind path follower)" in text
    out = tmp_path / "eval"
    assert main(["evaluate", "--data", *map(str, data.shards), "--split", "test", "--out", str(out)]) != 0
    assert "--split test needs --splits" in capsys.readouterr().err
    assert not out.exists()


def test_a_table_gives_its_units_and_says_which_episodes_it_holds(
    kluuvi_dataset: Dataset, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """Without --splits every episode is evaluated, train ones too, and the title says so; Time is in
    seconds, DD in metres."""
    shards = [str(d) for d in kluuvi_dataset.shard_dirs]
    out_dir = str(tmp_path / "out")
    code = main(["evaluate", "--data", *shards, "--policies", "path", "--episodes", "1", "--config", "smoke",
                 "--out", out_dir, "--jobs", "1"])  # fmt: skip
    out = capsys.readouterr().out
    assert code == 0 and out.startswith("every episode of the shards (no --splits: train too), 1 episodes")
    table = (tmp_path / "out" / "table.md").read_text()
    assert "| Time (s) |" in table and "| DD(A) (m) |" in table and "| Time |" not in table
