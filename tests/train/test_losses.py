"""The VoteNet loss's vote term: per-seed mean by default, per-object mean on request."""

import pytest
import torch

from train.losses import detection_loss
from train.vote_head import Proposals


def _proposals(k: int, nc: int = 2, bins: int = 4) -> Proposals:
    z = torch.zeros
    return Proposals(
        center=z(k, 3), size=z(k, 3), yaw=z(k), objectness=z(k), class_probs=z(k, nc),
        base_xyz=torch.full((k, 3), 50.0), objectness_logits=z(k, 2),
        heading_logits=z(k, bins), heading_res=z(k, bins), size_logits=z(k, nc),
        size_res=z(k, nc, 3), class_logits=z(k, nc),
    )


def _scene() -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
    # a large object with 9 seeds, each voting 1 m off in x, and a small one with 1 seed,
    # voting 4 m off in x
    boxes = torch.tensor([[0.0, 0.0, 0.0, 2.0, 2.0, 2.0, 0.0],
                          [10.0, 0.0, 0.0, 0.4, 0.4, 0.4, 0.0]])
    seeds = torch.cat([torch.zeros(9, 3), torch.tensor([[10.0, 0.0, 0.0]])])
    votes = seeds.clone()
    votes[:9, 0] += 1.0
    votes[9, 0] += 4.0
    return seeds, votes, boxes, torch.tensor([0, 1])


@pytest.mark.parametrize("object_mean, expected", [(False, (9 * 1.0 + 4.0) / 10), (True, 2.5)])
def test_vote_term(object_mean: bool, expected: float) -> None:
    seeds, votes, boxes, labels = _scene()
    _, parts = detection_loss(seeds, votes, _proposals(4), boxes, labels,
                              torch.ones(2, 3), 4, vote_object_mean=object_mean)
    assert parts["vote"] == pytest.approx(expected)


def test_object_mean_skips_objects_without_seeds() -> None:
    seeds, votes, boxes, labels = _scene()
    boxes = torch.cat([boxes, torch.tensor([[-10.0, 0.0, 0.0, 1.0, 1.0, 1.0, 0.0]])])
    labels = torch.tensor([0, 1, 0])
    _, parts = detection_loss(seeds, votes, _proposals(4), boxes, labels,
                              torch.ones(2, 3), 4, vote_object_mean=True)
    assert parts["vote"] == pytest.approx(2.5)


def test_object_mean_gradient_weighs_objects_alike() -> None:
    seeds, votes, boxes, labels = _scene()
    votes.requires_grad_(True)
    loss, _ = detection_loss(seeds, votes, _proposals(4), boxes, labels,
                             torch.ones(2, 3), 4, vote_object_mean=True)
    loss.backward()
    g = votes.grad[:, 0].abs()
    # the lone seed of the small object carries as much as all nine of the large one
    assert float(g[9]) == pytest.approx(float(g[:9].sum()))
