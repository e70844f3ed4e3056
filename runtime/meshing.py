"""Object meshes from a shape decoder's occupancy, placed by their boxes. Torch-free.

The decoder (``train/shape_decoder.py``, ONNX stage ``shape_decoder``) works in the **unit box
frame**: an object's own frame (x forward, y left, z up: the box's local axes of FORMAT.md,
yaw taking world +x to local +x) with the box centre at the origin and each axis divided by the
box's size along it, so that the object's tight box is ``[-0.5, 0.5]^3``. A detection's box
(``[x, y, z, dx, dy, dz, yaw]``) maps the unit frame to the world:

    world = R_z(yaw) @ (unit * (dx, dy, dz)) + (x, y, z)

Meshing evaluates the decoder on a regular grid of cell centres over the unit box (with a
margin so that surfaces on its faces close) and runs marching cubes
(``skimage.measure.marching_cubes``) at logit 0 (occupancy probability 0.5).
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np
import trimesh
from numpy.typing import NDArray

__all__ = [
    "DEFAULT_MESH_GRID",
    "GRID_MARGIN",
    "decode_grid",
    "mesh_from_logits",
    "place_mesh",
    "sample_mesh_points",
    "unit_grid",
    "unit_to_world",
    "world_to_unit",
]

GRID_MARGIN = 0.05
"""Extra extent of the meshing grid beyond the unit box on every side (unit-frame units)."""

DEFAULT_MESH_GRID = 24
"""Marching-cubes cells per axis when the bundle's manifest does not say (``inference.mesh_grid``;
never more than the model's ``shape_grid``). Measured on the shipped bundle (issue 13): on the
75 detections of 12 generated val scenes that Table 4 scores, 24^3 instead of 32^3 moves the
F-score from 33.61 to 33.17 (CD 0.0602 -> 0.0608) with 2.4x fewer decoder evaluations; 20^3
loses 1.14 points, 16^3 2.0."""


def _box(box: NDArray[np.floating]) -> tuple[NDArray[np.float64], NDArray[np.float64], float]:
    b = np.asarray(box, dtype=np.float64).reshape(-1)
    if b.shape != (7,) or not np.isfinite(b).all():
        raise ValueError(f"box must be 7 finite numbers [x, y, z, dx, dy, dz, yaw], got {box!r}")
    if (b[3:6] <= 0).any():
        raise ValueError(f"box size must be positive, got {b[3:6].tolist()}")
    return b[:3], b[3:6], float(b[6])


def _rot_z(yaw: float) -> NDArray[np.float64]:
    c, s = np.cos(yaw), np.sin(yaw)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def _points(points: NDArray[np.floating], name: str = "points") -> NDArray[np.float64]:
    p = np.asarray(points, dtype=np.float64)
    if p.ndim != 2 or p.shape[1] != 3:
        raise ValueError(f"{name} must have shape (N, 3), got {p.shape}")
    return p


def world_to_unit(points: NDArray[np.floating], box: NDArray[np.floating]) -> NDArray[np.float64]:
    """points: (N, 3) world frame, metres; box: (7,) -> (N, 3) float64 unit box frame."""
    center, size, yaw = _box(box)
    return ((_points(points) - center) @ _rot_z(yaw)) / size


def unit_to_world(points: NDArray[np.floating], box: NDArray[np.floating]) -> NDArray[np.float64]:
    """points: (N, 3) unit box frame; box: (7,) -> (N, 3) float64 world frame, metres."""
    center, size, yaw = _box(box)
    return (_points(points) * size) @ _rot_z(yaw).T + center


def unit_grid(resolution: int, margin: float = GRID_MARGIN) -> NDArray[np.float32]:
    """Cell centres of a ``resolution``^3 grid over ``[-0.5 - margin, 0.5 + margin]^3``.

    Returns (resolution^3, 3) float32 unit-frame points, x slowest and z fastest (C order of a
    (resolution, resolution, resolution) volume indexed [ix, iy, iz]).
    """
    if isinstance(resolution, bool) or not isinstance(resolution, (int, np.integer)) \
            or resolution < 2:
        raise ValueError(f"resolution must be an int >= 2, got {resolution!r}")
    half = 0.5 + float(margin)
    axis = (np.arange(resolution) + 0.5) / resolution * 2 * half - half  # (R,)
    g = np.stack(np.meshgrid(axis, axis, axis, indexing="ij"), axis=-1)  # (R, R, R, 3)
    return g.reshape(-1, 3).astype(np.float32)


def mesh_from_logits(
    logits: NDArray[np.floating], margin: float = GRID_MARGIN, level: float = 0.0
) -> tuple[NDArray[np.float32], NDArray[np.int64]]:
    """Marching cubes on a grid of occupancy logits laid out as :func:`unit_grid`.

    logits: (R, R, R) (or (R^3,)) float, > level inside. Returns vertices (V, 3) float32 in the
    unit box frame and faces (F, 3) int64, outward-facing; (0, 3) arrays when the grid has no
    surface (everything inside or everything outside).
    """
    v = np.asarray(logits, dtype=np.float32)
    if v.ndim == 1:
        r = round(len(v) ** (1 / 3))
        if r ** 3 != len(v):
            raise ValueError(f"logits of length {len(v)} are not a cubic grid")
        v = v.reshape(r, r, r)
    if v.ndim != 3 or len(set(v.shape)) != 1 or v.shape[0] < 2:
        raise ValueError(f"logits must be a cubic (R, R, R) grid, got shape {v.shape}")
    empty = (np.zeros((0, 3), np.float32), np.zeros((0, 3), np.int64))
    if not np.isfinite(v).all():
        raise ValueError("logits hold NaN or inf")
    if v.max() <= level or v.min() >= level:
        return empty
    from skimage.measure import marching_cubes

    r = v.shape[0]
    half = 0.5 + float(margin)
    step = 2 * half / r
    # pad with "outside" so that surfaces touching the grid's border still close
    pad = np.pad(v, 1, mode="constant", constant_values=min(float(v.min()), level - 1.0))
    verts, faces, _, _ = marching_cubes(pad, level=level, spacing=(step, step, step))
    # padded index i is grid index i - 1, whose centre is -half + (i - 1 + 0.5) * step
    verts = verts - half - 0.5 * step
    # skimage winds the triangles of a high-inside volume clockwise seen from outside
    return verts.astype(np.float32), np.ascontiguousarray(faces[:, ::-1], dtype=np.int64)


def place_mesh(vertices: NDArray[np.floating], faces: NDArray[np.integer],
               box: NDArray[np.floating]) -> trimesh.Trimesh:
    """A unit-frame mesh placed by its box: scaled by the box size, turned by its yaw and
    moved to its centre. Returns a trimesh.Trimesh in the world frame, metres."""
    world = unit_to_world(vertices, box)
    return trimesh.Trimesh(world, np.asarray(faces, dtype=np.int64), process=False)


def sample_mesh_points(mesh: trimesh.Trimesh, count: int, seed: int = 0) -> NDArray[np.float64]:
    """(count, 3) float64 area-uniform samples of a mesh's surface (its own frame and unit),
    deterministic by ``seed``; ValueError for a mesh without area."""
    if len(mesh.faces) == 0 or not mesh.area > 0:
        raise ValueError("cannot sample points on a mesh without faces or area")
    pts, _ = trimesh.sample.sample_surface(mesh, int(count), seed=seed)
    return np.asarray(pts, dtype=np.float64)


def decode_grid(decoder: Callable[[NDArray[np.float32], NDArray[np.float32]], NDArray],
                codes: NDArray[np.floating], resolution: int,
                chunk: int = 1 << 18) -> NDArray[np.float32]:
    """Occupancy logits of ``codes`` on :func:`unit_grid` (resolution).

    decoder(codes (B, D) float32, points (Q, 3) float32) -> logits (B, Q); it is called on
    chunks of grid points so that B x Q stays near ``chunk``. Returns (B, R, R, R) float32.
    """
    c = np.ascontiguousarray(codes, dtype=np.float32)
    if c.ndim != 2:
        raise ValueError(f"codes must have shape (B, D), got {c.shape}")
    grid = unit_grid(resolution)
    out = np.empty((len(c), len(grid)), np.float32)
    if len(c) == 0:
        return out.reshape(0, resolution, resolution, resolution)
    step = max(1, chunk // len(c))
    for s in range(0, len(grid), step):
        out[:, s:s + step] = decoder(c, grid[s:s + step])
    return out.reshape(len(c), resolution, resolution, resolution)
