"""Which frames see each point: the occlusion test of the multi-view aggregation.

The paper averages a point's features over every frame it projects into. In a room, many of
those frames see something else at that pixel (the table in front of the chair, the chair in
front of the wall), so the mean mixes the occluder's features and class maps into the point's.
With the depth of every frame known (monocular, refined by the plane sweep), the glue can tell
them apart: frame ``f`` sees point ``p`` when ``p`` projects inside ``f`` in front of the
camera and no nearer than ``f``'s depth there allows, ``z <= d * (1 + tolerance)`` with ``d``
the farthest of the four depth cells that the bilinear sample at the projection reads (so that
a point on a depth edge is not dropped by the cell beside it). A point is always seen by the
frame it was scattered from. The result is the point stage's ``view_mask``.

Conventions as ``train/point_features.project``: pixel ``u`` covers ``[u, u+1)``, a projection
counts ``MIN_Z`` metres or more in front of the camera. Torch-free; used by training and the
runtime through ``runtime.glue.point_index_inputs``.
"""

from __future__ import annotations

import numpy as np

from runtime._jit import inline, kernel
from runtime.parallel import run_parts

__all__ = ["MIN_Z", "VISIBILITY_THREADS", "nearest_depths", "pixel_projection",
           "visible_views"]

MIN_Z = 0.1
"""Metres in front of the camera for a projection to count; the point stage's projection
(``train/point_features.project``) uses the same."""

VISIBILITY_THREADS = 2
"""Threads the (point, frame) pairs are split over (the kernel leaves the GIL)."""

PAIRS_PER_THREAD = 200_000
"""Fewer pairs than this per thread run in one."""


def pixel_projection(intrinsics: np.ndarray, poses: np.ndarray
                     ) -> tuple[np.ndarray, np.ndarray]:
    """World points to each frame's homogeneous pixels, ``A[f] @ x + b[f]`` (its third entry
    the depth along the optical axis): A (F, 3, 3) = K R^T, b (F, 3) = -A t, float64, C order.
    intrinsics: (F, 3, 3); poses: (F, 4, 4) camera-to-world."""
    K = np.asarray(intrinsics, np.float64).reshape(-1, 3, 3)
    P = np.asarray(poses, np.float64).reshape(-1, 4, 4)
    A = K @ P[:, :3, :3].transpose(0, 2, 1)
    b = -np.einsum("fij,fj->fi", A, P[:, :3, 3])
    return np.ascontiguousarray(A), np.ascontiguousarray(b)


def visible_views(points: np.ndarray, frame: np.ndarray, depth: np.ndarray,
                  intrinsics: np.ndarray, poses: np.ndarray, tolerance: float) -> np.ndarray:
    """(P, F) float32 0/1: 1 where frame f sees point p (module docstring).

    points: (P, 3) world metres; frame: (P,) int source frame, -1 for a point from no frame;
    depth: (F, h, w) metres; intrinsics: (F, 3, 3) at the depth's resolution; poses: (F, 4, 4)
    camera-to-world; tolerance: relative depth slack (> 0). Depth cells that are not finite
    and positive (a sensor's holes) hide nothing.
    """
    pts = np.ascontiguousarray(points, np.float64).reshape(-1, 3)
    src = np.ascontiguousarray(frame, np.int64).reshape(-1)
    d = np.asarray(depth, np.float32)
    if d.ndim != 3:
        raise ValueError(f"depth must have shape (F, h, w), got {d.shape}")
    num_frames = d.shape[0]
    K = np.asarray(intrinsics, np.float64).reshape(-1, 3, 3)
    P = np.asarray(poses, np.float64).reshape(-1, 4, 4)
    if len(K) != num_frames or len(P) != num_frames:
        raise ValueError(f"depth has {num_frames} frames but intrinsics {len(K)} and poses "
                         f"{len(P)}")
    if len(src) != len(pts):
        raise ValueError(f"frame has {len(src)} entries for {len(pts)} points")
    if not (isinstance(tolerance, (int, float)) and tolerance > 0):
        raise ValueError(f"tolerance must be a positive number, got {tolerance!r}")
    A, b = pixel_projection(K, P)
    far = np.where(np.isfinite(d) & (d > 0), d, np.float32(np.inf))
    out = np.zeros((len(pts), num_frames), np.float32)
    args = (pts, src, np.ascontiguousarray(far), A, b, float(tolerance), MIN_Z, out)
    parts = max(1, min(VISIBILITY_THREADS, len(pts) * num_frames // PAIRS_PER_THREAD))
    bounds = np.linspace(0, len(pts), parts + 1).astype(np.int64)

    def run(part: int) -> None:
        _visible_kernel(*args, int(bounds[part]), int(bounds[part + 1]))

    run_parts("scatterdet-visibility", VISIBILITY_THREADS, parts, run)
    return out


@inline
def _to_pixel(A: np.ndarray, b: np.ndarray, f: int, x: float, y: float, z: float,
              min_z: float) -> tuple[float, float, float]:
    """Frame f's pixel (u, v) of world point (x, y, z) and its depth qz along the optical
    axis; (u, v) is (-1, -1) when qz <= min_z (never inside an image)."""
    qz = A[f, 2, 0] * x + A[f, 2, 1] * y + A[f, 2, 2] * z + b[f, 2]
    if qz <= min_z:
        return -1.0, -1.0, qz
    u = (A[f, 0, 0] * x + A[f, 0, 1] * y + A[f, 0, 2] * z + b[f, 0]) / qz
    v = (A[f, 1, 0] * x + A[f, 1, 1] * y + A[f, 1, 2] * z + b[f, 1]) / qz
    return u, v, qz


@kernel
def _visible_kernel(points: np.ndarray, source: np.ndarray, depth: np.ndarray, A: np.ndarray,
                    b: np.ndarray, tolerance: float, min_z: float, out: np.ndarray,
                    start: int, stop: int) -> None:
    """:func:`visible_views` into ``out`` (P, F), zeros on entry, for points start..stop-1."""
    nf, h, w = depth.shape
    slack = 1.0 + tolerance
    for p in range(start, stop):
        x, y, z = points[p, 0], points[p, 1], points[p, 2]
        for f in range(nf):
            if source[p] == f:
                out[p, f] = 1.0
                continue
            u, v, qz = _to_pixel(A, b, f, x, y, z, min_z)
            if not (0.0 <= u < w and 0.0 <= v < h):
                continue
            # the bilinear taps of a sample at (u, v): cell centres at +0.5, clamped
            xs = min(max(u - 0.5, 0.0), w - 1.0)
            ys = min(max(v - 0.5, 0.0), h - 1.0)
            x0, y0 = int(xs), int(ys)
            x1, y1 = min(x0 + 1, w - 1), min(y0 + 1, h - 1)
            d = max(max(depth[f, y0, x0], depth[f, y0, x1]),
                    max(depth[f, y1, x0], depth[f, y1, x1]))
            if qz <= d * slack:
                out[p, f] = 1.0


def nearest_depths(points: np.ndarray, source: np.ndarray, intrinsics: np.ndarray,
                   poses: np.ndarray, shape: tuple[int, int, int], cell: int) -> np.ndarray:
    """(F, h, w) float32 = ``shape``: per frame and cell the nearest depth (along the optical
    axis, ``MIN_Z`` or more) of the points from the other frames that project into it; inf
    where none does (a z-buffer).

    points: (P, 3) world metres; source: (P,) int the frame each came from (-1: none);
    intrinsics: (F, 3, 3) pixels; poses: (F, 4, 4) camera-to-world; cell: pixels per cell.
    """
    A, b = pixel_projection(intrinsics, poses)
    out = np.full(shape, np.inf, np.float32)
    pts = np.ascontiguousarray(points, np.float64).reshape(-1, 3)
    src = np.ascontiguousarray(source, np.int64).reshape(-1)
    # each part fills its own frames of out
    parts = max(1, min(VISIBILITY_THREADS, len(pts) * shape[0] // PAIRS_PER_THREAD, shape[0]))
    bounds = np.linspace(0, shape[0], parts + 1).astype(np.int64)

    def run(part: int) -> None:
        _nearest_kernel(pts, src, A, b, int(cell), MIN_Z, out, int(bounds[part]),
                        int(bounds[part + 1]))

    run_parts("scatterdet-visibility", VISIBILITY_THREADS, parts, run)
    return out


@kernel
def _nearest_kernel(points: np.ndarray, source: np.ndarray, A: np.ndarray, b: np.ndarray,
                    cell: int, min_z: float, out: np.ndarray, j0: int, j1: int) -> None:
    """:func:`nearest_depths` into ``out`` (F, h, w), inf given, for frames j0..j1-1."""
    F, h, w = out.shape
    for j in range(j0, j1):
        for k in range(points.shape[0]):
            if source[k] == j:
                continue
            u, v, qz = _to_pixel(A, b, j, points[k, 0], points[k, 1], points[k, 2], min_z)
            u /= cell
            v /= cell
            if u < 0 or v < 0 or u >= w or v >= h:
                continue
            ui, vi = int(u), int(v)
            if qz < out[j, vi, ui]:
                out[j, vi, ui] = qz
