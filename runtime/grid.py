"""Dense grid sampling, the paper's GS baseline (Table 3): grid points at a fixed spacing over
the scene's bounds instead of scattered points. Torch-free."""

from __future__ import annotations

import numpy as np

MAX_GRID_POINTS = 2_000_000


def scene_bounds(
    depths: np.ndarray, intrinsics: np.ndarray, poses: np.ndarray, percentile: float = 1.0
) -> tuple[np.ndarray, np.ndarray]:
    """Axis-aligned bounds (lo (3,), hi (3,)) of the back-projected depth of every frame.

    depths: (F, h, w) float32 metres (0 = none); intrinsics: (F, 3, 3) at depth resolution;
    poses: (F, 4, 4) camera-to-world. Percentiles trim stray depth.
    """
    f, h, w = depths.shape
    u, v = np.meshgrid(np.arange(w) + 0.5, np.arange(h) + 0.5)
    chunks = []
    for i in range(f):
        d = depths[i]
        ok = d > 0
        if not ok.any():
            continue
        K = intrinsics[i]
        x = (u[ok] - K[0, 2]) / K[0, 0] * d[ok]
        y = (v[ok] - K[1, 2]) / K[1, 1] * d[ok]
        cam = np.stack([x, y, d[ok]], axis=1)
        chunks.append(cam @ poses[i, :3, :3].T + poses[i, :3, 3])
    if not chunks:
        raise ValueError("no valid depth in any frame: the scene has no bounds")
    pts = np.concatenate(chunks)
    return (np.percentile(pts, percentile, axis=0), np.percentile(pts, 100 - percentile, axis=0))


def grid_box(
    depths: np.ndarray, intrinsics: np.ndarray, poses: np.ndarray, spacing: float
) -> tuple[np.ndarray, np.ndarray]:
    """The dense grid over the scene's bounds as integer cells: (first cell (3,) int64, cells
    per axis (3,) int64); cell ``i`` has its centre at ``(i + 0.5) * spacing`` metres, world.

    Arguments as :func:`grid_points`; nothing is allocated per cell, so it also sizes grids
    too large to lay out.
    """
    if not np.isfinite(spacing) or spacing <= 0:
        raise ValueError(f"grid spacing must be > 0, got {spacing!r}")
    lo, hi = scene_bounds(depths, intrinsics, poses)
    i0 = np.floor(lo / spacing).astype(np.int64)
    i1 = np.ceil(hi / spacing).astype(np.int64)
    return i0, np.maximum(i1 - i0, 1)


def cell_centres(first: np.ndarray, dims: np.ndarray, spacing: float) -> np.ndarray:
    """(prod(dims), 3) float32 world centres of the cells ``first + [0, dims)``, x-major."""
    axes = [(np.arange(first[k], first[k] + dims[k]) + 0.5) * spacing for k in range(3)]
    gx, gy, gz = np.meshgrid(*axes, indexing="ij")
    return np.stack([gx.ravel(), gy.ravel(), gz.ravel()], axis=1).astype(np.float32)


def grid_points(
    depths: np.ndarray, intrinsics: np.ndarray, poses: np.ndarray, spacing: float
) -> np.ndarray:
    """Cell centres of a dense grid at ``spacing`` metres over the scene's bounds.

    Returns (G, 3) float32 world-frame points; a ValueError when the grid would exceed
    MAX_GRID_POINTS (the dense grid's memory is exactly what scattering avoids).
    """
    first, dims = grid_box(depths, intrinsics, poses, spacing)
    total = int(np.prod(dims))
    if total > MAX_GRID_POINTS:
        raise ValueError(f"a {dims.tolist()} grid at {spacing} m has {total} points, more than "
                         f"{MAX_GRID_POINTS}")
    return cell_centres(first, dims, spacing)
