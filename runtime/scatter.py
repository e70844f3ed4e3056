"""Multi-view points scattering (paper Sec. 3.2, "Keypoints Generation").

Three steps, as in the paper:

1. Back-project only the pixels inside the 2D boxes, on a regular grid whose stride is
   ``f * r / d`` pixels (``f`` focal length in pixels, ``d`` the median valid depth inside the
   box, ``r`` the minimum 3D spacing), so that the scattered points lie roughly ``r`` apart.
2. Before adding a frame's points, drop those closer than ``r`` to any point kept from earlier
   frames (nearest-neighbour test, ``scipy.spatial.cKDTree``).
3. After all frames, randomly sample at most ``P_max`` points.

Pixel convention (``shared/FORMAT.md``): pixel ``(u, v)`` covers ``[u, u+1) x [v, v+1)`` and
its centre is ``(u + 0.5, v + 0.5)``; ``K`` maps camera points to these continuous coordinates.
Torch-free; used by training (on detached depth) and by the deployed runtime alike.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from scipy.spatial import cKDTree

from runtime.keyframes import validate_pose_array
from runtime.scene import validate_depth, validate_intrinsics

__all__ = ["ScatteredPoints", "scatter_frame", "scatter_points"]


@dataclass(frozen=True, eq=False)
class ScatteredPoints:
    """The scene's scattered points.

    points: (P, 3) float32, world frame, metres.
    frame: (P,) int32, index (into the frames given to :func:`scatter_points`) of the frame
        each point was back-projected from.
    pixels: (P, 2) float32, ``(u, v)`` pixel-centre coordinates of each point's source pixel in
        its frame's depth image (integer + 0.5); with ``frame`` it lets training re-derive the
        point from predicted depth differentiably.
    Points are in frame order, and within a frame in row-major pixel order.
    """

    points: np.ndarray
    frame: np.ndarray
    pixels: np.ndarray

    def __len__(self) -> int:
        return int(self.points.shape[0])


def _check_r(r: float) -> float:
    v = float(r)
    if not math.isfinite(v) or v <= 0:
        raise ValueError(f"r (minimum 3D spacing, metres) must be finite and > 0, got {r!r}")
    return v


def _check_boxes(boxes: object, image_size: tuple[int, int], where: str) -> np.ndarray:
    """Check 2D boxes; return them (M, 4) float64 ``[x0, y0, x1, y1]`` clipped to the image.

    image_size: (w, h) of the depth image; boxes are in its pixel coordinates. A box that
    becomes empty after clipping selects no pixel; ``x1 < x0`` or ``y1 < y0`` is refused.
    """
    b = np.asarray(boxes, dtype=np.float64)
    if b.ndim == 1 and b.size == 0:
        b = b.reshape(0, 4)
    if b.ndim != 2 or b.shape[1] != 4:
        raise ValueError(f"{where} must have shape (M, 4) [x0, y0, x1, y1], got {b.shape}")
    if not np.isfinite(b).all():
        raise ValueError(f"{where} holds NaN or inf: {b[~np.isfinite(b).all(axis=1)].tolist()}")
    bad = (b[:, 2] < b[:, 0]) | (b[:, 3] < b[:, 1])
    if bad.any():
        raise ValueError(
            f"{where}[{int(np.flatnonzero(bad)[0])}] needs x0 <= x1 and y0 <= y1, "
            f"got {b[bad][0].tolist()}"
        )
    w, h = image_size
    return np.clip(b, 0.0, np.array([w, h, w, h], dtype=np.float64))


def _grid(lo: int, hi: int, stride: float) -> np.ndarray:
    """Pixel indices in ``[lo, hi)`` on a grid of the given stride (>= 1), centred in the range.

    With ``L = hi - lo`` pixels, ``n = floor((L - 1) / stride) + 1`` samples at
    ``lo + floor(start + j * stride + 0.5)``, ``start = ((L - 1) - (n - 1) * stride) / 2``;
    distinct because ``stride >= 1``.
    """
    length = hi - lo
    if length <= 0:
        return np.zeros(0, dtype=np.int64)
    n = int(math.floor((length - 1) / stride)) + 1
    start = ((length - 1) - (n - 1) * stride) / 2.0
    return lo + np.floor(start + np.arange(n) * stride + 0.5).astype(np.int64)


def _frame_mask(
    depth: np.ndarray, fx: float, fy: float, boxes: np.ndarray | None, r: float
) -> np.ndarray:
    """(h, w) bool: the pixels to back-project (grid pixels of every box with valid depth)."""
    h, w = depth.shape
    valid = depth > 0
    mask = np.zeros((h, w), dtype=bool)
    if boxes is None:
        ranges = [(0, w, 0, h)]
    else:
        # pixel u is inside [x0, x1) when its centre u + 0.5 is: u in [ceil(x0 - .5), ceil(x1 - .5))
        pix = np.ceil(boxes - 0.5).astype(np.int64)
        ranges = [(int(a), int(c), int(b), int(d)) for a, b, c, d in pix]
    for u0, u1, v0, v1 in ranges:
        if u1 <= u0 or v1 <= v0:
            continue
        sub = depth[v0:v1, u0:u1]
        inside = sub[valid[v0:v1, u0:u1]]
        if inside.size == 0:
            continue
        d = float(np.median(inside))
        us = _grid(u0, u1, max(1.0, fx * r / d))
        vs = _grid(v0, v1, max(1.0, fy * r / d))
        mask[np.ix_(vs, us)] = True  # overlapping boxes mark a pixel once
    mask &= valid
    return mask


def _back_project(
    depth: np.ndarray, K: np.ndarray, pose: np.ndarray, mask: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """World points (n, 3) float32 and pixel centres (n, 2) float32 of the masked pixels."""
    vs, us = np.nonzero(mask)  # row-major order
    uv = np.stack([us + 0.5, vs + 0.5], axis=1)  # (n, 2) float64 pixel centres
    d = depth[vs, us].astype(np.float64)  # (n,)
    rays = np.concatenate([uv, np.ones((uv.shape[0], 1))], axis=1) @ np.linalg.inv(K).T
    cam = rays * d[:, None]  # (n, 3) camera frame, metres
    world = cam @ pose[:3, :3].T + pose[:3, 3]  # (n, 3) world frame, metres
    return world.astype(np.float32), uv.astype(np.float32)


def _check_frame_pose(pose: np.ndarray, where: str) -> None:
    if not np.isfinite(pose).all():
        raise ValueError(f"{where} holds NaN or inf: such a frame must be skipped, not scattered")


def scatter_frame(
    depth: np.ndarray,
    K: np.ndarray,
    pose: np.ndarray,
    boxes: np.ndarray | None,
    r: float,
) -> tuple[np.ndarray, np.ndarray]:
    """Back-project one frame's pixels inside its 2D boxes on a grid of stride ``f * r / d``.

    Args:
        depth: (h, w) float32 metres, 0 = no depth (uint16 millimetres also accepted; NaN and
            inf count as no depth).
        K: (3, 3) float64 intrinsics in pixels of the depth image (pixel centres at +0.5).
        pose: (4, 4) float64 camera-to-world ``T_wc``; must be finite.
        boxes: (M, 4) float ``[x0, y0, x1, y1]`` in depth-image pixel coordinates, or None to
            scatter the whole image. ``(0, 4)`` selects nothing.
        r: minimum 3D spacing, metres (> 0).

    Returns:
        ``(points (n, 3) float32 world frame metres, pixels (n, 2) float32 (u, v) pixel-centre
        coordinates in the depth image)``, row-major pixel order.

    A pixel belongs to a box when its centre lies in ``[x0, x1) x [y0, y1)``. Per box, ``d`` is
    the median of the valid depths of its pixels; the grid strides are ``fx * r / d`` along u
    and ``fy * r / d`` along v (equal for square pixels), each clamped to >= 1 pixel, and the
    grid is centred in the box. Only grid pixels with valid depth are back-projected; a pixel
    selected by several overlapping boxes is back-projected once. ``boxes=None`` treats the
    whole image as one box (``d`` the median over the image).
    """
    d = validate_depth(depth, "depth")
    Kd = validate_intrinsics(K, "K")
    p, _ = validate_pose_array(np.asarray(pose, dtype=np.float64)[None], "pose")
    _check_frame_pose(p[0], "pose")
    rr = _check_r(r)
    b = None if boxes is None else _check_boxes(boxes, (d.shape[1], d.shape[0]), "boxes")
    mask = _frame_mask(d, float(Kd[0, 0]), float(Kd[1, 1]), b, rr)
    return _back_project(d, Kd, p[0], mask)


class _KeptSet:
    """Points kept so far, for "is any kept point closer than r?" queries.

    A logarithmic forest of cKDTrees (Bentley-Saxe): each frame's kept points form a block;
    while the block before the newest holds at most twice as many points, the two are merged
    and their tree rebuilt. There are O(log F) trees and every point is rebuilt O(log F)
    times, instead of one tree of all kept points rebuilt per frame. Measured on 50 frames of
    80x60, whole images, 36k points kept (2 cores): 0.10 s, against 0.23 s for one tree of all
    kept points rebuilt per frame and 0.39 s for a numpy voxel hash of the kept set (sorted
    cell keys, 27-cell lookups); all three give identical points.
    Queries run single-threaded: ``workers=-1`` spawns threads per call, which costs more than
    it saves on a few thousand points.
    """

    def __init__(self) -> None:
        self._blocks: list[tuple[np.ndarray, cKDTree]] = []

    def far_from_all(self, query: np.ndarray, r: float) -> np.ndarray:
        """(n,) bool: True where no kept point lies closer than ``r`` (strictly) to ``query``."""
        keep = np.ones(query.shape[0], dtype=bool)
        for _, tree in self._blocks:
            idx = np.flatnonzero(keep)
            if idx.size == 0:
                break
            dist, _ = tree.query(query[idx], k=1, distance_upper_bound=r)
            keep[idx[dist < r]] = False
        return keep

    def add(self, pts: np.ndarray) -> None:
        if pts.shape[0] == 0:
            return
        block = pts
        while self._blocks and self._blocks[-1][0].shape[0] <= 2 * block.shape[0]:
            block = np.concatenate([self._blocks.pop()[0], block], axis=0)
        self._blocks.append((block, cKDTree(block, balanced_tree=False)))


def scatter_points(
    depths: np.ndarray,
    Ks: np.ndarray,
    poses: np.ndarray,
    boxes: Sequence[np.ndarray] | None,
    r: float,
    p_max: int,
    rng: np.random.Generator,
) -> ScatteredPoints:
    """Scatter the points of a scene's keyframes (paper Sec. 3.2).

    Args:
        depths: (F, h, w) float32 metres, 0 = no depth.
        Ks: (F, 3, 3) float64 intrinsics of each depth frame, pixels.
        poses: (F, 4, 4) float64 camera-to-world, all finite (skip invalid frames before).
        boxes: one (M_f, 4) float array ``[x0, y0, x1, y1]`` of depth-image pixels per frame,
            or None to scatter every whole image.
        r: minimum 3D spacing, metres (> 0).
        p_max: the most points returned (>= 1).
        rng: the random generator of the final sampling (the only random step).

    Returns:
        :class:`ScatteredPoints` with ``P <= p_max`` points.

    Frames are taken in order; each is scattered with :func:`scatter_frame`, then its points
    closer than ``r`` to any point kept from earlier frames are dropped. So any two kept
    points from different frames are at least ``r`` apart (points of one frame are spaced by
    the stride rule only). Finally, when more than ``p_max`` points remain, ``p_max`` of them
    are drawn without replacement (``rng.choice``) and kept in their original order. No valid
    depth or no boxes gives ``P = 0``.
    """
    d_all = np.asarray(depths)
    if d_all.ndim != 3:
        raise ValueError(f"depths must have shape (F, h, w), got {d_all.shape}")
    n_frames = d_all.shape[0]
    K_all = np.asarray(Ks, dtype=np.float64)
    if K_all.shape != (n_frames, 3, 3):
        raise ValueError(f"Ks must have shape ({n_frames}, 3, 3), got {K_all.shape}")
    p_all, valid = validate_pose_array(poses)
    if p_all.shape[0] != n_frames:
        raise ValueError(f"poses must have shape ({n_frames}, 4, 4), got {p_all.shape}")
    if not valid.all():
        bad = int(np.flatnonzero(~valid)[0])
        _check_frame_pose(p_all[bad], f"poses[{bad}]")
    if boxes is not None and len(boxes) != n_frames:
        raise ValueError(
            f"boxes must hold one (M, 4) array per frame ({n_frames}), got {len(boxes)}"
        )
    rr = _check_r(r)
    if isinstance(p_max, bool) or not isinstance(p_max, (int, np.integer)) or p_max < 1:
        raise ValueError(f"p_max must be an int >= 1, got {p_max!r}")
    if not isinstance(rng, np.random.Generator):
        raise ValueError(f"rng must be a numpy.random.Generator, got {type(rng).__name__}")

    h, w = d_all.shape[1:]
    kept = _KeptSet()
    out_pts, out_pix, out_frame = [], [], []
    for f in range(n_frames):
        depth = validate_depth(d_all[f], f"depths[{f}]")
        K = validate_intrinsics(K_all[f], f"Ks[{f}]")
        b = None if boxes is None else _check_boxes(boxes[f], (w, h), f"boxes[{f}]")
        mask = _frame_mask(depth, float(K[0, 0]), float(K[1, 1]), b, rr)
        if not mask.any():
            continue
        pts, pix = _back_project(depth, K, p_all[f], mask)
        sel = kept.far_from_all(pts, rr)
        pts, pix = pts[sel], pix[sel]
        if pts.shape[0] == 0:
            continue
        kept.add(pts)
        out_pts.append(pts)
        out_pix.append(pix)
        out_frame.append(np.full(pts.shape[0], f, dtype=np.int32))

    if not out_pts:
        return ScatteredPoints(
            points=np.zeros((0, 3), dtype=np.float32),
            frame=np.zeros(0, dtype=np.int32),
            pixels=np.zeros((0, 2), dtype=np.float32),
        )
    points = np.concatenate(out_pts)
    pixels = np.concatenate(out_pix)
    frame = np.concatenate(out_frame)
    if points.shape[0] > p_max:
        pick = np.sort(rng.choice(points.shape[0], size=int(p_max), replace=False))
        points, pixels, frame = points[pick], pixels[pick], frame[pick]
    return ScatteredPoints(points=points, frame=frame, pixels=pixels)
