"""The planner where users run it (issue 42): ``hmp export onnx NAME`` writes the shipped value network, and
the torch-free planner (numpy and onnxruntime) picks the action ``hmp`` picks on 200 look-ahead states
recorded from the shipped networks' own episodes on the small real Kluuvi dataset."""

from __future__ import annotations

import hashlib
import itertools
import json
import subprocess
import sys
import textwrap
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np
import onnx
import pytest
import torch

from hmp.__main__ import main
from hmp.errors import ExportError, ModelError
from hmp.learning.config import load_config
from hmp.learning.export import export_onnx, onnx_model
from hmp.learning.inference import network_value
from hmp.learning.model import network_from
from hmp.learning.policy import ValueFunction, ValuePolicy
from hmp.learning.saved import SHIPPED, load_greedy_policy, load_model, shipped_names
from hmp.learning.threads import on_episode_thread
from hmp.learning.train import tensors
from hmp.onnx_planner import OnnxPlanner
from hmp.sim.env import CrowdNavEnv, Lookahead
from pipeline.frozen.dataset import Dataset

ROOT = Path(__file__).resolve().parents[1]
PROTOCOL = load_config("protocol")
STATES = 200
EVERY = 2
"""Record every other state the network passes, so that the 200 come from several episodes."""
VALUE_TOLERANCE = 1e-5
"""float32 rounding of values ~2.5 (their candidates differ by ~0.004): onnxruntime's and torch's kernels
sum in other orders."""


@dataclass(frozen=True)
class Recorded:
    """A network's look-ahead states with the action and the candidates' values ``hmp`` gave each."""

    looks: list[Lookahead]
    actions: list[int]
    values: list[np.ndarray]
    """The live candidates' values (those whose step does not end the episode)."""


class Captured:
    """A value function that keeps the values it last gave: those ``hmp``'s action was chosen by."""

    def __init__(self, value: ValueFunction) -> None:
        self.value, self.last = value, np.empty(0)

    def __call__(self, robot: np.ndarray, entities: np.ndarray) -> np.ndarray:
        self.last = self.value(robot, entities)
        return self.last


def record(dataset: Dataset, name: str) -> Recorded:
    """Every other state the shipped network ``name`` passes, driving the dataset's episodes itself as
    ``hmp evaluate`` runs it (its greedy policy, the protocol's crowd with its own reward and checkpoint
    view), until 200."""
    greedy = load_greedy_policy(SHIPPED / f"{name}.pt")
    values = Captured(greedy.value)
    policy = ValuePolicy(values, greedy.discount)
    env = CrowdNavEnv(dataset, load_model(SHIPPED / f"{name}.pt").observing(PROTOCOL))
    recorded = Recorded([], [], [])
    for index, episode in enumerate(dataset.episode_ids() * 8):
        env.reset(seed=index, options={"episode": episode})
        for step in itertools.count():
            values.last = np.empty(0)  # no live candidate: no values asked for
            action = int(np.argmax(policy.scores(env)))
            if step % EVERY == 0:
                recorded.looks.append(env.lookahead())
                recorded.actions.append(action)
                recorded.values.append(values.last)
                if len(recorded.looks) == STATES:
                    return recorded
            _, _, terminated, truncated, _ = env.step(action)
            if terminated or truncated:
                break
    raise AssertionError(f"the dataset's episodes gave {len(recorded.looks)} states, not {STATES}")


def first_state(dataset: Dataset) -> CrowdNavEnv:
    """The env at the start of the dataset's first episode, as the shipped HMP-DRL observes it."""
    env = CrowdNavEnv(dataset, load_model(SHIPPED / "hmp-drl.pt").observing(PROTOCOL))
    env.reset(seed=0, options={"episode": dataset.episode_ids()[0]})
    return env


@pytest.fixture(scope="module")
def exported(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    out = tmp_path_factory.mktemp("onnx")
    return {name: export_onnx(name, out / f"{name}.onnx") for name in ("hmp-drl", "sarl")}


@pytest.mark.parametrize("name", ["hmp-drl", "sarl"])
def test_the_onnx_planner_acts_as_hmp_on_200_recorded_states(
    name: str, kluuvi_dataset: Dataset, exported: dict[str, Path]
) -> None:
    recorded = on_episode_thread(record, kluuvi_dataset, name)  # on one torch thread, as hmp acts
    planner = OnnxPlanner(exported[name])
    states = list(zip(recorded.looks, recorded.actions, recorded.values, strict=True))
    agree = sum(planner.act(look) == action for look, action, _ in states)
    live = [(look.robot[~look.done], look.entities[~look.done], values) for look, _, values in states]
    worst = max(float(np.abs(planner.values(r, e) - v).max(initial=0.0)) for r, e, v in live)
    rows = sorted({look.entities.shape[1] for look in recorded.looks})
    ended = sum(bool(look.done.any()) for look in recorded.looks)
    print(f"{name}: {agree}/{STATES} actions agree, max |Δvalue| = {worst:.2e} ({rows[0]}–{rows[-1]} entity "
          f"rows, {ended} states with candidates that end the episode)")  # fmt: skip
    assert agree == STATES
    assert worst < VALUE_TOLERANCE
    # The states hold what the planner must get right: candidates that end the episode (valued by their
    # reward alone) beside live ones, and scenes of different entity counts.
    assert any(look.done.any() and not look.done.all() for look in recorded.looks)
    assert len(rows) > 5


def test_a_scene_without_entities_has_no_crowd_feature(
    kluuvi_dataset: Dataset, exported: dict[str, Path]
) -> None:
    """n = 0 rows: the graph's sum over no rows and its ψ_h bias (counted only where there are rows) give
    the value ``hmp`` gives a scene without entities."""
    look = first_state(kluuvi_dataset).lookahead()
    empty = look.entities[:, :0]
    hmp = network_value(load_model(SHIPPED / "hmp-drl.pt").net)(look.robot, empty)
    assert np.abs(OnnxPlanner(exported["hmp-drl"]).values(look.robot, empty) - hmp).max() < VALUE_TOLERANCE


def test_a_network_with_batch_norm_is_exported_folded(kluuvi_dataset: Dataset, tmp_path: Path) -> None:
    """The paper's network, with batch norm: the file computes its eval-mode values, the running statistics
    folded in (the shipped networks have none, so here they are drawn)."""
    torch.manual_seed(0)
    net = network_from("hmp-drl", batch_norm=True)
    for norm in (m for m in net.modules() if isinstance(m, torch.nn.BatchNorm1d)):
        norm.running_mean.normal_(0.0, 0.1)
        norm.running_var.uniform_(0.5, 2.0)
        torch.nn.init.normal_(norm.weight, 1.0, 0.1)
    model = replace(load_model(SHIPPED / "hmp-drl.pt"), net=net)
    path = tmp_path / "batch-norm.onnx"
    path.write_bytes(onnx_model(model, "batch-norm", "0" * 64, {"variant": "hmp-drl"}).SerializeToString())
    look = first_state(kluuvi_dataset).lookahead()
    robot, entities = tensors(look.robot.astype(np.float32), look.entities.astype(np.float32))
    with torch.no_grad():
        expected = net(robot, entities, torch.ones(entities.shape[:2], dtype=torch.bool)).double().numpy()
    values = OnnxPlanner(path).values(look.robot, look.entities)
    assert np.abs(values - expected).max() < 1e-5 * max(1.0, np.abs(expected).max())
    assert np.ptp(expected) > 1e-3  # the candidates' values differ: the comparison can tell them apart


def test_the_exported_file_describes_itself(exported: dict[str, Path]) -> None:
    model = onnx.load(exported["hmp-drl"])
    onnx.checker.check_model(model, full_check=True)
    meta = {p.key: p.value for p in model.metadata_props}
    saved = load_model(SHIPPED / "hmp-drl.pt")
    assert meta["name"] == meta["variant"] == "hmp-drl"
    assert meta["source_sha256"] == hashlib.sha256((SHIPPED / "hmp-drl.pt").read_bytes()).hexdigest()
    assert float(meta["per_step_discount"]) == saved.discount.per_step  # the exact float, not a rounding
    assert (float(meta["gamma"]), float(meta["dt_s"]), float(meta["v_pref_m_s"])) == (0.99, 0.25, 3.0)
    assert (meta["robot_features"], meta["entity_features"]) == ("14", "11")
    assert json.loads(meta["scoring_reward"]) == saved.scoring
    assert json.loads(meta["checkpoint_view"]) == saved.checkpoint_view
    assert "manifest_sha256" in json.loads(meta["dataset"])
    shapes = {
        i.name: [d.dim_param or d.dim_value for d in i.type.tensor_type.shape.dim] for i in model.graph.input
    }
    assert shapes == {"robot": ["candidates", 14], "entities": ["candidates", "rows", 11]}
    assert meta["format"] == "1"


def test_the_planner_needs_numpy_and_onnxruntime_alone(
    kluuvi_dataset: Dataset, exported: dict[str, Path], tmp_path: Path
) -> None:
    """In a process where torch, Gymnasium and the pipeline cannot be imported (a robot's install), the
    planner loads and acts as ``hmp`` does, and what it imported beyond the standard library is numpy,
    onnxruntime and ``hmp.errors``."""
    env, model = first_state(kluuvi_dataset), load_model(SHIPPED / "hmp-drl.pt")
    expected = int(np.argmax(ValuePolicy(network_value(model.net), model.discount).scores(env)))
    look = env.lookahead()
    fields = {"robot": look.robot, "entities": look.entities, "reward": look.reward, "done": look.done}
    np.savez(tmp_path / "look.npz", **fields)  # the observation alone: what a robot has
    script = textwrap.dedent(f"""
        import sys, types
        for name in ("torch", "gymnasium", "pipeline"):
            sys.modules[name] = None  # any import of them fails
        import numpy as np
        from hmp.onnx_planner import OnnxPlanner
        look = types.SimpleNamespace(**np.load({str(tmp_path / "look.npz")!r}))
        print(OnnxPlanner({str(exported["hmp-drl"])!r}).act(look))
        loaded = [m for m, module in sys.modules.items() if module is not None]
        print(sorted({{m.split(".")[0] for m in loaded}} - set(sys.stdlib_module_names)))
        print(sorted(m for m in loaded if m.split(".")[0] == "hmp"))
    """)
    ran = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, cwd=ROOT)
    assert ran.returncode == 0, ran.stderr
    action, outside, project = ran.stdout.splitlines()[:3]
    assert int(action) == expected
    # beside them only what runs Python itself here (__main__, setuptools' and the editable install's hooks)
    third_party = {m for m in eval(outside) if not m.startswith(("__", "_distutils_hack"))}
    assert third_party == {"hmp", "numpy", "onnxruntime"}
    assert eval(project) == ["hmp", "hmp.errors", "hmp.onnx_planner"]


def test_the_command_writes_a_planner(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "deploy" / "sarl.onnx"
    assert main(["export", "onnx", "sarl", "--out", str(out)]) == 0
    assert capsys.readouterr().out.strip().splitlines()[-1] == str(out)
    assert OnnxPlanner(out).metadata["name"] == "sarl"


@pytest.mark.parametrize(
    ("network", "out", "said"),
    [
        ("hmp-drl", "x.pt", "--out x.pt: the export is an ONNX file; give a .onnx path"),
        ("orca", "x.onnx", "orca is a baseline, not a network: there is nothing to export"),
        (
            "hmp-drll",
            "x.onnx",
            f"unknown network 'hmp-drll': give a shipped network ({', '.join(shipped_names())}), ",
        ),
    ],
)
def test_the_command_refuses_what_it_cannot_export(
    network: str, out: str, said: str, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    assert main(["export", "onnx", network, "--out", str(tmp_path / out)]) == 2
    err = capsys.readouterr().err
    assert err.startswith(f"error: {said}".replace("x.pt", str(tmp_path / "x.pt")))
    assert len(err.strip().splitlines()) == 1 and not list(tmp_path.iterdir())


def test_the_planner_refuses_a_file_hmp_did_not_write(tmp_path: Path, exported: dict[str, Path]) -> None:
    foreign = onnx.load(exported["sarl"])
    del foreign.metadata_props[:]
    onnx.save(foreign, tmp_path / "foreign.onnx")
    with pytest.raises(ExportError, match=r"foreign.onnx: not a planner of format 1 .*\(no format, robot"):
        OnnxPlanner(tmp_path / "foreign.onnx")
    with pytest.raises(ExportError, match=r"sarl.pt: not an ONNX file onnxruntime can run"):
        OnnxPlanner(SHIPPED / "sarl.pt")
    with pytest.raises(ExportError, match="no such file"):
        OnnxPlanner(tmp_path / "missing.onnx")
    with pytest.raises(ModelError, match=r"need \(A, ≥ 6\) robot and \(A, n, ≥ 7\) entity .*got \(81, 5\)"):
        OnnxPlanner(exported["sarl"]).values(np.zeros((81, 5)), np.zeros((81, 3, 11)))
