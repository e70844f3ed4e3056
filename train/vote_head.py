"""VoteNet head (paper Sec. 3.3): seeds vote for object centres; votes sampled by farthest
point sampling and grouped by ball query (both glue) feed a PointNet that predicts
objectness, class and an oriented box ``[x, y, z, dx, dy, dz, yaw]``.

Box parametrisation (VoteNet): centre = aggregated vote + residual; yaw = one of
``heading_bins`` bins + a residual normalised by half a bin; size = class mean size times
(1 + normalised residual) for the predicted size cluster (one cluster per class).
Decoding happens in the graph, so training and the runtime share this one definition.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import torch
import torch.nn.functional as Fn
from torch import nn

from train.config import ModelConfig


def mlp(dims: list[int], last_act: bool = True) -> nn.Sequential:
    layers: list[nn.Module] = []
    for i in range(len(dims) - 1):
        layers.append(nn.Linear(dims[i], dims[i + 1]))
        if i < len(dims) - 2 or last_act:
            layers += [nn.BatchNorm1d(dims[i + 1]), nn.ReLU(inplace=True)]
    return nn.Sequential(*layers)


class VotingModule(nn.Module):
    """forward(seed_xyz (N, 3), seed_feats (N, C)) -> vote_xyz (N, 3), vote_feats (N, C)."""

    def __init__(self, channels: int) -> None:
        super().__init__()
        self.net = mlp([channels, channels, channels])
        self.out = nn.Linear(channels, 3 + channels)

    def forward(self, seed_xyz: torch.Tensor, seed_feats: torch.Tensor
                ) -> tuple[torch.Tensor, torch.Tensor]:
        o = self.out(self.net(seed_feats))  # (N, 3 + C)
        vote_xyz = seed_xyz + o[:, :3]
        vote_feats = Fn.normalize(seed_feats + o[:, 3:], dim=1)
        return vote_xyz, vote_feats


class Proposals(NamedTuple):
    """Per-proposal outputs; K proposals, NH heading bins, NC classes (= size clusters)."""

    center: torch.Tensor  # (K, 3) world, metres
    size: torch.Tensor  # (K, 3) metres
    yaw: torch.Tensor  # (K,) radians
    objectness: torch.Tensor  # (K,) probability
    class_probs: torch.Tensor  # (K, NC)
    # raw outputs for the losses
    base_xyz: torch.Tensor  # (K, 3) the sampled votes the proposals grew from
    objectness_logits: torch.Tensor  # (K, 2)
    heading_logits: torch.Tensor  # (K, NH)
    heading_res: torch.Tensor  # (K, NH) normalised by half a bin
    size_logits: torch.Tensor  # (K, NC)
    size_res: torch.Tensor  # (K, NC, 3) normalised by the mean size
    class_logits: torch.Tensor  # (K, NC)
    features: torch.Tensor | None = None  # (K, 128) the proposal feature (reconstruction head)


class ProposalModule(nn.Module):
    """forward(vote_xyz (N, 3), vote_feats (N, C), center_index (K,), group_index (K, S))
    -> Proposals. center_index comes from FPS over the votes, group_index from ball query."""

    def __init__(self, cfg: ModelConfig, channels: int) -> None:
        super().__init__()
        self.radius = cfg.vote_radius
        self.nh = cfg.heading_bins
        self.nc = cfg.num_classes
        self.register_buffer("mean_sizes", torch.tensor(cfg.mean_sizes, dtype=torch.float32))
        self.group_mlp = mlp([3 + channels, 128, 128, 128])
        self.head = mlp([128, 128, 128])
        self.out = nn.Linear(128, 2 + 3 + 2 * self.nh + 4 * self.nc + self.nc)

    def forward(
        self,
        vote_xyz: torch.Tensor,
        vote_feats: torch.Tensor,
        center_index: torch.Tensor,
        group_index: torch.Tensor,
    ) -> Proposals:
        k, s = group_index.shape
        base = vote_xyz[center_index]  # (K, 3)
        rel = (vote_xyz[group_index] - base.unsqueeze(1)) / self.radius  # (K, S, 3)
        g = torch.cat([rel, vote_feats[group_index]], dim=2)  # (K, S, 3 + C)
        g = self.group_mlp(g.reshape(k * s, -1)).reshape(k, s, -1).max(dim=1).values  # (K, 128)
        o = self.out(self.head(g))
        nh, nc = self.nh, self.nc
        obj_logits = o[:, 0:2]
        center = base + o[:, 2:5]
        i = 5
        heading_logits = o[:, i:i + nh]
        heading_res = o[:, i + nh:i + 2 * nh]
        i += 2 * nh
        size_logits = o[:, i:i + nc]
        size_res = o[:, i + nc:i + 4 * nc].reshape(k, nc, 3)
        class_logits = o[:, i + 4 * nc:i + 5 * nc]

        bin_size = 2.0 * math.pi / nh
        hb = heading_logits.argmax(dim=1, keepdim=True)  # (K, 1)
        hres = torch.gather(heading_res, 1, hb).squeeze(1)
        yaw = hb.squeeze(1).to(center.dtype) * bin_size + hres * (bin_size / 2.0)
        sb = size_logits.argmax(dim=1)  # (K,)
        sres = torch.gather(size_res, 1, sb.view(k, 1, 1).expand(k, 1, 3)).squeeze(1)
        msize = self.mean_sizes[sb]  # (K, 3)
        size = msize * torch.clamp(1.0 + sres, min=0.05)
        return Proposals(
            center=center,
            size=size,
            yaw=yaw,
            objectness=torch.softmax(obj_logits, dim=1)[:, 1],
            class_probs=torch.softmax(class_logits, dim=1),
            base_xyz=base,
            objectness_logits=obj_logits,
            heading_logits=heading_logits,
            heading_res=heading_res,
            size_logits=size_logits,
            size_res=size_res,
            class_logits=class_logits,
            features=g,
        )
