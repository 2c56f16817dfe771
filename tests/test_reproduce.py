"""``make reproduce`` on the small real Kluuvi dataset with the smoke protocol: six networks trained with the
test split sealed, diagnosed and evaluated, the report's generated part written between its markers, the
weights shipped."""

from __future__ import annotations

import hashlib
import json
import shutil
from pathlib import Path

import pyarrow.parquet as pq
import pytest
import torch

from hmp.__main__ import main as hmp_main
from hmp.data import DataSpec
from hmp.errors import TrainError
from hmp.evaluation.evaluate import evaluate
from hmp.evaluation.metrics import summarise
from hmp.learning.config import load_config
from hmp.learning.runs import dataset_record
from hmp.learning.saved import load_model, policy_source
from hmp.learning.train import train
from hmp.reproduce import (
    ABLATION,
    BEGIN,
    COMPARED,
    END,
    FAITHFUL,
    LEFT_OUT,
    PATH_INFORMED,
    compare,
    networks,
    reproduce,
    shipped,
)
from hmp.sim.config import with_agents_per_spawn
from hmp.sim.rollout import EpisodeResult
from pipeline.base.backends import Backend
from pipeline.base.errors import DatasetError
from pipeline.cli import main as pipeline_main
from pipeline.frozen.dataset import Dataset

SMOKE = Path(__file__).resolve().parent.parent / "configs" / "smoke.toml"


@pytest.fixture(scope="module")
def data(kluuvi_dataset: Dataset) -> DataSpec:
    return DataSpec(kluuvi_dataset.shard_dirs, kluuvi_dataset.splits_path)


@pytest.fixture(scope="module")
def two(two_cities: tuple[Path, list[Path]], tmp_path_factory: pytest.TempPathFactory) -> DataSpec:
    """Kluuvi and Kaartinkaupunki with splits drawn city by city, so each has train, val and test."""
    folder, recipes = two_cities
    out = tmp_path_factory.mktemp("two-splits")
    argv = ["--data-dir", str(folder), "splits", *map(str, recipes), "--stratify", "city", "--test", "0.25",
            "--val", "0.25", "--train", "0.5", "--out", str(out)]  # fmt: skip
    assert pipeline_main(argv) == 0
    return DataSpec(tuple(folder / r.stem / "shards" for r in recipes), out / "splits.parquet")


def ablation_of(tmp_path: Path, extra: str = "") -> Path:
    """An ablation overlay (as configs/ablations/no-checkpoint-reward.toml), with ``extra`` [reward] lines."""
    path = tmp_path / "no-checkpoint-reward.toml"
    path.write_text(f"[reward]\ncheckpoint = 0.0\n{extra}")
    return path


def test_an_ablation_differing_in_more_than_the_checkpoint_reward_is_refused(tmp_path: Path) -> None:
    with pytest.raises(TrainError, match="checkpoint = 0 and nothing else"):
        networks(SMOKE, ablation_of(tmp_path, "time_max_s = 20.0\n"), tmp_path / "runs")
    no_ablation = tmp_path / "same.toml"
    no_ablation.write_text("[reward]\n")
    with pytest.raises(TrainError, match="must set"):
        networks(SMOKE, no_ablation, tmp_path / "runs")
    assert not (tmp_path / "runs").exists()


def test_an_unknown_network_to_train_alone_is_refused_before_any_work(data: DataSpec, tmp_path: Path) -> None:
    args = (data, SMOKE, ablation_of(tmp_path), tmp_path / "runs", tmp_path / "reports", Backend(jobs=1))
    with pytest.raises(TrainError, match="unknown network sarl-x: the networks are sarl, eb-cadrl"):
        reproduce(*args, only=["sarl", "sarl-x"], progress=False)
    assert not (tmp_path / "runs").exists() and not (tmp_path / "reports").exists()


class Stop(Exception):
    """Raised where training would begin, once the data it is handed is kept."""


def trained_on(monkeypatch: pytest.MonkeyPatch, caller: str = "hmp.reproduce.train") -> list[Dataset]:
    """The datasets ``reproduce`` (or the training function named by ``caller``) hands to training, opened,
    each time stopping it with :class:`Stop`."""
    opened: list[Dataset] = []

    def training(spec: DataSpec, *args: object, **kwargs: object) -> None:
        opened.append(spec.open())
        raise Stop

    monkeypatch.setattr(caller, training)
    return opened


def test_training_and_selection_see_the_test_split_sealed(
    data: DataSpec, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """What ``make reproduce`` hands to training (and so to its validation and to the diagnosis) cannot
    list or read a test episode: decisions are made on val, and the test is read once by frozen weights."""
    opened = trained_on(monkeypatch)
    with pytest.raises(Stop):
        reproduce(data, SMOKE, ablation_of(tmp_path), tmp_path / "runs", tmp_path / "reports",
                  Backend(jobs=1), progress=False, only=["hmp-drl"])  # fmt: skip
    (sealed,) = opened
    test_ids = data.open().episode_ids("test")
    assert test_ids and not set(test_ids) & set(sealed.episode_ids())
    with pytest.raises(DatasetError, match="the test split is sealed here"):
        sealed.episode_ids("test")
    with pytest.raises(DatasetError, match="the test split is sealed here"):
        sealed.episode(test_ids[0])
    assert sealed.episode_ids("val") == data.open().episode_ids("val")


def test_hmp_train_sees_the_test_split_sealed(
    data: DataSpec, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """A run trained by hand (an experiment) is held to the same rule as ``make reproduce``'s."""
    opened = trained_on(monkeypatch, "hmp.__main__.run_training")
    with pytest.raises(Stop):
        hmp_main(["train", "--config", str(SMOKE), "--data", *map(str, data.shards), "--splits",
                  str(data.splits), "--out", str(tmp_path / "run")])  # fmt: skip
    (sealed,) = opened
    with pytest.raises(DatasetError, match="the test split is sealed here"):
        sealed.episode_ids("test")
    assert sealed.episode_ids("val") == data.open().episode_ids("val")


def test_a_left_out_city_trains_on_the_splits_without_its_train_and_val_and_no_other_name_is_a_city(
    two: DataSpec, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """HMP-DRL without Kluuvi trains on the same table less Kluuvi's train and val, which it cannot read
    (``reserved``, sealed with test and unseen); a name that is no city of the data is refused before any
    folder is made of it."""
    opened = trained_on(monkeypatch)
    args = (two, SMOKE, ablation_of(tmp_path), tmp_path / "runs", tmp_path / "reports", Backend(jobs=1))
    with pytest.raises(
        TrainError, match=r"cannot leave out \.\./kluuvi: the data.s cities are kaartinkaupunki, kluuvi"
    ):
        reproduce(*args, leave_out=["../kluuvi"], progress=False)
    assert not (tmp_path / "runs").exists() and not (tmp_path / "reports").exists()
    with pytest.raises(Stop):
        reproduce(*args, progress=False, only=[f"{LEFT_OUT}kluuvi"], leave_out=["kluuvi"])
    (sealed,) = opened
    whole = two.open()
    for split in ("train", "val"):
        kept = [e for e in whole.episode_ids(split) if not e.startswith("kluuvi/")]
        assert sealed.episode_ids(split) == kept and len(kept) < len(whole.episode_ids(split))
    reserved = [e for e in whole.episode_ids() if e.startswith("kluuvi/") and whole.split_of[e] != "test"]
    assert reserved and not set(reserved) & set(sealed.episode_ids())
    with pytest.raises(DatasetError, match="the reserved split is sealed here"):
        sealed.episode(reserved[0])
    with pytest.raises(DatasetError, match="the test split is sealed here"):
        sealed.episode_ids("test")


@pytest.mark.slow
def test_reproduce_writes_a_leave_one_city_out_table_on_the_city_s_own_train_and_val(
    two: DataSpec, tmp_path: Path
) -> None:
    """``make reproduce LOCO=kluuvi`` on two cities: HMP-DRL without Kluuvi is trained, shipped with its
    table's hash, and measured on Kluuvi's train and val episodes beside the ORCA robot and the HMP-DRL
    that trained on them, compared with both trial by trial."""
    report, name = tmp_path / "reports", f"{LEFT_OUT}kluuvi"
    tables = reproduce(two, SMOKE, ablation_of(tmp_path), tmp_path / "runs", report, Backend(jobs=2),
                       episodes=2, diagnosis_episodes=2, progress=False, leave_out=["kluuvi"])  # fmt: skip
    assert tables is not None and set(tables["loco-kluuvi", 12]) == {
        "orca",
        "orca-goal",
        "path",
        "hmp-drl",
        name,
    }
    assert name not in tables["test", 12]
    folder = report / "reproduced" / "loco-kluuvi-12-agents-2-episodes"
    whole = two.open()
    for policy in ("orca", "hmp-drl", name):
        ids = pq.read_table(folder / "records" / f"{policy}.parquet")["episode_id"].to_pylist()
        assert ids and all(i.startswith("kluuvi/") and whole.split_of[i] in ("train", "val") for i in ids)
    about = json.loads((report / "models" / f"{name}.json").read_text())
    derived = Dataset(list(two.shards), splits=tmp_path / "runs" / "splits-without-kluuvi" / "splits.parquet")
    assert about["dataset"]["splits_sha256"] == derived.splits_hash != whole.splits_hash
    text = (report / "README.md").read_text()
    assert "### Leave one city out: kluuvi's train and val episodes" in text
    assert f"- {name} against orca: " in text and f"- {name} against hmp-drl: " in text
    assert "](reproduced/loco-kluuvi-12-agents-2-episodes/bars.png)" in text
    # Its failures and HMP-DRL's, each replayed to a cause, kept beside the records; the worst drawn.
    assert "Why each failing trial failed" in text and f"The worst of {name}'s failures" in text
    for policy in ("hmp-drl", name):
        kept = json.loads((folder / "failures" / f"{policy}.json").read_text())
        records = pq.read_table(folder / "records" / f"{policy}.parquet")["outcome"].to_pylist()
        assert len(kept["causes"]) == sum(o != "success" for o in records)
    drawn = json.loads((folder / "worst" / "failures.json").read_text())
    assert len(drawn) == min(5, len(kept["causes"])) and all(
        (folder / "worst" / d["picture"]).exists() for d in drawn
    )


def test_a_comparison_says_whose_ws_is_above_and_calls_a_gap_that_rounds_to_zero_equal() -> None:
    def trials(ends: str) -> list[EpisodeResult]:  # s: success, b: a bicycle hit, t: a timeout
        names = {"s": ("success", None), "b": ("collision", "B"), "t": ("timeout", None)}
        return [EpisodeResult(f"e{i}", *names[e], 10.0, 40) for i, e in enumerate(ends * 50)]

    results = {"a": trials("sssb"), "b": trials("sstt"), "c": trials("tstt")}  # WS 0.25, 0.5 and 0.25
    by_policy = {name: summarise(records) for name, records in results.items()}
    assert "a's WS is 0.250 below b's" in compare(results, by_policy, "a", "b")
    assert "b's WS is 0.250 above c's" in compare(results, by_policy, "b", "c")
    assert "a's WS equals c's to three decimals" in compare(results, by_policy, "a", "c")


def test_reproduce_writes_the_tables_between_the_markers_and_ships_weights_that_evaluate(
    data: DataSpec, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    report, runs = tmp_path / "reports", tmp_path / "runs"
    report.mkdir()
    (report / "README.md").write_text(
        f"# Results\n\nprose above\n\n{BEGIN}\nstale section\n{END}\n\nprose below\n"
    )
    args = (data, SMOKE, ablation_of(tmp_path), runs, report, Backend(jobs=2))
    # One network trained alone (as on another machine): shipped, nothing evaluated; its run then lost.
    assert reproduce(*args, diagnosis_episodes=2, progress=False, only=["sarl"]) is None
    assert sorted(p.name for p in (report / "models").iterdir()) == ["sarl.json", "sarl.pt"]
    assert sorted(p.name for p in runs.iterdir()) == ["smoke-sarl"]
    shutil.rmtree(runs / "smoke-sarl")
    capsys.readouterr()
    assert reproduce(*args, diagnosis_episodes=2, progress=False, only=["sarl"]) is None  # says so, no run
    assert "sarl: shipped in" in capsys.readouterr().out and not (runs / "smoke-sarl").exists()
    tables = reproduce(*args, episodes=2, diagnosis_episodes=2, progress=False)
    assert tables is not None and not (runs / "smoke-sarl").exists()  # the shipped SARL was taken up
    learned = {"sarl", "eb-cadrl", "hmp-drl", "sarl-path", "eb-cadrl-path"}
    assert set(tables) == {("test", 12), ("test", 3)}  # this dataset holds no city out: no unseen table
    assert set(tables["test", 12]) == {"orca", "orca-goal", "path", *learned, ABLATION}
    assert set(tables["test", 3]) == {"orca", "orca-goal", "path", *learned}
    text = (report / "README.md").read_text()
    assert text.startswith("# Results\n\nprose above\n\n") and text.endswith("\n\nprose below\n")
    assert "stale section" not in text and text.count(BEGIN) == 1
    assert "| hmp-drl (paper) |" in text and "0.836" in text and "0.936" in text and "0.615" in text
    sr = tables["test", 12]["hmp-drl"].success.value
    assert f"- hmp-drl against the paper: SR {sr:.3f} ({sr - 0.836:+.3f})" in text
    assert "- orca against the paper" not in text
    for first, second in COMPARED:  # the paper's WS order, pair by pair, and the ablation
        line = next(x for x in text.splitlines() if x.startswith(f"- {first} against {second}: "))
        assert "the 95 % SR intervals are " in line and f"{first}'s WS " in line and "noise" in line
    assert text.count("- hmp-drl against orca: ") == 2  # every table: HMP-DRL against its teacher
    assert text.count(f"- hmp-drl against {ABLATION}: ") == 1  # the ablation runs at 12 agents only
    assert "Per city (SR / CR / timeout):" in text and "| kluuvi | 2 |" in text
    for name in (*learned, ABLATION):
        assert f"![{name} training curves](reproduced/{name}-curves.png)" in text
        assert (report / "reproduced" / f"{name}-curves.png").exists()
        weights = report / "models" / f"{name}.pt"
        about = json.loads((report / "models" / f"{name}.json").read_text())
        assert about["sha256"] == hashlib.sha256(weights.read_bytes()).hexdigest()
        assert about["config"]["train"]["variant"] == (
            "hmp-drl" if name == ABLATION else name.removesuffix("-path")
        )
        assert about["config"]["train"]["teacher"] == ("goal" if name in ("sarl", "eb-cadrl") else "path")
    assert (
        json.loads((report / "models" / f"{ABLATION}.json").read_text())["config"]["reward"]["checkpoint"]
        == 0
    )
    for agents in (12, 3):
        # A sample of the test split has its own folder: the whole split's committed records stay apart.
        assert (report / "reproduced" / f"test-{agents}-agents-2-episodes" / "table.md").exists()
        assert f"](reproduced/test-{agents}-agents-2-episodes/bars.png)" in text
    # The shipped weights give the table's numbers without the runs.
    twelve = with_agents_per_spawn(load_config(SMOKE), 12)
    shipped_hmp = policy_source(f"hmp-drl={report / 'models' / 'hmp-drl.pt'}")
    again = evaluate(data, [shipped_hmp], tmp_path / "again", twelve, episodes=2, progress=False)
    assert summarise(again["hmp-drl"]).row() == tables["test", 12]["hmp-drl"].row()
    # Shipped weights that are not what their JSON ships are refused in one line: a file changed after
    # shipping, and SARL's weights copied in as HMP-DRL's with the JSON's sha256 made to match them.
    models, dataset = report / "models", dataset_record(data.open())
    hmp_drl = {n.name: n for n in networks(SMOKE, ablation_of(tmp_path), runs)}["hmp-drl"]
    kept = {f: f.read_bytes() for f in (models / "hmp-drl.pt", models / "hmp-drl.json")}
    (models / "hmp-drl.pt").write_bytes((models / "sarl.pt").read_bytes())
    with pytest.raises(
        TrainError, match=r"hmp-drl\.pt \(sha256 \w+…\) is not the file .*hmp-drl\.json ships"
    ):
        shipped(hmp_drl, models, dataset)
    about = json.loads(kept[models / "hmp-drl.json"])
    about["sha256"] = hashlib.sha256((models / "sarl.pt").read_bytes()).hexdigest()
    (models / "hmp-drl.json").write_text(json.dumps(about))
    with pytest.raises(TrainError, match=r"holds a sarl network whose variant and config differ from what "
                       r".*hmp-drl\.json ships \(a hmp-drl network\)"):  # fmt: skip
        shipped(hmp_drl, models, dataset)
    for file, content in kept.items():
        file.write_bytes(content)
    # The evaluations are kept in the report, one packed file of records per policy (what is committed).
    records = sorted((report / "reproduced").glob("test-*/records/*"))
    assert len(records) == 9 + 8 and all(f.is_file() and f.suffix == ".parquet" for f in records)
    written = {f: f.stat().st_mtime_ns for f in records}
    # On a fresh clone (no runs), the shipped weights and records rewrite the same report without training.
    shutil.rmtree(runs)
    again = reproduce(*args, episodes=2, diagnosis_episodes=2, progress=False)
    assert {f: f.stat().st_mtime_ns for f in records} == written
    assert again is not None and again["test", 12]["hmp-drl"].row() == tables["test", 12]["hmp-drl"].row()
    assert (report / "README.md").read_text() == text
    assert not runs.exists()  # nothing trained, and the committed records needed no evaluation
    # A shipped network of another config than the protocol's is trained again, saying why.
    longer = tmp_path / "smoke-longer.toml"
    longer.write_text(f'base = "{SMOKE}"\n\n[train]\nrl_episodes = 12\n')
    longer_without = tmp_path / "smoke-longer-no-checkpoint-reward.toml"
    longer_without.write_text(f'base = "{longer}"\n\n[reward]\ncheckpoint = 0.0\n')
    capsys.readouterr()
    reproduce(data, longer, longer_without, runs, report, Backend(jobs=2), diagnosis_episodes=2,
              progress=False, only=["eb-cadrl"])  # fmt: skip
    assert "was shipped for another config than this protocol's; training again" in capsys.readouterr().out
    assert (runs / "smoke-longer-eb-cadrl" / "final.pt").exists()
    # A protocol that changes only the checkpoint view keeps the shipped networks that read no checkpoints:
    # SARL trained with it has the shipped weights; HMP-DRL, which reads them, is not kept.
    visible = tmp_path / "smoke-visible.toml"
    visible.write_text(f'base = "{SMOKE}"\n\n[checkpoints]\naim = "visible"\n')
    without = tmp_path / "smoke-visible-no-checkpoint-reward.toml"
    without.write_text(f'base = "{visible}"\n\n[reward]\ncheckpoint = 0.0\n')
    nets = {n.name: n for n in networks(visible, without, runs)}
    dataset = dataset_record(data.open())
    assert shipped(nets["sarl"], report / "models", dataset) is not None
    assert shipped(nets["sarl-path"], report / "models", dataset) is not None
    assert shipped(nets["hmp-drl"], report / "models", dataset) is None
    # One that changes the reward trains every network of the protocol's reward again: it is what they learn
    # from, though an evaluation's records do not depend on it (each network scores with its own). The
    # faithful baselines keep their own reward, so they stay shipped.
    walls = tmp_path / "smoke-walls.toml"
    walls.write_text(
        f'base = "{SMOKE}"\n\n[reward]\ndiscomfort_obstacle_m = 0.2\ndiscomfort_factor_obstacle = 1.0\n'
    )
    walls_without = tmp_path / "smoke-walls-no-checkpoint-reward.toml"
    walls_without.write_text(f'base = "{walls}"\n\n[reward]\ncheckpoint = 0.0\n')
    again_needed = {
        n.name: shipped(n, report / "models", dataset) is None for n in networks(walls, walls_without, runs)
    }
    # (EB-CADRL's shipped weights are the longer protocol's above, so it trains again here too.)
    assert again_needed == {"sarl": False, "eb-cadrl": True, "hmp-drl": True, ABLATION: True,
                            "sarl-path": True, "eb-cadrl-path": True}  # fmt: skip
    train(data, nets["sarl"].config, tmp_path / "sarl-visible", Backend(jobs=2), progress=False)
    retrained = load_model(tmp_path / "sarl-visible" / "best.pt").net.state_dict()
    for name, weights in load_model(report / "models" / "sarl.pt").net.state_dict().items():
        assert torch.equal(weights, retrained[name]), name


@pytest.mark.slow
def test_the_paper_s_protocol_runs_end_to_end_with_fewer_episodes(data: DataSpec, tmp_path: Path) -> None:
    """``make reproduce PROTOCOL=configs/paper.toml``, the faithful baselines included, with the paper's
    training as written (its 100 SGD steps of 100 per episode, stored TD targets) but a few episodes and a
    short time limit: every network trains, ships and is evaluated."""
    paper = tmp_path / "paper-smoke.toml"
    paper.write_text(
        'base = "paper"\n\n[reward]\ntime_max_s = 30.0\n\n[train]\nworkers = 2\nil_episodes = 4\n'
        "il_epochs = 2\nrl_episodes = 8\nepisodes_per_round = 4\ntrain_batches = 400\n"
        "replay_capacity = 5000\n"
        "epsilon_decay_episodes = 8\nvalidation_interval = 4\nvalidation_episodes = 2\n"
        "checkpoint_interval = 4\n"
    )
    without = tmp_path / "paper-smoke-no-checkpoint-reward.toml"
    without.write_text(f'base = "{paper}"\n\n[reward]\ncheckpoint = 0.0\n')
    report = tmp_path / "reports"
    tables = reproduce(data, paper, without, tmp_path / "runs", report, Backend(jobs=2), episodes=2,
                       diagnosis_episodes=2, progress=False)  # fmt: skip
    assert tables is not None and set(tables["test", 12]) >= {*FAITHFUL, *PATH_INFORMED, "hmp-drl", ABLATION}
    for name in (*FAITHFUL, *PATH_INFORMED, "hmp-drl", ABLATION):
        config = json.loads((report / "models" / f"{name}.json").read_text())["config"]["train"]
        assert config["rl_targets"] == "stored" and config["train_batches"] == 400


def test_weights_shipped_before_a_setting_existed_are_still_the_ones_shipped(tmp_path: Path) -> None:
    """A network saved and shipped before a setting was added holds a config without it, in the file and
    in its JSON alike: both are read with the setting at its default, so the identity check passes (it
    refused the shipped HMP-DRL once ``rl_targets`` came), while a changed value is still refused."""
    from hmp.learning.model import ValueNetwork, preset
    from hmp.learning.saved import save_model
    from hmp.reproduce import check_identity

    config = load_config(SMOKE)
    weights = tmp_path / "hmp-drl.pt"
    save_model(weights, ValueNetwork(preset("hmp-drl")), config)
    saved = torch.load(weights, weights_only=True)
    del saved["config"]["train"]["rl_targets"]  # as written before the setting existed
    torch.save(saved, weights)
    about = {"sha256": hashlib.sha256(weights.read_bytes()).hexdigest(), "config": saved["config"]}
    check_identity(weights, tmp_path / "hmp-drl.json", about)  # no refusal
    changed = json.loads(json.dumps(saved["config"]))
    changed["train"]["rl_lr"] = 0.5
    with pytest.raises(TrainError, match="whose config differ"):
        check_identity(weights, tmp_path / "hmp-drl.json", {**about, "config": changed})
