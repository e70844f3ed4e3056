"""Multi-view feature aggregation (paper Sec. 3.2): project every scattered point into every
frame, bilinear-sample the feature maps at the (frame, point) pairs in view, and take the mean
and variance over the views that see each point (the paper's two formulas). The PointPainting
class maps ride along as extra channels. With the surface filter on, the aggregated feature is
weighted by its score.
"""

from __future__ import annotations

import torch
from torch import nn

from runtime.visibility import MIN_Z  # metres in front of a camera for a projection to count
from train.config import ModelConfig
from train.rows import segment_sum
from train.surface_filter import SurfaceFilter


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


def view_pairs(grid: torch.Tensor, mask: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor,
                                                                 torch.Tensor]:
    """The (frame, point) pairs that count: frame (Q,) and point (Q,) int64, grouped by
    point (ascending), and their grid coordinates (Q, 2).

    grid: (F, P, 2) from ``project``; mask: (P, F) float 0/1. A point sees only a fifth to a
    third of the frames of a scan, so the sampling runs on these pairs instead of all F x P;
    grouped by point, their per-point sums are ``segment_sum``'s.
    """
    pairs = torch.nonzero(mask > 0)  # (Q, 2) [point, frame], row-major: grouped by point
    point, frame = pairs[:, 0], pairs[:, 1]
    return frame, point, grid[frame, point]


def sample_pairs(maps: torch.Tensor, frame: torch.Tensor, grid: torch.Tensor) -> torch.Tensor:
    """Bilinear samples of (F, C, h, w) maps for Q pairs -> (Q, C): frame (Q,) int64, grid
    (Q, 2) in [-1, 1] (align_corners=False, pixel u covers [u, u+1)), coordinates clamped to
    the border, as grid_sample(padding_mode="border") does.

    The four taps are gathered from the maps laid out as (F * h * w, C) rows, so no
    (frames x points x channels) tensor is formed.
    """
    num_frames, channels, h, w = maps.shape
    x = (((grid[:, 0] + 1.0) * w - 1.0) * 0.5).clamp(0.0, w - 1.0)
    y = (((grid[:, 1] + 1.0) * h - 1.0) * 0.5).clamp(0.0, h - 1.0)
    x0f, y0f = torch.floor(x), torch.floor(y)
    wx, wy = (x - x0f).unsqueeze(1), (y - y0f).unsqueeze(1)
    x0, y0 = x0f.to(torch.int64), y0f.to(torch.int64)
    x1, y1 = (x0 + 1).clamp(max=w - 1), (y0 + 1).clamp(max=h - 1)
    rows = maps.permute(0, 2, 3, 1).reshape(num_frames * h * w, channels)
    top = frame * (h * w) + y0 * w
    bottom = frame * (h * w) + y1 * w
    taps = torch.stack([top + x0, top + x1, bottom + x0, bottom + x1], dim=1)  # (Q, 4)
    weights = torch.cat([(1.0 - wx) * (1.0 - wy), wx * (1.0 - wy), (1.0 - wx) * wy, wx * wy],
                        dim=1)  # (Q, 4)
    # index_select (one Gather) and a batched (1 x 4) @ (4 x C) product: in onnxruntime a
    # 2-D index becomes a GatherND and the broadcast multiply a slow path, 3x the time
    gathered = torch.index_select(rows, 0, taps.reshape(-1)).reshape(-1, 4, channels)
    return torch.matmul(weights.unsqueeze(1), gathered).squeeze(1)


def pair_mean_var(
    samples: torch.Tensor, point: torch.Tensor, views: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor]:
    """The paper's aggregation: mean and variance over the views that see each point.

    samples: (Q, C) of the pairs, grouped by point as ``view_pairs`` gives them; point: (Q,)
    int64 the pair's point; views: (P,) int64 pairs per point. Returns mean (P, C) and
    variance (P, C); a point no view sees gets zeros.
    """
    denom = views.clamp(min=1).to(samples.dtype).unsqueeze(1)  # (P, 1)
    mean = segment_sum(samples, views) / denom
    diff = samples - mean[point]
    var = segment_sum(diff * diff, views) / denom
    return mean, var


class PointFeatureNet(nn.Module):
    """The point-feature stage: aggregation, surface filter and soft weighting.

    forward(points (P, 3), features (F, C, h, w), class_maps (F, N, h, w),
            surface_features (F, Cs, h, w), intrinsics (F, 3, 3) at map resolution,
            world_to_camera (F, 4, 4), knn (P, K) int64, view_mask (P, F) float or None)
      -> point features (P, D) with D = cfg.point_channels, surface logit (P,)

    view_mask restricts the views a point may use: the glue's occlusion test
    (``runtime.visibility``, ``cfg.visibility`` > 0) passes the frames that see each point,
    the no-multi-view ablation a one-hot mask of each point's source frame; None uses every
    view the point projects into.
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
        views = (mask > 0).sum(dim=1)  # (P,) int64
        frac = (views.to(points.dtype) / num_frames).unsqueeze(1)  # (P, 1)
        frame, point, pair_grid = view_pairs(grid, mask)
        channels = features.shape[1] + class_maps.shape[1]
        # one gather serves the aggregation and the surface filter: (F, C + N [+ Cs], h, w)
        surface = [surface_features] if self.filter is not None else []
        maps = torch.cat([features, class_maps, *surface], dim=1)
        mean, var = pair_mean_var(sample_pairs(maps, frame, pair_grid), point, views)
        point_feats = torch.cat([mean[:, :channels], var[:, :channels], frac], dim=1)  # (P, D)
        if self.filter is None:
            return point_feats, torch.full_like(points[:, 0], 20.0)
        surface = torch.cat([mean[:, channels:], var[:, channels:], frac], dim=1)
        logit = self.filter(surface, points, knn)  # (P,)
        return point_feats * torch.sigmoid(logit).unsqueeze(1), logit
