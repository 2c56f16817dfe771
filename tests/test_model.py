"""The value network on real observations of the small Helsinki dataset: the paper's input sizes per
variant, batch norm before every ReLU, padding that changes nothing (eval and training), scenes without
entities, a training step that learns, and the fast candidate path against the eval-mode network."""

from __future__ import annotations

import copy
import dataclasses

import numpy as np
import pytest
import torch

from hmp.errors import ModelError
from hmp.learning.inference import CandidateValues, fold_for_inference, network_value
from hmp.learning.model import PRESETS, ModelConfig, ValueNetwork, network_from, preset, standardise_inputs
from hmp.learning.onnx_values import OnnxValue
from hmp.learning.threads import fix_threads
from hmp.sim.env import CrowdNavEnv
from pipeline.frozen.dataset import Dataset

Batch = tuple[torch.Tensor, torch.Tensor, torch.Tensor]


@pytest.fixture(scope="module", autouse=True)
def one_thread():
    """One intra-op thread, as the policy runs: on a busy 2-core machine a second OpenMP thread waits for
    a core and a 2 ms forward takes 100 ms."""
    threads = torch.get_num_threads()
    fix_threads(1)
    yield
    fix_threads(threads)


@pytest.fixture(scope="module")
def rollout(kluuvi_dataset: Dataset) -> tuple[list[dict[str, np.ndarray]], list[tuple[np.ndarray, ...]]]:
    """Observations and look-aheads of the robot taking the best look-ahead reward (or a random action one
    step in five) on two training episodes with the paper's crowd."""
    env = CrowdNavEnv(kluuvi_dataset, split="train")
    rng = np.random.default_rng(0)
    observations, lookaheads = [], []
    for episode in kluuvi_dataset.episode_ids("train")[:2]:
        observation, _ = env.reset(seed=1, options={"episode": episode})
        for step in range(60):
            look = env.lookahead()
            robot_states, entity_states, rewards = look[0], look[1], look[2]
            observations.append(observation)
            if step % 6 == 0:
                lookaheads.append((robot_states, entity_states))
            action = int(np.argmax(rewards)) if rng.random() < 0.8 else int(rng.integers(len(rewards)))
            observation, _, terminated, truncated, _ = env.step(action)
            if terminated or truncated:
                break
    return observations, lookaheads


@pytest.fixture(scope="module")
def batch(rollout) -> Batch:
    observations = rollout[0]
    return (
        torch.tensor(np.stack([o["robot"] for o in observations]), dtype=torch.float32),
        torch.tensor(np.stack([o["entities"] for o in observations]), dtype=torch.float32),
        torch.tensor(np.stack([o["mask"] for o in observations])).bool(),
    )


def calibrated(config: ModelConfig, batch: Batch, seed: int = 0) -> ValueNetwork:
    """A freshly initialised network whose batch-norm statistics are the batch's (as after training), so
    that eval mode sees activations of the scale training gives them."""
    torch.manual_seed(seed)
    net = ValueNetwork(config)
    for module in net.modules():
        if isinstance(module, torch.nn.BatchNorm1d):
            module.momentum = None  # a cumulative average over the calls
    with torch.no_grad():
        net(*batch)
    return net.eval()


@pytest.mark.parametrize(
    ("name", "types", "checkpoints", "pair", "value"),
    [("sarl", False, False, 13, 106), ("eb-cadrl", True, False, 17, 106), ("hmp-drl", True, True, 25, 114)],
)
def test_each_variant_has_the_papers_input_sizes(
    batch: Batch, name: str, types: bool, checkpoints: bool, pair: int, value: int
) -> None:
    config = preset(name)
    assert (config.entity_types, config.checkpoints) == (types, checkpoints)
    assert (config.pair_features, config.value_features) == (pair, value)
    net = ValueNetwork(config)
    assert net.phi_g[0].in_features == pair and net.f_v[0].in_features == value
    assert net.psi_alpha[0].in_features == 400 and net.psi_h[0].in_features == 200
    assert net.train()(*batch).shape == (len(batch[0]),)
    values = net.eval()(*batch)
    assert values.shape == (len(batch[0]),)
    as_the_env_gives = batch[0].double(), batch[1].double(), batch[2].to(torch.int8)
    torch.testing.assert_close(net(*as_the_env_gives), values)


def test_an_unknown_variant_is_refused_with_the_known_ones_named() -> None:
    with pytest.raises(ModelError, match="sarl, eb-cadrl, hmp-drl"):
        preset("cadrl")
    assert set(PRESETS) == {"sarl", "eb-cadrl", "hmp-drl"}


def test_a_variant_reads_only_the_features_it_is_switched_to(batch: Batch) -> None:
    robot, entities, mask = batch
    other_robot, other_entities = robot.clone(), entities.clone()
    other_robot[:, 6:] += 5.0  # the checkpoint features
    other_entities[..., 7:] = other_entities[..., 7:].flip(-1)  # the one-hot types
    for name, changes in [("sarl", False), ("eb-cadrl", True), ("hmp-drl", True)]:
        net = calibrated(preset(name), batch)
        same = torch.allclose(net(robot, entities, mask), net(other_robot, other_entities, mask))
        assert same != changes


def test_batch_norm_sits_before_every_relu_and_not_after_the_output_layers() -> None:
    net = ValueNetwork()
    norms = [m for m in net.modules() if isinstance(m, torch.nn.BatchNorm1d)]
    assert len(norms) == 2 + 1 + 2 + 3  # φ_g, ψ_h, ψ_α, f_v hidden layers
    for part in (net.phi_g, net.psi_h, net.psi_alpha, net.f_v):
        kinds = [type(m) for m in part]
        for i, kind in enumerate(kinds):
            if kind is torch.nn.BatchNorm1d:
                assert kinds[i - 1] is torch.nn.Linear and kinds[i + 1] is torch.nn.ReLU
            if kind is torch.nn.ReLU:
                assert kinds[i - 1] is torch.nn.BatchNorm1d
    assert isinstance(net.phi_g[-1], torch.nn.ReLU)  # g_i ends with a ReLU, as SARL's mlp1
    assert all(isinstance(part[-1], torch.nn.Linear) for part in (net.psi_h, net.psi_alpha, net.f_v))
    assert net.psi_alpha[-1].out_features == 1 and net.f_v[-1].out_features == 1


def test_without_batch_norm_training_and_acting_are_one_function(batch: Batch, rollout) -> None:
    plain = ValueNetwork(dataclasses.replace(ModelConfig(), batch_norm=False))
    assert not any(isinstance(m, torch.nn.BatchNorm1d) for m in plain.modules())
    with torch.no_grad():
        assert torch.equal(plain.train()(*batch), plain.eval()(*batch))
    loaded = network_from("hmp-drl", plain.state_dict())  # told by the weights
    assert not loaded.config.batch_norm and network_from("hmp-drl").config.batch_norm
    robot_states, entity_states = rollout[1][0]
    with torch.no_grad():
        reference = plain.eval()(
            torch.tensor(robot_states, dtype=torch.float32),
            torch.tensor(entity_states, dtype=torch.float32),
            torch.ones(entity_states.shape[:2], dtype=torch.bool),
        )
    fast = CandidateValues(fold_for_inference(plain))(robot_states, entity_states)
    np.testing.assert_allclose(fast, reference.double().numpy(), atol=1e-4)


def test_fitted_input_standardisation_is_what_the_fast_path_folds_in(batch: Batch, rollout) -> None:
    net = ValueNetwork(dataclasses.replace(ModelConfig(), batch_norm=False))
    robot_states, entity_states = rollout[1][0]
    mask = np.ones(entity_states.shape[:2], dtype=bool)
    mask[:, -1] = False  # a padded row's values take no part
    entity_states = entity_states.copy()
    entity_states[:, -1] = 1e6
    standardise_inputs(net, robot_states, entity_states, mask)
    (_, robot_scale), (entity_shift, entity_scale) = net.standardisation()
    rows = entity_states[mask][:, : net.config.entity_features]
    np.testing.assert_allclose(entity_shift.numpy(), rows.mean(axis=0), rtol=1e-5, atol=1e-6)
    assert (robot_scale > 0).all() and (entity_scale > 0).all() and entity_shift.abs().max() < 1e3
    with torch.no_grad():
        reference = net.eval()(
            torch.tensor(robot_states, dtype=torch.float32),
            torch.tensor(entity_states[:, :-1], dtype=torch.float32),
            torch.ones(entity_states[:, :-1].shape[:2], dtype=torch.bool),
        )
    fast = CandidateValues(fold_for_inference(net))(robot_states, entity_states[:, :-1])
    np.testing.assert_allclose(fast, reference.double().numpy(), atol=1e-4)
    again = network_from("hmp-drl", net.state_dict())  # saved with the weights
    assert torch.equal(again.standardisation()[1][1], entity_scale)
    old = {k: v for k, v in net.state_dict().items() if not k.endswith(("_shift", "_scale"))}
    assert torch.equal(network_from("hmp-drl", old).standardisation()[0][1], torch.ones_like(robot_scale))


@pytest.mark.parametrize("training", [False, True])
def test_padding_rows_change_nothing(batch: Batch, training: bool) -> None:
    robot, entities, mask = batch
    net = calibrated(preset("hmp-drl"), batch).train(training)
    for module in net.modules():
        if isinstance(module, torch.nn.BatchNorm1d):
            module.momentum = 0.1
    padded = net, copy.deepcopy(net)
    junk = 1e3 * torch.randn(len(robot), 5, entities.shape[-1])  # any content: only the mask says "in use"
    wider = torch.cat([junk[:, :2], entities, junk[:, 2:]], dim=1)  # padding before the real rows too
    wider_mask = torch.cat(
        [torch.zeros(len(robot), 2, dtype=bool), mask, torch.zeros(len(robot), 3, dtype=bool)], 1
    )
    plain = padded[0](robot, entities, mask)
    with_padding = padded[1](robot, wider, wider_mask)
    torch.testing.assert_close(with_padding, plain, rtol=1e-5, atol=1e-5)
    for a, b in zip(padded[0].buffers(), padded[1].buffers(), strict=True):
        torch.testing.assert_close(a, b, rtol=1e-5, atol=1e-6)  # the running statistics too


@pytest.mark.parametrize("training", [False, True])
def test_a_scene_without_entities_has_a_finite_value(batch: Batch, training: bool) -> None:
    robot, entities, mask = (t[:8].clone() for t in batch)
    mask[:3] = False
    net = calibrated(preset("hmp-drl"), batch).train(training)
    values = net(robot, entities, mask)
    assert torch.isfinite(values).all()
    values.sum().backward()
    assert all(torch.isfinite(p.grad).all() for p in net.parameters() if p.grad is not None)
    empty = net.eval()(robot, entities, torch.zeros_like(mask))  # no entity in any scene
    assert torch.isfinite(empty).all()
    alone = net(robot[:1], entities[:1, :0], mask[:1, :0])  # and no rows at all
    torch.testing.assert_close(alone, empty[:1])


def test_one_sgd_step_lowers_the_value_loss(batch: Batch) -> None:
    robot, entities, mask = batch
    targets = torch.linspace(-1, 1, len(robot))
    torch.manual_seed(0)
    net = ValueNetwork(preset("hmp-drl")).train()
    optimiser = torch.optim.SGD(net.parameters(), lr=0.01)
    before = torch.nn.functional.mse_loss(net(robot, entities, mask), targets)
    optimiser.zero_grad()
    before.backward()
    score_bias = net.psi_alpha[-1].bias  # the softmax ignores a shift of every score: no gradient
    assert all(p.grad is not None and p.grad.abs().sum() > 0 for p in net.parameters() if p is not score_bias)
    optimiser.step()
    after = torch.nn.functional.mse_loss(net(robot, entities, mask), targets)
    assert after < before


def test_the_network_trains_under_bf16_autocast(batch: Batch) -> None:
    net = calibrated(preset("hmp-drl"), batch)
    with torch.no_grad():
        reference = net(*batch)
        with torch.autocast("cpu", dtype=torch.bfloat16):
            values = net(*batch)
    # bf16 keeps ~3 significant digits per layer: 0.066-0.115 of max |V| measured over seeds and crowds
    assert np.abs((values.float() - reference).numpy()).max() < 0.15 * reference.abs().max().item()
    with torch.autocast("cpu", dtype=torch.bfloat16):
        loss = net.train()(*batch).float().square().mean()
    loss.backward()
    assert all(torch.isfinite(p.grad).all() for p in net.parameters() if p.grad is not None)


@pytest.mark.parametrize("name", list(PRESETS))
def test_the_fast_candidate_path_agrees_with_the_eval_network(batch: Batch, rollout, name: str) -> None:
    net = calibrated(preset(name), batch)
    fast, exact = fold_for_inference(net, torch.bfloat16), fold_for_inference(net)
    onnx = network_value(net, runtime="onnxruntime")  # collection's: the folded layers in onnxruntime
    assert isinstance(onnx.fast, OnnxValue)
    same_action = 0
    for robot_states, entity_states in rollout[1]:
        with torch.no_grad():
            reference = (
                net(
                    torch.tensor(robot_states, dtype=torch.float32),
                    torch.tensor(entity_states, dtype=torch.float32),
                    torch.ones(entity_states.shape[:2], dtype=torch.bool),
                )
                .double()
                .numpy()
            )
        values = CandidateValues(fast)(robot_states, entity_states)
        assert values.shape == (81,) and values.dtype == np.float64
        # float32: folding and the reordering are exact algebra
        np.testing.assert_allclose(CandidateValues(exact)(robot_states, entity_states), reference, atol=1e-4)
        np.testing.assert_allclose(onnx(robot_states, entity_states), reference, atol=1e-4)
        # bf16: ~3 significant digits per layer; 1.9-3.1 % of max |V| measured here (3-6 % with other seeds)
        assert np.abs(values - reference).max() < 5e-2 * np.abs(reference).max()
        # the action it picks is the best one or one nearly as good
        spread = reference.max() - reference.min()
        assert reference[np.argmax(values)] >= reference.max() - 2e-2 * spread
        same_action += np.argmax(values) == np.argmax(reference)
    assert same_action >= 0.75 * len(rollout[1])


def test_the_fast_path_without_entities_matches_an_empty_scene(batch: Batch, rollout) -> None:
    net = calibrated(preset("hmp-drl"), batch)
    robot_states = rollout[1][0][0]
    reference = net(
        torch.tensor(robot_states, dtype=torch.float32),
        torch.zeros(81, 0, 11),
        torch.zeros(81, 0, dtype=bool),
    )
    for values in (
        CandidateValues(fold_for_inference(net, torch.float32)),
        network_value(net, runtime="onnxruntime"),
    ):
        empty = values(robot_states, np.zeros((81, 0, 11)))
        np.testing.assert_allclose(empty, reference.detach().double().numpy(), atol=1e-4)
        with pytest.raises(ModelError, match="need"):
            values(robot_states, np.zeros((81, 11)))
