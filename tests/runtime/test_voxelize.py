"""Voxelisation, the sparse U-Net rulebook (neighbour / down / up maps) and scatter_mean."""

from __future__ import annotations

import itertools

import numpy as np
import pytest
from scipy import ndimage

from runtime.reference import voxel_maps_reference
from runtime.voxelize import (
    CHILD_OFFSETS,
    NEIGHBOUR_OFFSETS,
    UNetMaps,
    Voxels,
    build_unet_maps,
    scatter_mean,
    voxelize,
)


def _random_coords(n, extent, seed=0, low=None):
    rng = np.random.default_rng(seed)
    low = -extent if low is None else low
    c = rng.integers(low, extent, size=(n, 3))
    return np.unique(c, axis=0).astype(np.int32)


# ---------------------------------------------------------------- voxelize


def test_voxelize_coords_are_floor_of_points_over_voxel_size():
    rng = np.random.default_rng(0)
    pts = (rng.random((5000, 3)) * np.array([6.0, 6.0, 3.0]) - 1.0).astype(np.float32)
    vox = voxelize(pts, 0.04)
    assert isinstance(vox, Voxels)
    assert vox.coords.dtype == np.int32 and vox.point_to_voxel.dtype == np.int64
    floor = np.floor(pts.astype(np.float64) / 0.04).astype(np.int32)
    np.testing.assert_array_equal(vox.coords[vox.point_to_voxel], floor)
    np.testing.assert_array_equal(vox.coords, np.unique(floor, axis=0))  # unique, lexsorted
    assert (vox.coords < 0).any()


def test_voxelize_is_deterministic_and_order_independent_in_coords():
    rng = np.random.default_rng(1)
    pts = rng.random((2000, 3)).astype(np.float32)
    a = voxelize(pts, 0.1)
    perm = rng.permutation(2000)
    b = voxelize(pts[perm], 0.1)
    np.testing.assert_array_equal(a.coords, b.coords)
    np.testing.assert_array_equal(a.point_to_voxel[perm], b.point_to_voxel)


def test_voxelize_empty_and_single_point():
    v = voxelize(np.zeros((0, 3), np.float32), 0.04)
    assert v.coords.shape == (0, 3) and v.point_to_voxel.shape == (0,)
    v = voxelize(np.array([[-0.01, 0.05, 1.0]], np.float32), 0.04)
    np.testing.assert_array_equal(v.coords, [[-1, 1, 25]])
    np.testing.assert_array_equal(v.point_to_voxel, [0])


def test_voxelize_rejects_bad_inputs():
    with pytest.raises(ValueError, match="voxel_size"):
        voxelize(np.zeros((3, 3)), 0.0)
    with pytest.raises(ValueError, match="limit"):
        voxelize(np.array([[1e6, 0.0, 0.0]]), 0.04)
    with pytest.raises(ValueError, match=r"points\[1\]"):
        voxelize(np.array([[0.0, 0, 0], [np.nan, 0, 0]]), 0.04)


# ---------------------------------------------------------------- rulebook


def test_offsets_follow_itertools_product_order():
    np.testing.assert_array_equal(NEIGHBOUR_OFFSETS, list(itertools.product((-1, 0, 1), repeat=3)))
    np.testing.assert_array_equal(CHILD_OFFSETS, list(itertools.product((0, 1), repeat=3)))
    np.testing.assert_array_equal(NEIGHBOUR_OFFSETS[13], [0, 0, 0])


def test_neighbours_equal_brute_force_dict_lookup():
    coords = _random_coords(3000, 12, seed=2)
    coords = coords[np.random.default_rng(3).permutation(len(coords))]  # any input order
    maps = build_unet_maps(coords, levels=3)
    assert isinstance(maps, UNetMaps) and len(maps.levels) == 3 and len(maps.transitions) == 2
    for level in maps.levels:
        c = level.coords.astype(np.int64)
        table = {tuple(x): i for i, x in enumerate(c.tolist())}
        n = len(c)
        expected = np.array(
            [
                [
                    table.get((x + dx, y + dy, z + dz), n)
                    for dx, dy, dz in NEIGHBOUR_OFFSETS.tolist()
                ]
                for x, y, z in c.tolist()
            ],
            dtype=np.int64,
        )
        assert level.neighbours.dtype == np.int64 and level.neighbours.shape == (n, 27)
        np.testing.assert_array_equal(level.neighbours, expected)
        np.testing.assert_array_equal(level.neighbours[:, 13], np.arange(n))
    np.testing.assert_array_equal(maps.levels[0].coords, coords)  # level 0 keeps input order


def test_voxelize_and_maps_equal_pure_python_reference():
    rng = np.random.default_rng(7)
    pts = (rng.random((3000, 3)) * np.array([2.0, 2.0, 1.0]) - 0.5).astype(np.float32)
    vox = voxelize(pts, 0.08)
    maps = build_unet_maps(vox.coords, levels=3)
    ref = voxel_maps_reference(pts, 0.08, levels=3)
    np.testing.assert_array_equal(vox.point_to_voxel, ref.point_to_voxel)
    for level, coords, nbr in zip(maps.levels, ref.coords, ref.neighbours):
        np.testing.assert_array_equal(level.coords, coords)
        np.testing.assert_array_equal(level.neighbours, nbr)
    for tr, down, parent, offset in zip(maps.transitions, ref.down, ref.up_parent, ref.up_offset):
        np.testing.assert_array_equal(tr.down, down)
        np.testing.assert_array_equal(tr.up_parent, parent)
        np.testing.assert_array_equal(tr.up_offset, offset)


def _sparse_conv(feats, neighbours, weights):
    """Submanifold 3x3x3 conv as gather + matmul: feats (V, Ci), weights (27, Ci, Co)."""
    padded = np.concatenate([feats, np.zeros((1, feats.shape[1]))], axis=0)  # (V + 1, Ci)
    gathered = padded[neighbours]  # (V, 27, Ci)
    return np.einsum("vki,kio->vo", gathered, weights)  # (V, Co)


def test_gather_matmul_conv_equals_dense_correlation():
    rng = np.random.default_rng(4)
    shape = (9, 8, 7)
    occupied = rng.random(shape) < 0.3
    coords = np.argwhere(occupied).astype(np.int32)  # (V, 3), grid indices
    c_in, c_out = 2, 3
    feats = rng.normal(size=(len(coords), c_in))
    weights = rng.normal(size=(27, c_in, c_out))
    maps = build_unet_maps(coords, levels=1)
    sparse = _sparse_conv(feats, maps.levels[0].neighbours, weights)

    dense_in = np.zeros(shape + (c_in,))
    dense_in[tuple(coords.T)] = feats
    kernel = weights.reshape(3, 3, 3, c_in, c_out)  # kernel[ox + 1, oy + 1, oz + 1]
    dense_out = np.zeros(shape + (c_out,))
    for i in range(c_in):
        for o in range(c_out):
            dense_out[..., o] += ndimage.correlate(
                dense_in[..., i], kernel[..., i, o], mode="constant", cval=0.0
            )
    np.testing.assert_allclose(sparse, dense_out[tuple(coords.T)], rtol=1e-10, atol=1e-10)


def test_down_and_up_maps_are_consistent():
    coords = _random_coords(4000, 20, seed=5)
    maps = build_unet_maps(coords, levels=4)
    for l, tr in enumerate(maps.transitions):
        fine = maps.levels[l].coords.astype(np.int64)
        coarse = maps.levels[l + 1].coords.astype(np.int64)
        n_fine = len(fine)
        # level l + 1 = unique(floor(coords_l / 2)), sorted
        np.testing.assert_array_equal(coarse, np.unique(np.floor_divide(fine, 2), axis=0))
        assert tr.down.shape == (len(coarse), 8) and tr.down.dtype == np.int64
        assert tr.up_parent.shape == (n_fine,) and tr.up_offset.shape == (n_fine,)
        assert tr.up_offset.min() >= 0 and tr.up_offset.max() <= 7
        # each fine voxel: parent is floor(c / 2), offset is c - 2 * parent
        np.testing.assert_array_equal(coarse[tr.up_parent], np.floor_divide(fine, 2))
        np.testing.assert_array_equal(CHILD_OFFSETS[tr.up_offset], fine - 2 * coarse[tr.up_parent])
        # down and up agree: the child's parent is the parent
        np.testing.assert_array_equal(tr.down[tr.up_parent, tr.up_offset], np.arange(n_fine))
        p, j = np.nonzero(tr.down != n_fine)
        np.testing.assert_array_equal(tr.up_parent[tr.down[p, j]], p)
        np.testing.assert_array_equal(fine[tr.down[p, j]], 2 * coarse[p] + CHILD_OFFSETS[j])
        assert (tr.down != n_fine).sum() == n_fine  # every fine voxel is exactly one child
        assert (tr.down != n_fine).any(axis=1).all()  # every parent has a child


def test_unet_maps_of_voxelized_points_at_room_scale():
    rng = np.random.default_rng(6)
    pts = (rng.random((20000, 3)) * np.array([6.0, 6.0, 3.0])).astype(np.float32)
    vox = voxelize(pts, 0.04)
    maps = build_unet_maps(vox.coords, levels=4)
    sizes = [len(level.coords) for level in maps.levels]
    assert sizes[0] == len(vox.coords) and all(a > b for a, b in zip(sizes, sizes[1:]))


def test_unet_maps_empty_input():
    maps = build_unet_maps(np.zeros((0, 3), np.int32), levels=3)
    assert len(maps.levels) == 3 and len(maps.transitions) == 2
    for level in maps.levels:
        assert level.coords.shape == (0, 3) and level.neighbours.shape == (0, 27)
    for tr in maps.transitions:
        assert tr.down.shape == (0, 8) and tr.up_parent.shape == (0,)
        assert tr.up_offset.shape == (0,)


def test_unet_maps_single_voxel():
    maps = build_unet_maps(np.array([[-3, 0, 5]], np.int32), levels=3)
    expected_nbr = np.full(27, 1)
    expected_nbr[13] = 0
    for level in maps.levels:
        np.testing.assert_array_equal(level.neighbours, [expected_nbr])
    np.testing.assert_array_equal(maps.levels[1].coords, [[-2, 0, 2]])
    np.testing.assert_array_equal(maps.levels[2].coords, [[-1, 0, 1]])
    tr = maps.transitions[0]
    np.testing.assert_array_equal(tr.up_parent, [0])
    # (-3, 0, 5) = 2 * (-2, 0, 2) + (1, 0, 1): offset index 4 * 1 + 2 * 0 + 1
    np.testing.assert_array_equal(tr.up_offset, [5])
    np.testing.assert_array_equal(tr.down, [[1, 1, 1, 1, 1, 0, 1, 1]])


def test_unet_maps_reject_bad_inputs():
    with pytest.raises(ValueError, match="unique"):
        build_unet_maps(np.array([[1, 2, 3], [0, 0, 0], [1, 2, 3]]), levels=2)
    with pytest.raises(ValueError, match="levels"):
        build_unet_maps(np.zeros((1, 3), np.int32), levels=0)
    with pytest.raises(ValueError, match="integers"):
        build_unet_maps(np.zeros((2, 3), np.float32), levels=1)
    with pytest.raises(ValueError, match="limit"):
        build_unet_maps(np.array([[2**21, 0, 0]]), levels=1)


# ---------------------------------------------------------------- scatter_mean


def test_scatter_mean_equals_add_at_reference():
    rng = np.random.default_rng(7)
    values = rng.normal(size=(1000, 5)).astype(np.float32)
    index = rng.integers(0, 300, size=1000)
    index[index == 7] = 8  # an output row that receives nothing
    out = scatter_mean(values, index, 300)
    sums = np.zeros((300, 5))
    np.add.at(sums, index, values.astype(np.float64))
    counts = np.bincount(index, minlength=300)[:, None]
    expected = np.where(counts > 0, sums / np.maximum(counts, 1), 0.0)
    assert out.dtype == np.float32 and out.shape == (300, 5)
    np.testing.assert_allclose(out, expected, rtol=1e-6, atol=1e-7)
    np.testing.assert_array_equal(out[7], 0.0)


def test_scatter_mean_of_voxelized_points_is_inside_their_voxel():
    rng = np.random.default_rng(8)
    pts = rng.random((3000, 3)).astype(np.float32)
    vox = voxelize(pts, 0.1)
    centroid = scatter_mean(pts, vox.point_to_voxel, len(vox.coords))
    np.testing.assert_array_equal(np.floor(centroid.astype(np.float64) / 0.1), vox.coords)


def test_scatter_mean_empty_and_bad_index():
    assert scatter_mean(np.zeros((0, 4)), np.zeros(0, np.int64), 3).shape == (3, 4)
    with pytest.raises(ValueError, match=r"index\[1\]"):
        scatter_mean(np.ones((2, 1)), np.array([0, 5]), 3)
    with pytest.raises(ValueError, match="index must have shape"):
        scatter_mean(np.ones((2, 1)), np.array([0]), 3)
