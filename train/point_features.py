"""Multi-view feature aggregation (paper Sec. 3.2): project every scattered point into every
frame, bilinear-sample the feature maps, and take the masked mean and variance over the views
that see it (the paper's two formulas). The PointPainting class maps ride along as extra
channels. With the surface filter on, the aggregated feature is weighted by its score.
"""

from __future__ import annotations

import torch
import torch.nn.functional as Fn
from torch import nn

from train.config import ModelConfig
from train.surface_filter import SurfaceFilter

MIN_Z = 0.1  # metres in front of the camera for a projection to count


def project(
    points: torch.Tensor, intrinsics: torch.Tensor, world_to_camera: torch.Tensor,
    size: tuple[int, int] | torch.Tensor,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Project world points into F frames.

    points: (P, 3) world, metres; intrinsics: (F, 3, 3) at the maps' resolution;
    world_to_camera: (F, 4, 4); size: (width, height) of the maps.
    Returns grid (F, P, 2) in grid_sample's [-1, 1] coordinates (align_corners=False, so pixel
    u covers [u, u+1)) and valid (F, P) bool: in front of the camera and inside the image.
    """
    R = world_to_camera[:, :3, :3]  # (F, 3, 3)
    t = world_to_camera[:, :3, 3]  # (F, 3)
    cam = torch.einsum("fij,pj->fpi", R, points) + t.unsqueeze(1)  # (F, P, 3)
    z = cam[..., 2]
    zs = torch.clamp(z, min=MIN_Z)
    u = intrinsics[:, 0, 0].unsqueeze(1) * cam[..., 0] / zs + intrinsics[:, 0, 2].unsqueeze(1)
    v = intrinsics[:, 1, 1].unsqueeze(1) * cam[..., 1] / zs + intrinsics[:, 1, 2].unsqueeze(1)
    w, h = size[0], size[1]
    valid = (z > MIN_Z) & (u >= 0) & (u < w) & (v >= 0) & (v < h)
    grid = torch.stack([2.0 * u / w - 1.0, 2.0 * v / h - 1.0], dim=2)  # (F, P, 2)
    return grid, valid


def sample_views(maps: torch.Tensor, grid: torch.Tensor) -> torch.Tensor:
    """Bilinear samples of (F, C, h, w) maps at grid (F, P, 2) -> (P, F, C)."""
    out = Fn.grid_sample(maps, grid.unsqueeze(1), mode="bilinear", padding_mode="border",
                         align_corners=False)  # (F, C, 1, P)
    return out.squeeze(2).permute(2, 0, 1)


def masked_mean_var(
    samples: torch.Tensor, mask: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """The paper's aggregation: mean and variance over valid views.

    samples: (P, F, C); mask: (P, F) float 0/1. Returns mean (P, C), variance (P, C) and
    the view count (P,). A point no view sees gets zeros.
    """
    m = mask.unsqueeze(2)  # (P, F, 1)
    count = mask.sum(dim=1)  # (P,)
    denom = count.clamp(min=1.0).unsqueeze(1)  # (P, 1)
    mean = (samples * m).sum(dim=1) / denom
    var = (((samples - mean.unsqueeze(1)) ** 2) * m).sum(dim=1) / denom
    return mean, var, count


class PointFeatureNet(nn.Module):
    """The point-feature stage: aggregation, surface filter and soft weighting.

    forward(points (P, 3), features (F, C, h, w), class_maps (F, N, h, w),
            surface_features (F, Cs, h, w), intrinsics (F, 3, 3) at map resolution,
            world_to_camera (F, 4, 4), knn (P, K) int64, view_mask (P, F) float or None)
      -> point features (P, D) with D = cfg.point_channels, surface logit (P,)

    view_mask restricts the views a point may use (the no-multi-view ablation passes a
    one-hot mask of each point's source frame); None uses every view.
    """

    def __init__(self, cfg: ModelConfig) -> None:
        super().__init__()
        self.use_filter = cfg.surface_filter
        self.filter = SurfaceFilter(cfg) if cfg.surface_filter else None

    def forward(
        self,
        points: torch.Tensor,
        features: torch.Tensor,
        class_maps: torch.Tensor,
        surface_features: torch.Tensor,
        intrinsics: torch.Tensor,
        world_to_camera: torch.Tensor,
        knn: torch.Tensor,
        view_mask: torch.Tensor | None = None,
    ) -> tuple[torch.Tensor, torch.Tensor]:
        num_frames = features.shape[0]
        size = (features.shape[3], features.shape[2])
        grid, valid = project(points, intrinsics, world_to_camera, size)
        mask = valid.transpose(0, 1).to(points.dtype)  # (P, F)
        if view_mask is not None:
            mask = mask * view_mask
        frac = (mask.sum(dim=1, keepdim=True) / num_frames)  # (P, 1)
        maps = torch.cat([features, class_maps], dim=1)  # (F, C + N, h, w)
        mean, var, _ = masked_mean_var(sample_views(maps, grid), mask)
        point_feats = torch.cat([mean, var, frac], dim=1)  # (P, D)
        if self.filter is None:
            return point_feats, torch.full_like(points[:, 0], 20.0)
        s_mean, s_var, _ = masked_mean_var(sample_views(surface_features, grid), mask)
        logit = self.filter(torch.cat([s_mean, s_var, frac], dim=1), points, knn)  # (P,)
        return point_feats * torch.sigmoid(logit).unsqueeze(1), logit
