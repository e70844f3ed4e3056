"""Plain references of the glue kernels: slow, obvious implementations that the tests hold the
runtime's fast paths equal to, and that ``scatterdet bench`` times them against.

- :func:`frame_mask_reference`: the pixels that :func:`runtime.scatter.scatter_frame` picks in
  one frame (per box the median valid depth, the ``f * r / d`` grid), in numpy, box by box.
- :func:`dedup_reference`: the cross-frame KNN dedup of :func:`runtime.scatter.scatter_points`
  by brute-force distances to every point kept so far (numpy, in row blocks), on the pixels of
  :func:`frame_mask_reference`.
- :func:`voxel_maps_reference`: voxelisation and the U-Net index maps of
  :func:`runtime.voxelize.voxelize` / :func:`runtime.voxelize.build_unet_maps` with Python
  dicts and sets, one voxel at a time.
- :func:`centroid_offsets_reference`: the neighbourhood centroids of
  :func:`runtime.geometry.centroid_offsets` from numpy summed-area tables.
- :func:`fps_reference`: farthest point sampling in plain numpy (it lives beside the compiled
  path in :mod:`runtime.sampling`).
- :func:`nms_reference`: textbook greedy rotated 3D NMS, one box at a time.
- :func:`nms_blocked_reference`: the blocked NMS that :func:`runtime.nms.rotated_nms_3d` was
  before its bird's-eye pre-check and early stop (issue 13): the tests hold the runtime's kept
  set equal to it, and the benchmark times the runtime against it.

- :func:`visible_views_reference`: the occlusion test of
  :func:`runtime.visibility.visible_views`, frame by frame with whole-array numpy (the
  projections as matrix products, the four bilinear taps gathered by fancy indexing).
- :func:`fit_boxes_reference`: the Gauss-Newton steps of :func:`runtime.refine.fit_boxes` in
  numpy, every box and frame at once through :func:`runtime.refine.rects_jacobian`.

None of these is used at inference. Torch-free.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from runtime.boxes import box_iou_3d
from runtime.geometry import CENTROID_CELL
from runtime.keyframes import validate_pose_array
from runtime.sampling import _fps_reference as fps_reference
from runtime.scatter import _check_boxes
from runtime.scene import validate_depth, validate_intrinsics
from runtime.visibility import MIN_Z

__all__ = [
    "VoxelMapsReference",
    "back_project_reference",
    "centroid_offsets_reference",
    "dedup_reference",
    "fps_reference",
    "frame_mask_reference",
    "nms_blocked_reference",
    "nms_reference",
    "visible_views_reference",
    "voxel_maps_reference",
]

_BLOCK_PAIRS = 4_000_000  # distances computed at once by dedup_reference (~100 MB of float64)


def centroid_offsets_reference(points: np.ndarray, radii: tuple[float, ...] | list[float],
                               cell: float = CENTROID_CELL) -> np.ndarray:
    """:func:`runtime.geometry.centroid_offsets` in numpy (dense grids of counts and coordinate
    sums, summed-area tables by ``cumsum``, 8 corners gathered per radius): the formulation the
    compiled kernel replaced, which the tests hold it equal to bit for bit."""
    p = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    out = np.zeros((len(p), 3 * len(radii)), np.float32)
    if len(p) == 0 or len(radii) == 0:
        return out
    lo = p.min(axis=0)
    rel = p - lo
    idx = np.floor(rel / cell).astype(np.int64)  # (P, 3) grid cells
    shape = idx.max(axis=0) + 1
    dims = tuple(int(v) for v in shape)
    flat = np.ravel_multi_index(tuple(idx.T), dims)
    size = int(np.prod(shape))
    # (4, X+1, Y+1, Z+1): count, x, y, z sums, each cumulated over the three axes, zero-padded
    table = np.zeros((4, *(d + 1 for d in dims)))
    for c, w in enumerate((None, rel[:, 0], rel[:, 1], rel[:, 2])):
        g = np.bincount(flat, weights=w, minlength=size).reshape(dims)
        table[c, 1:, 1:, 1:] = g.cumsum(0).cumsum(1).cumsum(2)
    for j, r in enumerate(radii):
        k = max(1, int(round(float(r) / cell)))
        a = np.maximum(idx - k, 0)  # (P, 3) first cell of the cube
        b = np.minimum(idx + k, shape - 1) + 1  # one past its last
        total = np.zeros((4, len(p)))
        for corner in range(8):
            pick = [(b if corner >> axis & 1 else a)[:, axis] for axis in range(3)]
            sign = (-1.0) ** (3 - bin(corner).count("1"))
            total += sign * table[:, pick[0], pick[1], pick[2]]
        centroid = total[1:].T / np.maximum(total[0], 1.0)[:, None]
        out[:, 3 * j:3 * j + 3] = ((centroid - rel) / float(r)).astype(np.float32)
    return out


def _grid_reference(lo: int, hi: int, stride: float) -> np.ndarray:
    length = hi - lo
    if length <= 0:
        return np.zeros(0, dtype=np.int64)
    n = int(math.floor((length - 1) / stride)) + 1
    start = ((length - 1) - (n - 1) * stride) / 2.0
    return lo + np.floor(start + np.arange(n) * stride + 0.5).astype(np.int64)


def frame_mask_reference(depth: np.ndarray, K: np.ndarray, boxes: np.ndarray | None,
                         r: float) -> np.ndarray:
    """(h, w) bool: the pixels of one frame that scattering back-projects.

    depth: (h, w) metres (0 = none); K: (3, 3) at depth resolution; boxes: (M, 4) depth pixels
    ``[x0, y0, x1, y1]`` or None for the whole image; r: metres. Per box, ``d`` is
    ``np.median`` of its valid depths and the grid of :func:`runtime.scatter._grid_kernel` is
    laid with strides ``max(1, f * r / d)``; only grid pixels with valid depth are kept.
    """
    d_img = validate_depth(depth, "depth")
    Kd = validate_intrinsics(K, "K")
    h, w = d_img.shape
    valid = d_img > 0
    mask = np.zeros((h, w), dtype=bool)
    if boxes is None:
        ranges = [(0, w, 0, h)]
    else:
        b = _check_boxes(boxes, (w, h), "boxes")
        pix = np.ceil(b - 0.5).astype(np.int64)
        ranges = [(int(a), int(c), int(bb), int(d)) for a, bb, c, d in pix]
    for u0, u1, v0, v1 in ranges:
        if u1 <= u0 or v1 <= v0:
            continue
        inside = d_img[v0:v1, u0:u1][valid[v0:v1, u0:u1]]
        if inside.size == 0:
            continue
        d = float(np.median(inside))
        us = _grid_reference(u0, u1, max(1.0, float(Kd[0, 0]) * r / d))
        vs = _grid_reference(v0, v1, max(1.0, float(Kd[1, 1]) * r / d))
        mask[np.ix_(vs, us)] = True
    return mask & valid


def back_project_reference(
    depth: np.ndarray, K: np.ndarray, pose: np.ndarray, mask: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """One frame's masked pixels as world points (n, 3) float32 and pixel centres (n, 2)
    float32, row-major, by matrix products: the reference of ``runtime.scatter._back_project``.
    """
    vs, us = np.nonzero(mask)  # row-major order
    uv = np.stack([us + 0.5, vs + 0.5], axis=1)  # (n, 2) float64 pixel centres
    d = depth[vs, us].astype(np.float64)  # (n,)
    rays = np.concatenate([uv, np.ones((uv.shape[0], 1))], axis=1) @ np.linalg.inv(K).T
    cam = rays * d[:, None]  # (n, 3) camera frame, metres
    world = cam @ pose[:3, :3].T + pose[:3, 3]  # (n, 3) world frame, metres
    return world.astype(np.float32), uv.astype(np.float32)


def dedup_reference(
    depths: np.ndarray,
    Ks: np.ndarray,
    poses: np.ndarray,
    boxes: Sequence[np.ndarray] | None,
    r: float,
) -> tuple[np.ndarray, np.ndarray]:
    """Scatter every frame and drop points closer than ``r`` to a point kept from an earlier
    frame, by brute-force distances (no tree, no sampling to ``p_max``).

    depths: (F, h, w) float32 metres; Ks: (F, 3, 3) at depth resolution; poses: (F, 4, 4)
    camera-to-world; boxes: per frame (M_f, 4) depth pixels, or None for whole images;
    r: metres. Returns (points (P, 3) float32 world, frame (P,) int32), frame order, the same
    as ``scatter_points`` with ``p_max`` at least P.
    """
    kept = np.zeros((0, 3), np.float64)
    out_pts, out_frame = [], []
    for f in range(depths.shape[0]):
        mask = frame_mask_reference(depths[f], Ks[f], None if boxes is None else boxes[f], r)
        pose, _ = validate_pose_array(np.asarray(poses[f], np.float64)[None], "pose")
        pts, _ = back_project_reference(validate_depth(depths[f], "depth"),
                                        validate_intrinsics(Ks[f], "K"), pose[0], mask)
        if kept.shape[0] and pts.shape[0]:
            near = np.zeros(pts.shape[0], dtype=bool)
            p64 = pts.astype(np.float64)
            step = max(1, _BLOCK_PAIRS // kept.shape[0])
            for i in range(0, p64.shape[0], step):
                d2 = ((p64[i : i + step, None, :] - kept[None]) ** 2).sum(-1)  # (b, kept)
                near[i : i + step] = (np.sqrt(d2) < r).any(axis=1)
            pts = pts[~near]
        kept = np.concatenate([kept, pts.astype(np.float64)])
        out_pts.append(pts)
        out_frame.append(np.full(pts.shape[0], f, dtype=np.int32))
    if not out_pts:
        return np.zeros((0, 3), np.float32), np.zeros(0, np.int32)
    return np.concatenate(out_pts).astype(np.float32), np.concatenate(out_frame)


@dataclass(frozen=True, eq=False)
class VoxelMapsReference:
    """What :func:`voxel_maps_reference` returns, in the conventions of ``runtime.voxelize``.

    point_to_voxel: (P,) int64; coords: per level (V_l, 3) int64 sorted lexicographically;
    neighbours: per level (V_l, 27) int64 (V_l where missing); down: per transition
    (V_{l+1}, 8) int64 (V_l where missing); up_parent, up_offset: per transition (V_l,) int64.
    """

    point_to_voxel: np.ndarray
    coords: tuple[np.ndarray, ...]
    neighbours: tuple[np.ndarray, ...]
    down: tuple[np.ndarray, ...]
    up_parent: tuple[np.ndarray, ...]
    up_offset: tuple[np.ndarray, ...]


_NEIGHBOURS = [(dx, dy, dz) for dx in (-1, 0, 1) for dy in (-1, 0, 1) for dz in (-1, 0, 1)]
_CHILDREN = [(dx, dy, dz) for dx in (0, 1) for dy in (0, 1) for dz in (0, 1)]


def voxel_maps_reference(points: np.ndarray, voxel_size: float, levels: int) -> VoxelMapsReference:
    """Voxelise points (P, 3) (metres) at ``voxel_size`` and build ``levels`` levels of
    neighbour / down / up maps, one voxel at a time with dicts (pure Python)."""
    vs = float(voxel_size)
    cells = [
        (math.floor(x / vs), math.floor(y / vs), math.floor(z / vs))
        for x, y, z in np.asarray(points, dtype=np.float64).tolist()
    ]
    level = sorted(set(cells))
    index = {c: i for i, c in enumerate(level)}
    point_to_voxel = np.array([index[c] for c in cells], dtype=np.int64)
    coords, neighbours, down, up_parent, up_offset = [], [], [], [], []
    for lv in range(int(levels)):
        n = len(level)
        coords.append(np.array(level, dtype=np.int64).reshape(-1, 3))
        neighbours.append(np.array(
            [[index.get((x + a, y + b, z + c), n) for a, b, c in _NEIGHBOURS]
             for x, y, z in level], dtype=np.int64).reshape(-1, 27))
        if lv == levels - 1:
            break
        parents = sorted({(x >> 1, y >> 1, z >> 1) for x, y, z in level})
        parent_index = {p: i for i, p in enumerate(parents)}
        down.append(np.array(
            [[index.get((2 * x + a, 2 * y + b, 2 * z + c), n) for a, b, c in _CHILDREN]
             for x, y, z in parents], dtype=np.int64).reshape(-1, 8))
        up_parent.append(np.array([parent_index[(x >> 1, y >> 1, z >> 1)] for x, y, z in level],
                                  dtype=np.int64))
        up_offset.append(np.array([4 * (x & 1) + 2 * (y & 1) + (z & 1) for x, y, z in level],
                                  dtype=np.int64))
        level, index = parents, parent_index
    return VoxelMapsReference(point_to_voxel=point_to_voxel, coords=tuple(coords),
                              neighbours=tuple(neighbours), down=tuple(down),
                              up_parent=tuple(up_parent), up_offset=tuple(up_offset))


def nms_reference(
    boxes: np.ndarray, scores: np.ndarray, labels: np.ndarray | None, threshold: float
) -> np.ndarray:
    """Textbook greedy NMS, one box at a time: walk boxes by descending score (ties: lower
    index first) and keep a box unless a kept box of the same label overlaps it with 3D IoU
    greater than ``threshold``. boxes: (N, 7); scores, labels: (N,). Returns kept (K,) int64."""
    n = len(boxes)
    lab = np.zeros(n, dtype=np.int64) if labels is None else np.asarray(labels)
    order = sorted(range(n), key=lambda i: (-float(scores[i]), i))
    iou = box_iou_3d(boxes, boxes) if n else np.zeros((0, 0))
    keep: list[int] = []
    for i in order:
        if all(not (iou[i, k] > threshold and lab[i] == lab[k]) for k in keep):
            keep.append(i)
    return np.array(keep, dtype=np.int64)


_NMS_ROW_BLOCK = 64  # rows per box_iou_3d call of nms_blocked_reference


def nms_blocked_reference(
    boxes: np.ndarray, scores: np.ndarray, labels: np.ndarray | None, threshold: float
) -> np.ndarray:
    """Greedy NMS as the runtime did it before issue 13: per label, in descending score (ties:
    lower index first), in blocks of 64 boxes; the boxes of a block still alive when it starts
    get their exact IoU rows against every later box of the label in one
    :func:`runtime.boxes.box_iou_3d` call, and the pass applies the rows of the boxes it keeps.
    boxes: (N, 7); scores, labels: (N,). Returns kept (K,) int64 in descending score."""
    n = len(boxes)
    box_array = np.asarray(boxes, dtype=np.float64).reshape(-1, 7)
    lab = np.zeros(n, dtype=np.int64) if labels is None else np.asarray(labels)
    order = np.argsort(-np.asarray(scores, dtype=np.float64), kind="stable")
    keep_mask = np.zeros(n, dtype=bool)
    for label in np.unique(lab):
        group = order[lab[order] == label]  # (n_g,) this label, descending score
        g = box_array[group]
        alive = np.ones(len(group), dtype=bool)
        for start in range(0, len(group), _NMS_ROW_BLOCK):
            rows = start + np.flatnonzero(alive[start : start + _NMS_ROW_BLOCK])
            if rows.size == 0:
                continue
            suppresses = box_iou_3d(g[rows], g[start:]) > threshold  # (r, n_g - start)
            for k, i in enumerate(rows):
                if alive[i]:
                    alive[i + 1 :] &= ~suppresses[k, i + 1 - start :]
        keep_mask[group[alive]] = True
    return order[keep_mask[order]].astype(np.int64)


def fit_boxes_reference(boxes: np.ndarray, prior: np.ndarray, targets: np.ndarray,
                        edges: np.ndarray, world_to_camera: np.ndarray, K: np.ndarray,
                        reg: np.ndarray, robust_px: float, steps: int,
                        hulls: np.ndarray | None = None) -> np.ndarray:
    """:func:`runtime.refine.fit_boxes` in numpy: (L, F * 4) residual and (L, F * 4, 7)
    Jacobian arrays, normal equations by batched matmul (the first formulation)."""
    from runtime.refine import rects_jacobian

    sub = np.array(boxes, dtype=np.float64, copy=True).reshape(-1, 7)
    if len(sub) == 0:  # as the compiled fit: nothing to fit
        return sub
    prior = np.asarray(prior, dtype=np.float64)
    K = np.broadcast_to(np.asarray(K, dtype=np.float64), (len(world_to_camera), 3, 3))
    for _ in range(steps):
        r0, j0 = rects_jacobian(sub, world_to_camera, K, hulls)
        res = np.where(edges, r0 - targets, 0.0).reshape(len(sub), -1)  # (L, F*4) pixels
        jac = np.where(edges[..., None], j0, 0.0).reshape(len(sub), -1, 7)  # (L, F*4, 7)
        wt = 1.0 / (1.0 + (res / robust_px) ** 2)  # Cauchy weights (L, F*4)
        jw = (jac * wt[..., None]).transpose(0, 2, 1)  # (L, 7, F*4)
        jtj = jw @ jac + np.diag(reg)  # (L, 7, 7)
        jtr = (jw @ res[..., None])[..., 0] + reg * (sub - prior)  # (L, 7)
        sub -= np.linalg.solve(jtj, jtr[..., None])[..., 0]
        sub[:, 3:6] = np.clip(sub[:, 3:6], 0.5 * prior[:, 3:6], 1.5 * prior[:, 3:6])
    return sub


def visible_views_reference(points: np.ndarray, frame: np.ndarray, depth: np.ndarray,
                            intrinsics: np.ndarray, poses: np.ndarray, tolerance: float,
                            min_z: float = MIN_Z) -> np.ndarray:
    """(P, F) float32 0/1 as :func:`runtime.visibility.visible_views`, one frame at a time."""
    pts = np.asarray(points, np.float64).reshape(-1, 3)
    src = np.asarray(frame).reshape(-1)
    num_frames, h, w = depth.shape
    far = np.where(np.isfinite(depth) & (depth > 0), depth, np.inf)
    out = np.zeros((len(pts), num_frames), np.float32)
    for f in range(num_frames):
        cam = (pts - poses[f, :3, 3]) @ poses[f, :3, :3]  # world -> camera f: R^T (x - t)
        pix = cam @ np.asarray(intrinsics[f], np.float64).T
        z = pix[:, 2]
        zs = np.where(z > min_z, z, 1.0)
        u, v = pix[:, 0] / zs, pix[:, 1] / zs
        inside = (z > min_z) & (u >= 0) & (u < w) & (v >= 0) & (v < h)
        x0 = np.clip(u - 0.5, 0, w - 1).astype(np.int64)
        y0 = np.clip(v - 0.5, 0, h - 1).astype(np.int64)
        x1, y1 = np.minimum(x0 + 1, w - 1), np.minimum(y0 + 1, h - 1)
        taps = np.stack([far[f, y0, x0], far[f, y0, x1], far[f, y1, x0], far[f, y1, x1]])
        out[:, f] = (inside & (z <= taps.max(axis=0) * (1.0 + tolerance))) | (src == f)
    return out
