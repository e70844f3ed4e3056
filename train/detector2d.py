"""The bundle's 2D detector (``detector2d``): an anchor-free head on the image stage's encoder.

When a scene comes without 2D boxes, the runtime runs this head on the keyframes the image
encoder has already encoded, and its boxes feed the box mode (scattering inside boxes, class
maps, the multi-view refinement). It is TTFNet-like (CenterNet's class heatmaps, each object
a Gaussian at its box centre shaped like the box, and at every cell under the Gaussian the
distances to the box's four sides, trained with a GIoU loss), over two inputs:

- the encoder's 1/4-resolution features ``F`` (frozen: they also serve depth and the points);
- the image itself through a small stem of its own, since the encoder's features were trained
  for depth and for points that the 2D boxes already labelled, and carry little of the class.

A small pyramid (1/4, 1/8, 1/16) gives the head the reach of whole objects. The glue takes
the 3x3 peaks of the heatmap and the boxes of their cells (``runtime.boxes2d.decode_boxes2d``).

    forward(images (F, 3, H, W) in [0, 1], features (F, C, H/4, W/4))
        -> heatmap (F, NC, H/4, W/4) in [0, 1];
           boxes (F, 4, H/4, W/4) ``[x0, y0, x1, y1]`` network pixels of each cell's box
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import asdict, dataclass, field
from typing import Any

import numpy as np
import torch
import torch.nn.functional as Fn
from torch import nn

from train.depth import Normalize, conv_bn

PRIOR = 0.01  # initial heatmap probability (focal-loss init)


@dataclass(frozen=True)
class Detector2DConfig:
    """The head's shape. feature_channels: the encoder's C; stride: its feature stride;
    channels: (image stem, 1/4, 1/8, 1/16) widths; gauss_alpha: TTFNet's alpha (the Gaussian's
    sigma is alpha * side / 6); image_size: (W, H) network input."""

    num_classes: int = 9
    feature_channels: int = 32
    stride: int = 4
    image_size: tuple[int, int] = (160, 120)
    channels: tuple[int, int, int, int] = (16, 32, 64, 96)
    gauss_alpha: float = 0.54

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> Detector2DConfig:
        known = {k: v for k, v in data.items() if k in cls.__dataclass_fields__}
        for key in ("image_size", "channels"):
            if key in known:
                known[key] = tuple(int(v) for v in known[key])
        return cls(**known)

    @property
    def feature_size(self) -> tuple[int, int]:
        return self.image_size[0] // self.stride, self.image_size[1] // self.stride


class Detector2DHead(nn.Module):
    """See the module docstring. The pyramid is U-Net-like: down by strided convs, back up by
    nearest upsampling plus a lateral 1x1 conv."""

    def __init__(self, cfg: Detector2DConfig) -> None:
        super().__init__()
        self.cfg = cfg
        ci, c1, c2, c3 = cfg.channels
        self.norm = Normalize()
        self.stem = nn.Sequential(conv_bn(3, ci, 2), conv_bn(ci, ci, 2))  # 1/4
        self.fuse = conv_bn(cfg.feature_channels + ci, c1)  # 1/4
        self.down1 = nn.Sequential(conv_bn(c1, c2, 2), conv_bn(c2, c2))  # 1/8
        self.down2 = nn.Sequential(conv_bn(c2, c3, 2), conv_bn(c3, c3, dilation=2))  # 1/16
        self.lat2 = nn.Conv2d(c3, c2, 1)
        self.up1 = conv_bn(c2, c2)
        self.lat1 = nn.Conv2d(c2, c1, 1)
        self.up0 = conv_bn(c1, c1)
        self.shared = conv_bn(c1, c1)
        self.heat = nn.Conv2d(c1, cfg.num_classes, 1)
        self.ltrb = nn.Conv2d(c1, 4, 1)
        nn.init.constant_(self.heat.bias, -math.log((1 - PRIOR) / PRIOR))
        nn.init.zeros_(self.ltrb.weight)
        nn.init.constant_(self.ltrb.bias, math.log(4.0))  # 4 cells = 16 px each side at start

    def logits(self, images: torch.Tensor, features: torch.Tensor
               ) -> tuple[torch.Tensor, torch.Tensor]:
        """Raw outputs: heatmap logits (F, NC, h, w) and log side distances (F, 4, h, w) in
        feature cells."""
        x = self.stem(self.norm(images))  # (F, ci, h, w)
        p0 = self.fuse(torch.cat([features, x], dim=1))  # (F, c1, h, w)
        p1 = self.down1(p0)  # (F, c2, h/2, w/2)
        p2 = self.down2(p1)  # (F, c3, h/4, w/4)
        u1 = self.up1(Fn.interpolate(self.lat2(p2), size=p1.shape[-2:], mode="nearest") + p1)
        u0 = self.up0(Fn.interpolate(self.lat1(u1), size=p0.shape[-2:], mode="nearest") + p0)
        s = self.shared(u0)
        return self.heat(s), self.ltrb(s).clamp(-6.0, 6.0)

    def decode(self, heat_logits: torch.Tensor, log_ltrb: torch.Tensor
               ) -> tuple[torch.Tensor, torch.Tensor]:
        """The class heatmap in [0, 1] and each cell's box in network pixels (the graph's
        outputs). Its peaks are found in the glue (``runtime.boxes2d.heatmap_peaks``): a
        3x3 maximum is a discrete decision that two backends may take differently on
        near-ties, so the graph stays continuous."""
        return torch.sigmoid(heat_logits), cell_boxes(log_ltrb, self.cfg.stride)

    def forward(self, images: torch.Tensor, features: torch.Tensor
                ) -> tuple[torch.Tensor, torch.Tensor]:
        return self.decode(*self.logits(images, features))


def cell_boxes(log_ltrb: torch.Tensor, stride: int) -> torch.Tensor:
    """(F, 4, h, w) log distances in cells from each cell's centre to the box's left, top,
    right and bottom sides -> (F, 4, h, w) ``[x0, y0, x1, y1]`` network pixels."""
    _, _, h, w = log_ltrb.shape
    d = torch.exp(log_ltrb) * stride  # (F, 4, h, w) pixels
    cx = (torch.arange(w, dtype=d.dtype, device=d.device) + 0.5) * stride
    cy = (torch.arange(h, dtype=d.dtype, device=d.device) + 0.5) * stride
    cx = cx.view(1, w).expand(h, w)
    cy = cy.view(h, 1).expand(h, w)
    return torch.stack([cx - d[:, 0], cy - d[:, 1], cx + d[:, 2], cy + d[:, 3]], dim=1)


@dataclass(frozen=True)
class Targets2D:
    """Training targets of one frame at feature resolution (h, w).

    heat: (NC, h, w) float32 in [0, 1], Gaussian peaks; boxes: (4, h, w) float32 network pixels
    of the box each cell regresses; weight: (h, w) float32, the box loss's weight (the
    Gaussian's value at the cell, 0 outside every box)."""

    heat: np.ndarray
    boxes: np.ndarray
    weight: np.ndarray
    num_objects: int = field(default=0)


def make_targets(boxes: np.ndarray, labels: np.ndarray, cfg: Detector2DConfig,
                 min_side: float = 2.0) -> Targets2D:
    """TTFNet targets for one frame.

    boxes: (M, 4) float ``[x0, y0, x1, y1]`` network pixels; labels: (M,) class ids. Boxes
    with a side under ``min_side`` pixels are left out. Where boxes overlap, the smaller box
    owns the cell's regression (it is painted last).
    """
    w, h = cfg.feature_size
    s = cfg.stride
    heat = np.zeros((cfg.num_classes, h, w), np.float32)
    reg = np.zeros((4, h, w), np.float32)
    weight = np.zeros((h, w), np.float32)
    b = np.asarray(boxes, np.float64).reshape(-1, 4)
    lab = np.asarray(labels, np.int64).reshape(-1)
    side_w, side_h = b[:, 2] - b[:, 0], b[:, 3] - b[:, 1]
    ok = (side_w >= min_side) & (side_h >= min_side)
    b, lab, side_w, side_h = b[ok], lab[ok], side_w[ok], side_h[ok]
    order = np.argsort(-(side_w * side_h), kind="stable")  # large first, small painted last
    u = (np.arange(w) + 0.5) * s  # cell centres, pixels
    v = (np.arange(h) + 0.5) * s
    for i in order:
        x0, y0, x1, y1 = b[i]
        cx, cy = (x0 + x1) / 2, (y0 + y1) / 2
        # the peak sits on the centre's own cell, as the decoding reads it
        pu = min(int(cx // s), w - 1)
        pv = min(int(cy // s), h - 1)
        sx = max(cfg.gauss_alpha * side_w[i] / 6, 0.5 * s)
        sy = max(cfg.gauss_alpha * side_h[i] / 6, 0.5 * s)
        gx = np.exp(-((u - u[pu]) ** 2) / (2 * sx * sx))  # (w,)
        gy = np.exp(-((v - v[pv]) ** 2) / (2 * sy * sy))  # (h,)
        g = (gy[:, None] * gx[None, :]).astype(np.float32)  # (h, w), 1 at the peak cell
        np.maximum(heat[lab[i]], g, out=heat[lab[i]])
        inside = ((u[None, :] > x0) & (u[None, :] < x1) & (v[:, None] > y0) & (v[:, None] < y1))
        inside[pv, pu] = True
        cell = inside & (g > 0.01)
        reg[:, cell] = np.array([x0, y0, x1, y1], np.float32)[:, None]
        weight[cell] = g[cell]
    return Targets2D(heat=heat, boxes=reg, weight=weight, num_objects=int(len(order)))


def focal_heatmap_loss(logits: torch.Tensor, target: torch.Tensor, num_objects: torch.Tensor
                       ) -> torch.Tensor:
    """CenterNet's penalty-reduced focal loss (alpha 2, beta 4), over the objects' count."""
    p = torch.sigmoid(logits).clamp(1e-4, 1 - 1e-4)
    pos = target >= 1.0 - 1e-4
    pos_loss = -torch.log(p) * (1 - p) ** 2 * pos
    neg_loss = -torch.log(1 - p) * p ** 2 * (1 - target) ** 4 * (~pos)
    return (pos_loss.sum() + neg_loss.sum()) / num_objects.clamp(min=1)


def giou_loss(pred: torch.Tensor, target: torch.Tensor, weight: torch.Tensor) -> torch.Tensor:
    """Weighted mean of 1 - GIoU. pred, target: (F, 4, h, w) ``[x0, y0, x1, y1]``; weight:
    (F, h, w), 0 where a cell regresses nothing."""
    px0, py0, px1, py1 = pred.unbind(1)
    tx0, ty0, tx1, ty1 = target.unbind(1)
    area_p = (px1 - px0).clamp(min=0) * (py1 - py0).clamp(min=0)
    area_t = (tx1 - tx0).clamp(min=0) * (ty1 - ty0).clamp(min=0)
    iw = (torch.minimum(px1, tx1) - torch.maximum(px0, tx0)).clamp(min=0)
    ih = (torch.minimum(py1, ty1) - torch.maximum(py0, ty0)).clamp(min=0)
    inter = iw * ih
    union = (area_p + area_t - inter).clamp(min=1e-6)
    ew = torch.maximum(px1, tx1) - torch.minimum(px0, tx0)
    eh = torch.maximum(py1, ty1) - torch.minimum(py0, ty0)
    enclose = (ew * eh).clamp(min=1e-6)
    giou = inter / union - (enclose - union) / enclose
    return ((1 - giou) * weight).sum() / weight.sum().clamp(min=1e-6)


def detector2d_loss(head: Detector2DHead, images: torch.Tensor, features: torch.Tensor,
                    heat: torch.Tensor, boxes: torch.Tensor, weight: torch.Tensor,
                    num_objects: torch.Tensor, box_weight: float = 5.0
                    ) -> tuple[torch.Tensor, dict[str, float]]:
    """The head's training loss on a batch of frames (targets as :func:`make_targets`,
    stacked): focal heatmap loss + ``box_weight`` * GIoU."""
    heat_logits, log_ltrb = head.logits(images, features)
    lh = focal_heatmap_loss(heat_logits, heat, num_objects)
    lb = giou_loss(cell_boxes(log_ltrb, head.cfg.stride), boxes, weight)
    return lh + box_weight * lb, {"heat": float(lh.detach()), "giou": float(lb.detach())}


def count_parameters(module: nn.Module) -> int:
    return sum(int(p.numel()) for p in module.parameters())


def stack_targets(targets: Sequence[Targets2D]) -> dict[str, np.ndarray]:
    """Per-frame targets stacked into batch arrays."""
    return {
        "heat": np.stack([t.heat for t in targets]),
        "boxes": np.stack([t.boxes for t in targets]),
        "weight": np.stack([t.weight for t in targets]),
        "num_objects": np.array(sum(t.num_objects for t in targets), np.float32),
    }
