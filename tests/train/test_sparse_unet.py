"""The gather-based sparse convolutions equal dense 3D convolutions on the occupied voxels,
and the torch scatter-mean equals the runtime's numpy one."""

from __future__ import annotations

import itertools

import numpy as np
import torch
import torch.nn.functional as Fn

from runtime.voxelize import build_unet_maps
from runtime.voxelize import scatter_mean as np_scatter_mean
from train.sparse_unet import GatherConv, UpConv, scatter_mean

torch.manual_seed(0)


def _random_voxels(rng: np.random.Generator, n: int = 300, extent: int = 10) -> np.ndarray:
    coords = rng.integers(0, extent, (n, 3))
    return np.unique(coords, axis=0).astype(np.int32)


def _dense(coords: np.ndarray, feats: torch.Tensor, extent: int) -> torch.Tensor:
    grid = torch.zeros(1, feats.shape[1], extent, extent, extent, dtype=feats.dtype)
    c = torch.from_numpy(coords.astype(np.int64))
    grid[0, :, c[:, 0], c[:, 1], c[:, 2]] = feats.T
    return grid


def test_gather_conv_equals_dense_conv3d_on_occupied_voxels():
    rng = np.random.default_rng(0)
    extent = 10
    coords = _random_voxels(rng, extent=extent)
    maps = build_unet_maps(coords, 1)
    cin, cout = 5, 7
    x = torch.randn(len(coords), cin, dtype=torch.float64)
    conv = GatherConv(cin, cout, 27).double()
    sparse = conv(x, torch.from_numpy(maps.levels[0].neighbours))
    # the same weights as a dense 3x3x3 kernel: tap j has offset NEIGHBOUR_OFFSETS[j]
    w = conv.weight.detach().reshape(27, cin, cout)
    kernel = torch.zeros(cout, cin, 3, 3, 3, dtype=torch.float64)
    for j, (dx, dy, dz) in enumerate(itertools.product((-1, 0, 1), repeat=3)):
        kernel[:, :, dx + 1, dy + 1, dz + 1] = w[j].T
    dense = Fn.conv3d(_dense(coords, x, extent), kernel, padding=1)[0]
    c = torch.from_numpy(coords.astype(np.int64))
    expected = dense[:, c[:, 0], c[:, 1], c[:, 2]].T
    np.testing.assert_allclose(sparse.detach().numpy(), expected.numpy(), rtol=1e-10, atol=1e-10)


def test_down_conv_equals_dense_stride2_conv():
    rng = np.random.default_rng(1)
    extent = 12
    coords = _random_voxels(rng, n=400, extent=extent)
    maps = build_unet_maps(coords, 2)
    cin, cout = 4, 6
    x = torch.randn(len(coords), cin, dtype=torch.float64)
    conv = GatherConv(cin, cout, 8).double()
    sparse = conv(x, torch.from_numpy(maps.transitions[0].down))
    w = conv.weight.detach().reshape(8, cin, cout)
    kernel = torch.zeros(cout, cin, 2, 2, 2, dtype=torch.float64)
    for j, (dx, dy, dz) in enumerate(itertools.product((0, 1), repeat=3)):
        kernel[:, :, dx, dy, dz] = w[j].T
    dense = Fn.conv3d(_dense(coords, x, extent), kernel, stride=2)[0]
    cc = torch.from_numpy(maps.levels[1].coords.astype(np.int64))
    expected = dense[:, cc[:, 0], cc[:, 1], cc[:, 2]].T
    np.testing.assert_allclose(sparse.detach().numpy(), expected.numpy(), rtol=1e-10, atol=1e-10)


def test_up_conv_equals_dense_transposed_conv_on_fine_voxels():
    rng = np.random.default_rng(2)
    extent = 12
    coords = _random_voxels(rng, n=400, extent=extent)
    maps = build_unet_maps(coords, 2)
    coarse = maps.levels[1].coords
    cin, cout = 4, 3
    x = torch.randn(len(coarse), cin, dtype=torch.float64)
    up = UpConv(cin, cout).double()
    t = maps.transitions[0]
    sparse = up(x, torch.from_numpy(t.up_parent * 8 + t.up_offset))
    w = up.weight.detach().reshape(cin, 8, cout)
    kernel = torch.zeros(cin, cout, 2, 2, 2, dtype=torch.float64)
    for j, (dx, dy, dz) in enumerate(itertools.product((0, 1), repeat=3)):
        kernel[:, :, dx, dy, dz] = w[:, j, :]
    dense = Fn.conv_transpose3d(_dense(coarse, x, extent // 2), kernel, stride=2)[0]
    c = torch.from_numpy(coords.astype(np.int64))
    expected = dense[:, c[:, 0], c[:, 1], c[:, 2]].T
    np.testing.assert_allclose(sparse.detach().numpy(), expected.numpy(), rtol=1e-10, atol=1e-10)


def test_torch_scatter_mean_equals_runtime_scatter_mean():
    rng = np.random.default_rng(3)
    values = rng.normal(size=(500, 6))
    index = rng.integers(0, 40, 500)
    index[:3] = 39  # make sure the last target is hit; target 0..39, some may be empty
    expected = np_scatter_mean(values, index, 45)
    got = scatter_mean(torch.from_numpy(values), torch.from_numpy(index), 45).numpy()
    np.testing.assert_allclose(got, expected, rtol=1e-12, atol=1e-12)
    assert np.all(got[40:] == 0)
