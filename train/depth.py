"""Monocular depth (paper Sec. 3.1): a compact CNN encoder, DORN-style ordinal regression over
linearly spaced bins at 1/4 resolution, and the conditional depth residual ``D' = Convs(D, F)``.

The encoder's 1/4-resolution feature map F is the backbone feature the points sample later.
"""

from __future__ import annotations

import torch
import torch.nn.functional as Fn
from torch import nn

from train.config import ModelConfig

# ImageNet statistics are as good a fixed normalisation as any for RGB in [0, 1].
_MEAN = (0.485, 0.456, 0.406)
_STD = (0.229, 0.224, 0.225)


def conv_bn(cin: int, cout: int, stride: int = 1, dilation: int = 1) -> nn.Sequential:
    return nn.Sequential(
        nn.Conv2d(cin, cout, 3, stride, padding=dilation, dilation=dilation, bias=False),
        nn.BatchNorm2d(cout),
        nn.ReLU(inplace=True),
    )


class Normalize(nn.Module):
    """RGB in [0, 1] to zero-mean unit-variance channels."""

    def __init__(self) -> None:
        super().__init__()
        self.register_buffer("mean", torch.tensor(_MEAN).view(1, 3, 1, 1))
        self.register_buffer("std", torch.tensor(_STD).view(1, 3, 1, 1))

    def forward(self, image: torch.Tensor) -> torch.Tensor:
        return (image - self.mean) / self.std


class ImageEncoder(nn.Module):
    """A four-level conv encoder with a top-down path back to 1/4 resolution.

    forward(image (F, 3, H, W) in [0, 1]) -> features (F, C, H/4, W/4)
    """

    def __init__(self, cfg: ModelConfig) -> None:
        super().__init__()
        c1, c2, c3, c4 = cfg.encoder_channels
        c = cfg.feature_channels
        self.norm = Normalize()
        self.stem = nn.Sequential(conv_bn(3, c1, 2), conv_bn(c1, c1))  # 1/2
        self.layer1 = nn.Sequential(conv_bn(c1, c2, 2), conv_bn(c2, c2))  # 1/4
        self.layer2 = nn.Sequential(conv_bn(c2, c3, 2), conv_bn(c3, c3))  # 1/8
        self.layer3 = nn.Sequential(conv_bn(c3, c4, 2), conv_bn(c4, c4, dilation=2))  # 1/16
        self.lat3 = nn.Conv2d(c4, c, 1)
        self.lat2 = nn.Conv2d(c3, c, 1)
        self.lat1 = nn.Conv2d(c2, c, 1)
        self.fuse2 = conv_bn(c, c)
        self.fuse1 = conv_bn(c, c)

    def forward(self, image: torch.Tensor) -> torch.Tensor:
        x = self.stem(self.norm(image))
        f1 = self.layer1(x)  # (F, c2, H/4, W/4)
        f2 = self.layer2(f1)  # (F, c3, H/8, W/8)
        f3 = self.layer3(f2)  # (F, c4, H/16, W/16)
        p = self.lat3(f3)
        p = self.fuse2(Fn.interpolate(p, size=f2.shape[-2:], mode="nearest") + self.lat2(f2))
        p = self.fuse1(Fn.interpolate(p, size=f1.shape[-2:], mode="nearest") + self.lat1(f1))
        return p  # (F, C, H/4, W/4)


class DepthHead(nn.Module):
    """Ordinal regression over ``depth_bins`` linear bins, then the conditional residual.

    forward(features (F, C, h, w)) -> (depth (F, 1, h, w) metres, ordinal logits (F, K-1, h, w),
    coarse depth D (F, 1, h, w)). Logit k says "depth lies beyond edge k+1".
    """

    def __init__(self, cfg: ModelConfig) -> None:
        super().__init__()
        c = cfg.feature_channels
        k = cfg.depth_bins
        self.ordinal = nn.Sequential(conv_bn(c, c), nn.Conv2d(c, k - 1, 1))
        self.residual = nn.Sequential(conv_bn(c + 1, c), conv_bn(c, c), nn.Conv2d(c, 1, 3, 1, 1))
        edges = torch.linspace(cfg.depth_min, cfg.depth_max, k + 1)
        self.register_buffer("edges", edges)
        self.bin_width = float(edges[1] - edges[0])
        self.depth_min = cfg.depth_min
        self.depth_max = cfg.depth_max

    def forward(self, features: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        logits = self.ordinal(features)  # (F, K-1, h, w)
        # DORN decoding: the bin index is the count of thresholds passed; D its bin centre.
        level = (logits > 0).to(features.dtype).sum(dim=1, keepdim=True)  # (F, 1, h, w)
        coarse = self.depth_min + (level + 0.5) * self.bin_width
        scaled = (coarse - self.depth_min) / (self.depth_max - self.depth_min)
        res = self.residual(torch.cat([features, scaled], dim=1)) * self.bin_width
        depth = torch.clamp(coarse + res, self.depth_min, self.depth_max)
        return depth, logits, coarse

    def ordinal_targets(self, depth_gt: torch.Tensor) -> torch.Tensor:
        """(F, 1, h, w) metres -> (F, K-1, h, w) float 0/1: beyond each inner edge."""
        inner = self.edges[1:-1].view(1, -1, 1, 1)
        return (depth_gt > inner).to(depth_gt.dtype)


def depth_loss(
    head: DepthHead,
    depth: torch.Tensor,
    logits: torch.Tensor,
    depth_gt: torch.Tensor,
    log_weight: float = 0.0,
) -> tuple[torch.Tensor, dict[str, float]]:
    """The paper's Eq. 2: ``L_ordinal + |D + D' - D*|`` over valid ground-truth pixels, plus
    ``log_weight`` times ``|log(D + D') - log(D*)|``, a relative error that weighs near
    pixels as much as far ones (the L1 in metres weighs far ones; AbsRel weighs near ones).

    depth, depth_gt: (F, 1, h, w) metres (0 in depth_gt = no measurement);
    logits: (F, K-1, h, w). Returns the loss and its parts for logging.
    """
    valid = depth_gt > 0  # (F, 1, h, w)
    n = valid.sum().clamp(min=1)
    target = head.ordinal_targets(depth_gt)
    bce = Fn.binary_cross_entropy_with_logits(logits, target, reduction="none")
    ordinal = (bce.sum(dim=1, keepdim=True) * valid).sum() / n
    l1 = ((depth - depth_gt).abs() * valid).sum() / n
    loss = ordinal + l1
    parts = {"ordinal": float(ordinal.detach()), "depth_l1": float(l1.detach())}
    if log_weight > 0:
        safe = torch.where(valid, depth_gt, torch.ones_like(depth_gt))
        log_l1 = ((torch.log(depth.clamp(min=1e-3)) - torch.log(safe)).abs() * valid).sum() / n
        loss = loss + log_weight * log_l1
        parts["depth_log_l1"] = float(log_l1.detach())
    return loss, parts


def feature_drift(features: torch.Tensor, reference: torch.Tensor) -> torch.Tensor:
    """How far ``features`` moved from ``reference`` (both (F, C, h, w)): the mean squared
    difference over the reference's mean square, so 0.01 is a drift of a tenth of the
    features' RMS."""
    return ((features - reference) ** 2).mean() / (reference ** 2).mean().clamp(min=1e-12)
