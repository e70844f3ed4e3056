"""Multi-view points scattering (paper Sec. 3.2, "Keypoints Generation").

Three steps, as in the paper:

1. Back-project only the pixels inside the 2D boxes, on a regular grid whose stride is
   ``f * r / d`` pixels (``f`` focal length in pixels, ``d`` the median valid depth inside the
   box, ``r`` the minimum 3D spacing), so that the scattered points lie roughly ``r`` apart.
2. Before adding a frame's points, drop those closer than ``r`` to any point kept from earlier
   frames (a compiled spatial hash of the kept points, :func:`dedup_across_frames`).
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

from runtime._jit import kernel
from runtime.hashing import EMPTY, find_slot, mix64, table_bits
from runtime.keyframes import validate_pose_array
from runtime.scene import validate_depth, validate_intrinsics

__all__ = ["ScatteredPoints", "dedup_across_frames", "scatter_frame", "scatter_points"]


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


@kernel
def _grid_kernel(lo: int, hi: int, stride: float) -> np.ndarray:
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
    out = np.empty(n, dtype=np.int64)
    for j in range(n):
        out[j] = lo + np.int64(math.floor(start + j * stride + 0.5))
    return out


@kernel
def _frame_masks_kernel(depths: np.ndarray, fx: np.ndarray, fy: np.ndarray,
                        ranges: np.ndarray, starts: np.ndarray, r: float) -> np.ndarray:
    """(F, h, w) bool: each frame's pixels to back-project (see :func:`_frame_masks`).

    depths: (F, h, w) float32, 0 = no depth; fx, fy: (F,) float64; ranges: (M, 4) int64 pixel
    ranges ``[u0, u1, v0, v1)`` of the boxes, frame f's at ``ranges[starts[f]:starts[f + 1]]``.
    The box's depth is the median of its valid depths as ``np.median`` of float32 gives it
    (the middle value, or the float32 mean of the two middle ones).
    """
    nf, h, w = depths.shape
    out = np.zeros((nf, h, w), dtype=np.bool_)
    buf = np.empty(h * w, dtype=np.float32)
    for f in range(nf):
        for k in range(starts[f], starts[f + 1]):
            u0, u1, v0, v1 = ranges[k, 0], ranges[k, 1], ranges[k, 2], ranges[k, 3]
            if u1 <= u0 or v1 <= v0:
                continue
            n = 0
            for v in range(v0, v1):
                for u in range(u0, u1):
                    x = depths[f, v, u]
                    if x > 0:
                        buf[n] = x
                        n += 1
            if n == 0:
                continue
            vals = np.sort(buf[:n])
            if n % 2 == 1:
                d = np.float64(vals[n // 2])
            else:
                d = np.float64((vals[n // 2 - 1] + vals[n // 2]) / np.float32(2.0))
            us = _grid_kernel(u0, u1, max(1.0, fx[f] * r / d))
            vs = _grid_kernel(v0, v1, max(1.0, fy[f] * r / d))
            for v in vs:
                for u in us:
                    if depths[f, v, u] > 0:
                        out[f, v, u] = True
    return out


def _pixel_ranges(boxes: np.ndarray | None, w: int, h: int) -> np.ndarray:
    """(M, 4) int64 ``[u0, u1, v0, v1)`` of the pixels inside each box (the whole image for
    None): pixel u is inside [x0, x1) when its centre u + 0.5 is, u in
    [ceil(x0 - .5), ceil(x1 - .5))."""
    if boxes is None:
        return np.array([[0, w, 0, h]], dtype=np.int64)
    pix = np.ceil(np.asarray(boxes, np.float64).reshape(-1, 4) - 0.5).astype(np.int64)
    return pix[:, [0, 2, 1, 3]]


def _frame_masks(depths: np.ndarray, Ks: np.ndarray, boxes: Sequence[np.ndarray | None],
                 r: float) -> np.ndarray:
    """(F, h, w) bool: the grid pixels of every box with valid depth, per frame.

    depths: (F, h, w) float32 validated; Ks: (F, 3, 3); boxes: per frame the clipped (M, 4)
    boxes or None for the whole image. Per box, ``d`` is the median valid depth inside it; the
    grid strides are ``fx * r / d`` and ``fy * r / d`` (at least 1), centred in the box;
    overlapping boxes mark a pixel once.
    """
    nf, h, w = depths.shape
    per = [_pixel_ranges(b, w, h) for b in boxes]
    starts = np.concatenate([[0], np.cumsum([len(p) for p in per])]).astype(np.int64)
    ranges = np.concatenate(per) if per else np.zeros((0, 4), np.int64)
    Ks = np.asarray(Ks, np.float64).reshape(nf, 3, 3)
    return _frame_masks_kernel(np.ascontiguousarray(depths, np.float32),
                               np.ascontiguousarray(Ks[:, 0, 0]), np.ascontiguousarray(Ks[:, 1, 1]),
                               np.ascontiguousarray(ranges, np.int64), starts, float(r))


def _back_project(depths: np.ndarray, Ks: np.ndarray, poses: np.ndarray, masks: np.ndarray
                  ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The masked pixels of every frame as world points: ``(points (n, 3) float32 world,
    pixels (n, 2) float32 pixel centres, frame (n,) int32)``, frame after frame, row-major
    within a frame (:func:`_back_project_kernel`; the same bits as the per-frame matrix
    products of ``runtime.reference.back_project_reference``, which a test holds).

    depths: (F, h, w) float32 metres; Ks: (F, 3, 3) float64; poses: (F, 4, 4) float64
    camera-to-world; masks: (F, h, w) bool."""
    kinv = np.linalg.inv(np.asarray(Ks, np.float64).reshape(-1, 3, 3))
    return _back_project_kernel(np.ascontiguousarray(depths, np.float32),
                                np.ascontiguousarray(kinv),
                                np.ascontiguousarray(poses, np.float64).reshape(-1, 4, 4),
                                np.ascontiguousarray(masks, np.bool_))


@kernel
def _back_project_kernel(depths: np.ndarray, kinv: np.ndarray, poses: np.ndarray,
                         masks: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """:func:`_back_project` in one pass: per pixel the ray ``K^-1 [u + .5, v + .5, 1]``
    times the depth, then ``R x + t``, in float64 and in the order of a matrix product's
    terms, cast to float32."""
    nf, h, w = masks.shape
    n = 0
    for f in range(nf):
        for v in range(h):
            for u in range(w):
                n += masks[f, v, u]
    points = np.empty((n, 3), dtype=np.float32)
    pixels = np.empty((n, 2), dtype=np.float32)
    frame = np.empty(n, dtype=np.int32)
    i = 0
    for f in range(nf):
        k = kinv[f]
        pose = poses[f]
        for v in range(h):
            pv = v + 0.5
            for u in range(w):
                if not masks[f, v, u]:
                    continue
                pu = u + 0.5
                d = np.float64(depths[f, v, u])
                cx = (pu * k[0, 0] + pv * k[0, 1] + k[0, 2]) * d
                cy = (pu * k[1, 0] + pv * k[1, 1] + k[1, 2]) * d
                cz = (pu * k[2, 0] + pv * k[2, 1] + k[2, 2]) * d
                for a in range(3):
                    points[i, a] = np.float32(cx * pose[a, 0] + cy * pose[a, 1]
                                              + cz * pose[a, 2] + pose[a, 3])
                pixels[i, 0] = np.float32(pu)
                pixels[i, 1] = np.float32(pv)
                frame[i] = f
                i += 1
    return points, pixels, frame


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
    masks = _frame_masks(d[None], Kd[None], [b], rr)
    pts, pix, _ = _back_project(d[None], Kd[None], p[:1], masks)
    return pts, pix


_CELL_MARGIN = 1.0 + 1e-6
"""Hash cells are this much wider than ``r``: two points closer than ``r`` then always lie in
the same or adjacent cells, whatever the rounding of ``x / cell``."""

_CELL_BITS = 21  # bits of each cell index in a hash key (three of them in an int64)


@kernel
def _cell_key(cx: int, cy: int, cz: int) -> int:
    return (cx << (2 * _CELL_BITS)) | (cy << _CELL_BITS) | cz


@kernel
def _near_kept(points: np.ndarray, i: int, cells: np.ndarray, keys: np.ndarray,
               heads: np.ndarray, nxt: np.ndarray, bits: int, r: float) -> bool:
    """Whether a kept point lies closer than ``r`` to ``points[i]``: the 27 cells around
    its own, each cell's kept points walked from ``heads`` along ``nxt``."""
    px = np.float64(points[i, 0])
    py = np.float64(points[i, 1])
    pz = np.float64(points[i, 2])
    for dx in range(-1, 2):
        for dy in range(-1, 2):
            for dz in range(-1, 2):
                key = _cell_key(cells[i, 0] + dx, cells[i, 1] + dy, cells[i, 2] + dz)
                j = heads[find_slot(keys, key, bits)]  # -1 for an empty slot
                while j >= 0:
                    ex = px - np.float64(points[j, 0])
                    ey = py - np.float64(points[j, 1])
                    ez = pz - np.float64(points[j, 2])
                    if math.sqrt(ex * ex + ey * ey + ez * ez) < r:
                        return True
                    j = nxt[j]
    return False


@kernel
def _dedup_kernel(points: np.ndarray, starts: np.ndarray, r: float) -> np.ndarray:
    """(N,) bool: True for the points that lie at least ``r`` from every kept point of the
    earlier frames; a point is kept when it is True.

    points: (N, 3) float32, the frames' candidates one frame after another; starts: (F + 1,)
    int64, frame f's candidates are ``points[starts[f]:starts[f + 1]]``.

    A spatial hash of the kept points (cells of ``r * _CELL_MARGIN``, open addressing, one
    linked list of points per cell): each candidate looks at the 27 cells around its own.
    Distances are those of :func:`runtime.reference.dedup_reference` (float64 differences,
    ``sqrt(dx^2 + dy^2 + dz^2) < r``), so the kept set is the same.
    """
    n = points.shape[0]
    keep = np.ones(n, dtype=np.bool_)
    bits = table_bits(n)
    keys = np.full(1 << bits, EMPTY, dtype=np.int64)  # cell keys (>= 0: cells start at 1)
    heads = np.full(1 << bits, -1, dtype=np.int64)  # each cell's last kept point
    nxt = np.full(n, -1, dtype=np.int64)  # the kept point before it in the same cell
    cells = np.empty((n, 3), dtype=np.int64)
    cell = r * _CELL_MARGIN
    lo3 = np.empty(3, dtype=np.float64)
    for a in range(3):
        lo3[a] = np.float64(points[:, a].min())
    for i in range(n):  # from 1: the cells around a point never go below 0
        for a in range(3):
            cells[i, a] = np.int64(math.floor((np.float64(points[i, a]) - lo3[a]) / cell)) + 1
    for f in range(starts.shape[0] - 1):
        lo, hi = starts[f], starts[f + 1]
        for i in range(lo, hi):
            keep[i] = not _near_kept(points, i, cells, keys, heads, nxt, bits, r)
        for i in range(lo, hi):  # this frame's kept points join the set for the next frames
            if not keep[i]:
                continue
            key = _cell_key(cells[i, 0], cells[i, 1], cells[i, 2])
            slot = find_slot(keys, key, bits)
            keys[slot] = key
            nxt[i] = heads[slot]
            heads[slot] = i
    return keep


def dedup_across_frames(points: np.ndarray, starts: np.ndarray, r: float) -> np.ndarray:
    """(N,) bool: which of the frames' candidate points to keep (step 2 of the module doc).

    points: (N, 3) float32 world, one frame's candidates after another; starts: (F + 1,) int
    offsets of the frames in ``points``; r: metres. A candidate is dropped when a point kept
    from an earlier frame lies closer than ``r``; points of one frame never drop each other.
    Compiled (numba, :func:`_dedup_kernel`); ``scatterdet bench``'s kernel table times it
    against the brute-force reference and one cKDTree rebuilt per frame. It replaced a forest
    of cKDTrees (one per merged block of frames): the same kept set, and on the benchmark's
    50-frame scene the whole of :func:`scatter_points` (with the compiled frame masks) took
    18 ms instead of 60 (this machine, 2 cores, both shared with a training run).
    """
    pts = np.ascontiguousarray(points, dtype=np.float32).reshape(-1, 3)
    st = np.ascontiguousarray(starts, dtype=np.int64)
    if st.ndim != 1 or st.size < 1 or st[0] != 0 or st[-1] != pts.shape[0] or (
            np.diff(st) < 0).any():
        raise ValueError(f"starts must rise from 0 to the number of points ({pts.shape[0]}), "
                         f"got {st.tolist()[:8]}")
    if pts.shape[0] == 0:
        return np.zeros(0, dtype=bool)
    if not np.isfinite(pts).all():
        raise ValueError("points hold NaN or inf")
    extent = float((pts.max(axis=0).astype(np.float64) - pts.min(axis=0)).max())
    if extent / (r * _CELL_MARGIN) >= (1 << _CELL_BITS) - 3:
        raise ValueError(f"the points span {extent:.1f} m: more than {(1 << _CELL_BITS) - 3} "
                         f"cells of r = {r} m along one axis, the dedup's hash keys")
    return _dedup_kernel(pts, st, float(r))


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
    are drawn without replacement (:func:`stable_draw`) and kept in their original order. No valid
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
    checked = [validate_depth(d_all[f], f"depths[{f}]") for f in range(n_frames)]
    Ks_ok = [validate_intrinsics(K_all[f], f"Ks[{f}]") for f in range(n_frames)]
    b_ok = [None if boxes is None else _check_boxes(boxes[f], (w, h), f"boxes[{f}]")
            for f in range(n_frames)]
    d_ok = np.stack(checked) if n_frames else np.zeros((0, h, w), np.float32)
    K_ok = np.stack(Ks_ok) if n_frames else np.zeros((0, 3, 3))
    masks = _frame_masks(d_ok, K_ok, b_ok, rr) if n_frames else np.zeros((0, h, w), bool)
    points, pixels, frame = _back_project(d_ok, K_ok, p_all, masks)
    if not len(points):
        return ScatteredPoints(points=points, frame=frame, pixels=pixels)
    starts = np.searchsorted(frame, np.arange(n_frames + 1))  # frame f's points: a run
    sel = dedup_across_frames(points, starts, rr)
    points, pixels, frame = points[sel], pixels[sel], frame[sel]
    if points.shape[0] > p_max:
        pick = stable_draw(frame, pixels, int(p_max), rng)
        points, pixels, frame = points[pick], pixels[pick], frame[pick]
    return ScatteredPoints(points=points, frame=frame, pixels=pixels)


def stable_draw(frame: np.ndarray, pixels: np.ndarray, count: int,
                rng: np.random.Generator) -> np.ndarray:
    """Indices, ascending, of ``count`` of the N points (``count <= N``) drawn uniformly
    without replacement: each point gets a pseudo-random key from its identity (its frame and
    source pixel) and one seed from ``rng``, and the ``count`` smallest keys are kept.

    Unlike a draw by position (``rng.choice``), a point that joins or leaves the candidates
    changes at most one pick, so two runs whose depth differs by rounding (the dedup then
    keeps a point more or less) draw nearly the same points.

    frame: (N,) frame index of each point; pixels: (N, 2) ``(u, v)`` pixel centres.
    """
    n = int(frame.shape[0])
    if not 0 <= count <= n:
        raise ValueError(f"count must be in [0, {n}], got {count}")
    if count == n:
        return np.arange(n)
    seed = int(rng.integers(0, np.iinfo(np.int64).max))
    uv = np.floor(np.asarray(pixels, np.float64)).astype(np.uint64)  # (N, 2)
    ident = ((np.asarray(frame).astype(np.uint64) << np.uint64(40))
             | (uv[:, 1] << np.uint64(20)) | uv[:, 0])
    keys = mix64(ident, seed)
    return np.sort(np.argpartition(keys, count - 1)[:count]) if count else np.zeros(0, np.int64)
