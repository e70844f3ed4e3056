"""Multi-view aggregation: projection, bilinear sampling at the pairs in view and the mean /
variance over them equal a direct computation over the views that see each point."""

from __future__ import annotations

import numpy as np
import torch
import torch.nn.functional as Fn

from train.config import ModelConfig
from train.point_features import PointFeatureNet, pair_mean_var, project, sample_pairs, view_pairs


def _camera(yaw: float, t) -> np.ndarray:
    c, s = np.cos(yaw), np.sin(yaw)
    T = np.eye(4)
    T[:3, :3] = np.stack([[s, -c, 0.0], [0.0, 0.0, -1.0], [c, s, 0.0]], axis=1)
    T[:3, 3] = t
    return T


def _bilinear(img: np.ndarray, u: float, v: float) -> np.ndarray:
    """Direct bilinear sample of (C, h, w) at continuous pixel (u, v), pixel i covering
    [i, i+1), border clamped."""
    C, h, w = img.shape
    x, y = u - 0.5, v - 0.5
    x0, y0 = int(np.floor(x)), int(np.floor(y))
    out = np.zeros(C)
    for dx in (0, 1):
        for dy in (0, 1):
            wx = 1 - abs(x - (x0 + dx))
            wy = 1 - abs(y - (y0 + dy))
            xi = min(max(x0 + dx, 0), w - 1)
            yi = min(max(y0 + dy, 0), h - 1)
            out += wx * wy * img[:, yi, xi]
    return out


def test_mean_and_variance_over_pairs_equal_direct_computation():
    rng = np.random.default_rng(0)
    samples = rng.normal(size=(50, 6, 4))
    mask = (rng.random((50, 6)) < 0.6).astype(np.float64)
    mask[0] = 0  # a point no view sees
    point, view = np.nonzero(mask)
    count = torch.from_numpy(mask.sum(1).astype(np.int64))
    mean, var = pair_mean_var(torch.from_numpy(samples[point, view]), torch.from_numpy(point),
                              count)
    for p in range(50):
        views = samples[p][mask[p] > 0]
        if len(views) == 0:
            np.testing.assert_array_equal(mean[p].numpy(), 0)
            np.testing.assert_array_equal(var[p].numpy(), 0)
            continue
        np.testing.assert_allclose(mean[p].numpy(), views.mean(0), rtol=1e-12, atol=1e-12)
        np.testing.assert_allclose(var[p].numpy(), views.var(0), rtol=1e-10, atol=1e-12)
        assert count[p] == len(views)


def test_pair_sampling_equals_grid_sample_with_border_padding():
    rng = np.random.default_rng(3)
    maps = torch.from_numpy(rng.normal(size=(3, 5, 7, 9)))
    # inside, on the edges and beyond them (clamped to the border)
    grid = torch.from_numpy(rng.uniform(-1.3, 1.3, size=(3, 40, 2)))
    grid[:, :4] = torch.tensor([[-1.0, -1.0], [1.0, 1.0], [-1.0, 1.0], [1.0, -1.0]],
                               dtype=grid.dtype)
    mask = torch.from_numpy((rng.random((40, 3)) < 0.7).astype(np.float64))
    frame, point, pair_grid = view_pairs(grid, mask)
    assert torch.all(mask[point, frame] == 1) and len(point) == int(mask.sum())
    assert torch.all(point[1:] >= point[:-1])  # grouped by point, as segment_sum needs
    got = sample_pairs(maps, frame, pair_grid)
    ref = Fn.grid_sample(maps, grid.unsqueeze(1), mode="bilinear", padding_mode="border",
                         align_corners=False).squeeze(2)  # (F, C, P)
    np.testing.assert_allclose(got.numpy(), ref[frame, :, point].numpy(), atol=1e-12)


def test_projection_and_sampling_equal_direct_pinhole_and_bilinear():
    rng = np.random.default_rng(1)
    h, w = 12, 16
    K = np.array([[14.0, 0, 8.0], [0, 14.0, 6.0], [0, 0, 1]])
    poses = np.stack([_camera(0.0, (0, 0, 1)), _camera(0.4, (0.2, -0.3, 1.1))])
    w2c = np.linalg.inv(poses)
    points = np.concatenate([rng.uniform([1.5, -1, 0], [3, 1, 2], (40, 3)),
                             [[-2.0, 0.0, 1.0]]])  # the last is behind both cameras
    maps = rng.normal(size=(2, 3, h, w))
    grid, valid = project(torch.from_numpy(points), torch.from_numpy(np.stack([K, K])),
                          torch.from_numpy(w2c), (w, h))
    frame, point, pair_grid = view_pairs(grid, valid.transpose(0, 1).double())
    got = np.full((len(points), 2, 3), np.nan)
    got[point.numpy(), frame.numpy()] = sample_pairs(torch.from_numpy(maps), frame,
                                                     pair_grid).numpy()
    for f in range(2):
        cam = points @ w2c[f, :3, :3].T + w2c[f, :3, 3]
        uvw = cam @ K.T
        u, v = uvw[:, 0] / uvw[:, 2], uvw[:, 1] / uvw[:, 2]
        expect_valid = (cam[:, 2] > 0.1) & (u >= 0) & (u < w) & (v >= 0) & (v < h)
        np.testing.assert_array_equal(valid[f].numpy(), expect_valid)
        for p in np.flatnonzero(expect_valid):
            np.testing.assert_allclose(got[p, f], _bilinear(maps[f], u[p], v[p]), atol=1e-9)
    assert not valid[:, -1].any()


def test_point_features_use_only_the_source_view_when_masked():
    cfg = ModelConfig(surface_filter=False, feature_channels=4)
    net = PointFeatureNet(cfg).double()
    rng = np.random.default_rng(2)
    h, w = 12, 16
    K = np.array([[14.0, 0, 8.0], [0, 14.0, 6.0], [0, 0, 1]])
    poses = np.stack([_camera(0.0, (0, 0, 1)), _camera(0.1, (0.0, 0.1, 1.0))])
    pts = torch.from_numpy(rng.uniform([2, -0.2, 0.8], [3, 0.2, 1.2], (10, 3)))
    feats = torch.from_numpy(rng.normal(size=(2, 4, h, w)))
    cmaps = torch.zeros(2, cfg.num_classes, h, w, dtype=torch.float64)
    args = (pts, feats, cmaps, torch.zeros(2, 16, h, w, dtype=torch.float64),
            torch.from_numpy(np.stack([K, K])), torch.from_numpy(np.linalg.inv(poses)),
            torch.zeros(10, 16, dtype=torch.int64))
    one = torch.zeros(10, 2, dtype=torch.float64)
    one[:, 0] = 1
    out, _ = net(*args, view_mask=one)
    c = 4 + cfg.num_classes
    var = out[:, c:2 * c]
    # a single view has no variance (to the rounding of the running sums' differences)
    assert torch.all(var.abs() < 1e-12)
    full, _ = net(*args)
    assert torch.any(full[:, c:2 * c] > 0)
