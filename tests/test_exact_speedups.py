"""The exact speed-ups of training change no chosen action: on 200 states the ORCA teacher passes
on the small real Kluuvi dataset, the shipped HMP-DRL picks the same action when the candidates whose step
ends the episode get no forward pass, and when its values come from the factored forward instead of the
per-row formulation; the ranking loss over only the live candidates equals the loss over all of them."""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest
import torch

from hmp.learning.choices import Choices
from hmp.learning.config import load_config
from hmp.learning.inference import network_value
from hmp.learning.model import per_row_values
from hmp.learning.policy import ValuePolicy
from hmp.learning.saved import load_model
from hmp.learning.train import Ranking, tensors
from hmp.sim.controllers import OrcaRobot
from hmp.sim.env import CrowdNavEnv, Lookahead
from pipeline.frozen.dataset import Dataset

SHIPPED = Path(__file__).parents[1] / "reports" / "models" / "hmp-drl.pt"
PROTOCOL = load_config("protocol")
STATES = 200


def teacher_states(dataset: Dataset) -> Iterator[CrowdNavEnv]:
    """The env at each of 200 states the ORCA robot passes on the dataset's episodes (the protocol's
    crowd, the shipped network's checkpoint view)."""
    env = CrowdNavEnv(dataset, load_model(SHIPPED).observing(PROTOCOL))
    seen = 0
    for index, episode in enumerate(dataset.episode_ids() * 4):
        env.reset(seed=index, options={"episode": episode})
        teacher, done = OrcaRobot(), False
        while not done:
            yield env
            seen += 1
            if seen == STATES:
                return
            _, _, terminated, truncated, _ = env.step(teacher.act(env))
            done = terminated or truncated


@pytest.fixture(scope="module")
def looks(kluuvi_dataset: Dataset) -> list[Lookahead]:
    states = [env.lookahead() for env in teacher_states(kluuvi_dataset)]
    assert len(states) == STATES
    return states


def test_ended_candidates_without_a_forward_pass_change_no_action(kluuvi_dataset: Dataset) -> None:
    model = load_model(SHIPPED)
    values = network_value(model.net)
    policy = ValuePolicy(values, model.discount)
    changed = ended = states = 0
    for env in teacher_states(kluuvi_dataset):
        look = env.lookahead()
        discount = env.config.discount(model.discount.gamma).per_step
        every = look.reward + discount * np.where(look.done, 0.0, values(look.robot, look.entities))
        changed += int(np.argmax(policy.scores(env))) != int(np.argmax(every))
        ended, states = ended + int(look.done.sum()), states + 1
    assert states == STATES and changed == 0
    assert ended > 0  # some states had candidates to skip: the test saw the case it is about


def test_the_factored_forward_values_the_candidates_as_the_per_row_network(looks: list[Lookahead]) -> None:
    model = load_model(SHIPPED)
    net = model.net.eval()
    discount = PROTOCOL.discount(model.discount.gamma).per_step
    changed, worst = 0, 0.0
    with torch.no_grad():
        for look in looks:
            robot, entities = tensors(look.robot.astype(np.float32), look.entities.astype(np.float32))
            mask = torch.ones(entities.shape[:2], dtype=torch.bool)
            factored, per_row = (
                net(robot, entities, mask).double(),
                per_row_values(net, robot, entities, mask),
            )
            worst = max(worst, float((factored - per_row.double()).abs().max()))
            pick = [int(np.argmax(look.reward + discount * np.where(look.done, 0.0, v.numpy()))) for v in
                    (factored, per_row.double())]  # fmt: skip
            changed += pick[0] != pick[1]
    assert changed == 0 and worst < 1e-5


def test_the_ranking_loss_over_live_candidates_is_the_loss_over_all(looks: list[Lookahead]) -> None:
    choices = Choices.of(
        looks, [int(np.argmax(look.reward)) for look in looks], looks[0].entities.shape[1] + 8
    )
    batch = choices.sample(np.random.default_rng(0), 48, 16, PROTOCOL.robot.radius_m)
    assert batch.done.any() and not batch.done.all()
    net = load_model(SHIPPED).net.eval()
    ranking = Ranking(batch, 0.99, 0.01, 1.0)
    with torch.no_grad():
        live = net(*ranking.rows(torch.device("cpu")))
        every = net(*tensors(batch.robot, batch.entities, batch.mask))
    reward, done = tensors(batch.reward, batch.done)
    future = torch.where(done, torch.zeros_like(reward), every.view(reward.shape))
    scores = (reward + 0.99 * future) / 0.01
    expected = torch.nn.functional.cross_entropy(scores, torch.zeros(len(scores), dtype=torch.long))
    assert float(ranking.loss(live)) == pytest.approx(float(expected), rel=1e-5)
