"""VoteNet's detection losses (Qi et al. 2019), as the paper uses them (Sec. 3.3).

- vote loss: L1 between each on-object seed's vote and its object's centre;
- objectness: proposals whose base vote lies within 0.3 m of a centre are positive, beyond
  0.6 m negative, between ignored; weighted cross-entropy (0.2 / 0.8);
- box: centre (Huber to the assigned centre), heading bin CE + residual, size cluster CE +
  residual, on positive proposals;
- semantic class CE on positive proposals.
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as Fn

from train.vote_head import Proposals

NEAR = 0.3
FAR = 0.6
OBJ_WEIGHTS = (0.2, 0.8)


def points_in_boxes(points: torch.Tensor, boxes: torch.Tensor, margin: float = 0.0) -> torch.Tensor:
    """Which box each point lies in: points (N, 3), boxes (M, 7) -> (N,) int64, -1 = none.

    Where boxes overlap the smallest one wins.
    """
    if boxes.shape[0] == 0:
        return torch.full((points.shape[0],), -1, dtype=torch.int64, device=points.device)
    d = points.unsqueeze(1) - boxes[:, :3].unsqueeze(0)  # (N, M, 3)
    c, s = torch.cos(boxes[:, 6]), torch.sin(boxes[:, 6])
    lx = d[..., 0] * c + d[..., 1] * s
    ly = -d[..., 0] * s + d[..., 1] * c
    half = boxes[:, 3:6] / 2 + margin
    inside = (lx.abs() <= half[:, 0]) & (ly.abs() <= half[:, 1]) & (d[..., 2].abs() <= half[:, 2])
    volume = boxes[:, 3:6].prod(dim=1).expand_as(inside)
    score = torch.where(inside, volume, torch.full_like(volume, float("inf")))
    best = score.argmin(dim=1)
    return torch.where(inside.any(dim=1), best, torch.full_like(best, -1))


def heading_targets(yaw: torch.Tensor, bins: int) -> tuple[torch.Tensor, torch.Tensor]:
    """yaw (M,) radians -> bin (M,) int64 and residual normalised by half a bin (M,)."""
    size = 2 * math.pi / bins
    a = torch.remainder(yaw, 2 * math.pi)
    b = torch.remainder(torch.floor((a + size / 2) / size), bins).to(torch.int64)
    res = a - b.to(a.dtype) * size
    res = torch.remainder(res + math.pi, 2 * math.pi) - math.pi
    return b, res / (size / 2)


def detection_loss(
    seed_xyz: torch.Tensor,
    vote_xyz: torch.Tensor,
    prop: Proposals,
    gt_boxes: torch.Tensor,
    gt_labels: torch.Tensor,
    mean_sizes: torch.Tensor,
    heading_bins: int,
    heading_cls_weight: float = 0.1,
    sem_weight: float = 0.1,
    vote_object_mean: bool = False,
) -> tuple[torch.Tensor, dict[str, float]]:
    """The total VoteNet loss and its parts.

    seed_xyz, vote_xyz: (N, 3); gt_boxes: (M, 7) world frame; gt_labels: (M,) int64;
    mean_sizes: (NC, 3). vote_object_mean: the vote loss is the mean over objects of each
    object's mean seed error instead of the mean over all on-object seeds.
    """
    zero = seed_xyz.sum() * 0.0
    parts: dict[str, float] = {}
    if gt_boxes.shape[0] == 0:
        # nothing to find: every proposal is a negative
        target = torch.zeros(prop.objectness_logits.shape[0], dtype=torch.int64,
                             device=seed_xyz.device)
        w = torch.tensor(OBJ_WEIGHTS, dtype=seed_xyz.dtype, device=seed_xyz.device)
        obj = Fn.cross_entropy(prop.objectness_logits, target, weight=w)
        return 0.5 * obj, {"objectness": float(obj.detach())}

    owner = points_in_boxes(seed_xyz, gt_boxes)  # (N,)
    on = owner >= 0
    if on.any():
        err = (vote_xyz[on] - gt_boxes[owner[on], :3]).abs().sum(dim=1)
        if vote_object_mean:
            sums = torch.zeros(gt_boxes.shape[0], dtype=err.dtype, device=err.device)
            sums = sums.index_add(0, owner[on], err)
            counts = torch.bincount(owner[on], minlength=gt_boxes.shape[0])
            seen = counts > 0
            vote = (sums[seen] / counts[seen].to(err.dtype)).mean()
        else:
            vote = err.mean()
    else:
        vote = zero
    parts["vote"] = float(vote.detach())

    dist = torch.cdist(prop.base_xyz, gt_boxes[:, :3])  # (K, M)
    dmin, assign = dist.min(dim=1)
    positive = dmin < NEAR
    negative = dmin > FAR
    target = positive.to(torch.int64)
    w = torch.tensor(OBJ_WEIGHTS, dtype=seed_xyz.dtype, device=seed_xyz.device)
    ce = Fn.cross_entropy(prop.objectness_logits, target, weight=None, reduction="none")
    mask = (positive | negative).to(ce.dtype)
    weights = torch.where(positive, w[1], w[0]) * mask
    obj = (ce * weights).sum() / weights.sum().clamp(min=1e-6)
    parts["objectness"] = float(obj.detach())

    if positive.any():
        gt = gt_boxes[assign[positive]]  # (Kp, 7)
        lab = gt_labels[assign[positive]]  # (Kp,)
        center = Fn.huber_loss(prop.center[positive], gt[:, :3], delta=0.15, reduction="sum")
        center = center / positive.sum()
        hb, hr = heading_targets(gt[:, 6], heading_bins)
        h_cls = Fn.cross_entropy(prop.heading_logits[positive], hb)
        h_pred = torch.gather(prop.heading_res[positive], 1, hb.unsqueeze(1)).squeeze(1)
        h_res = Fn.huber_loss(h_pred, hr, delta=1.0)
        s_cls = Fn.cross_entropy(prop.size_logits[positive], lab)
        msize = mean_sizes[lab]  # (Kp, 3)
        s_target = gt[:, 3:6] / msize - 1.0
        idx = lab.view(-1, 1, 1).expand(-1, 1, 3)
        s_pred = torch.gather(prop.size_res[positive], 1, idx).squeeze(1)
        s_res = Fn.huber_loss(s_pred, s_target, delta=1.0, reduction="sum") / positive.sum()
        sem = Fn.cross_entropy(prop.class_logits[positive], lab)
        box = center + heading_cls_weight * h_cls + h_res + 0.1 * s_cls + s_res
        parts.update(center=float(center.detach()), heading=float(h_cls.detach()),
                     size=float(s_res.detach()), sem=float(sem.detach()))
    else:
        box = zero
        sem = zero
    parts["positives"] = float(positive.sum())
    total = vote + 0.5 * obj + box + sem_weight * sem
    return total * 10.0, parts
