"""The VoteNet loss's vote term (per-seed mean by default, per-object mean on request), and
the depth loss's relative term."""

import math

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


def test_depth_loss_relative_term_weighs_near_pixels_as_far_ones():
    from train.config import ModelConfig
    from train.depth import DepthHead, depth_loss

    head = DepthHead(ModelConfig())
    gt = torch.tensor([1.0, 4.0, 0.0]).view(1, 1, 1, 3)  # the last pixel has no measurement
    pred = torch.tensor([1.5, 6.0, 9.0]).view(1, 1, 1, 3)  # both measured ones 50% too far
    logits = torch.zeros(1, head.edges.numel() - 2, 1, 3)
    base, parts = depth_loss(head, pred, logits, gt)
    assert "depth_log_l1" not in parts
    loss, parts = depth_loss(head, pred, logits, gt, log_weight=2.0)
    # the metres L1 is four times larger at 4 m; the relative term is the same at both
    assert parts["depth_l1"] == pytest.approx((0.5 + 2.0) / 2)
    assert parts["depth_log_l1"] == pytest.approx(math.log(1.5), rel=1e-5)
    assert float(loss - base) == pytest.approx(2.0 * math.log(1.5), rel=1e-5)
    exact, parts = depth_loss(head, gt.clamp(min=0.5), logits, gt, log_weight=2.0)
    assert parts["depth_log_l1"] == pytest.approx(0.0, abs=1e-6)
