"""Greedy non-maximum suppression of oriented 3D boxes by exact 3D IoU.

Boxes follow ``shared/FORMAT.md`` "Oriented 3D boxes" (see :mod:`runtime.boxes`).

Algorithm: one greedy pass over all boxes in descending score, in which boxes of different
labels never suppress each other (the per-label greedy NMS, interleaved by score). It stops as
soon as ``max_keep`` boxes are kept: whatever comes after could only be kept below the cut. The
pass walks the boxes in blocks of ``_ROW_BLOCK`` positions, two steps per block:

1. the block's boxes still alive are resolved among themselves: their suppression matrix
   within the block, then the greedy walk over it keeps some of them;
2. the boxes kept in the block suppress the alive boxes after it.

Each step asks :func:`_suppressing` for a suppression matrix, which computes the exact IoU only
where a cheap bound cannot rule it out: same label, axis-aligned rectangles around the two
rotated footprints (grown by :data:`_SLACK`) and z ranges that overlap, and an IoU bound
(rectangle overlap, at most the smaller footprint, times the z overlap, over the union it
implies) that reaches the threshold less :data:`_SLACK`. The pairs left get their IoU from
:func:`runtime.boxes.box_iou_3d_pairs` (slice integration) in one vectorised call; a pair
within :data:`_TIE` of the threshold is decided by the polygon clip of
:func:`runtime.boxes.box_iou_3d` itself.

Why (issue 13): proposals crowd on objects. The previous scheme, kept as
:func:`runtime.reference.nms_blocked_reference`, clipped every alive row of a 64-box block
against every later box of its label whose circumscribed circle reached it: tens of thousands
of polygon clips for a 1024-proposal scene, 60-100 ms. Here the bound leaves a few thousand
pairs, resolving a block internally first spares the rows of boxes that their own block
suppresses, and slice integration is several times cheaper per pair than clipping. The bound
only skips pairs whose exact IoU cannot exceed the threshold and near-ties get the clip's own
arithmetic, so the kept set is the previous one; the tests hold it equal to both references
on random and adversarial inputs (duplicates, identical boxes, ties, IoU on the threshold).
"""

from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np
from numpy.typing import ArrayLike, NDArray

from runtime.boxes import box_iou_3d_pairs, validate_boxes

__all__ = ["fuse_centres", "merge_passes", "rotated_nms_3d"]

# Positions per block of the greedy pass (128 measured fastest among 48-384 on the proposals of
# 12 generated scenes, 1024 each: fewer blocks mean fewer calls, larger ones more pairs).
_ROW_BLOCK = 128

# Margin of the pre-check: footprint rectangles grow by this (metres) and the IoU bound must
# reach the threshold less this, so that rounding in the bound or in the exact clip (about
# 1e-15 here) can never skip a pair the exact IoU would suppress.
_SLACK = 1e-9

# Pairs whose slice-integrated IoU is this close to the threshold are decided by the polygon
# clip of runtime.boxes.box_iou_3d instead (the two agree to about 1e-15), so that a box on
# the threshold is kept or suppressed exactly as box_iou_3d says.
_TIE = 1e-9


def rotated_nms_3d(
    boxes: ArrayLike,
    scores: ArrayLike,
    labels: ArrayLike | None,
    iou_threshold: float,
    max_keep: int | None = None,
) -> NDArray[np.int64]:
    """Greedy NMS in descending score, class-aware when labels are given.

    A box is suppressed when its 3D IoU with a kept box of higher score (and the same label,
    when labels are given) is strictly greater than ``iou_threshold``. Equal scores keep the
    lower index first.

    Args:
        boxes: (N, 7) ``[x, y, z, dx, dy, dz, yaw]``, world frame, metres and radians.
        scores: (N,) finite float confidences; higher is better.
        labels: (N,) integer class ids, or None for class-agnostic suppression.
        iou_threshold: in [0, 1]; 0 suppresses any box that overlaps a kept one at all.
        max_keep: keep at most this many (the first ``max_keep`` of the full result, which
            the pass stops at); None keeps all.

    Returns:
        keep: (K,) int64 indices into ``boxes`` of the kept boxes, in descending score.

    Raises:
        ValueError: ``boxes`` fails :func:`runtime.boxes.validate_boxes`, ``scores`` or
            ``labels`` do not have shape (N,), scores are not finite, labels are not integers,
            ``iou_threshold`` is outside [0, 1], or ``max_keep`` is negative.
    """
    box_array = validate_boxes(boxes)
    n = len(box_array)
    score_array = np.asarray(scores, dtype=np.float64)
    if score_array.shape != (n,):
        raise ValueError(f"scores must have shape ({n},) to match boxes, got {score_array.shape}")
    if not np.isfinite(score_array).all():
        raise ValueError("scores must be finite")
    if labels is None:
        label_array = np.zeros(n, dtype=np.int64)
    else:
        label_array = np.asarray(labels)
        if label_array.shape != (n,):
            raise ValueError(
                f"labels must have shape ({n},) to match boxes, got {label_array.shape}"
            )
        if n and not np.issubdtype(label_array.dtype, np.integer):
            raise ValueError(f"labels must be integers, got dtype {label_array.dtype}")
    threshold = float(iou_threshold)
    if not (math.isfinite(threshold) and 0.0 <= threshold <= 1.0):
        raise ValueError(f"iou_threshold must be in [0, 1], got {iou_threshold}")
    limit = n if max_keep is None else int(max_keep)
    if limit < 0:
        raise ValueError(f"max_keep must be >= 0 or None, got {max_keep}")

    order = np.argsort(-score_array, kind="stable")  # (N,) descending score, ties by index
    kept = _greedy_keep(box_array[order], label_array[order], threshold, limit)
    return order[kept].astype(np.int64)


class _Bounds(NamedTuple):
    """What the pre-check needs per box, for (n, 7) boxes: footprint rectangles' and z
    ranges' (n,) ends, metres; (n,) footprint areas, m^2; (n,) volumes, m^3."""

    lo_x: NDArray[np.float64]
    hi_x: NDArray[np.float64]
    lo_y: NDArray[np.float64]
    hi_y: NDArray[np.float64]
    lo_z: NDArray[np.float64]
    hi_z: NDArray[np.float64]
    area: NDArray[np.float64]
    volume: NDArray[np.float64]

    @classmethod
    def of(cls, boxes: NDArray[np.float64]) -> _Bounds:
        cos, sin = np.abs(np.cos(boxes[:, 6])), np.abs(np.sin(boxes[:, 6]))
        half_x = 0.5 * (boxes[:, 3] * cos + boxes[:, 4] * sin) + _SLACK  # (n,) metres
        half_y = 0.5 * (boxes[:, 3] * sin + boxes[:, 4] * cos) + _SLACK
        area = boxes[:, 3] * boxes[:, 4]
        return cls(lo_x=boxes[:, 0] - half_x, hi_x=boxes[:, 0] + half_x,
                   lo_y=boxes[:, 1] - half_y, hi_y=boxes[:, 1] + half_y,
                   lo_z=boxes[:, 2] - 0.5 * boxes[:, 5], hi_z=boxes[:, 2] + 0.5 * boxes[:, 5],
                   area=area, volume=area * boxes[:, 5])


def _suppressing(boxes: NDArray[np.float64], labels: NDArray[np.integer], bounds: _Bounds,
                 threshold: float, rows: NDArray[np.int64], cols: NDArray[np.int64],
                 later_only: bool) -> NDArray[np.bool_]:
    """(r, c) bool: box ``rows[k]`` would suppress box ``cols[m]`` (same label, exact 3D IoU
    greater than ``threshold``; with ``later_only`` also ``cols[m] > rows[k]``). Exact IoUs
    are computed only for the pairs the bound leaves (see the module doc)."""
    b = bounds
    same = labels[rows][:, None] == labels[cols][None, :]  # (r, c)
    if later_only:
        same &= cols[None, :] > rows[:, None]
    pr, pc = np.nonzero(same)  # (Q,) each
    i, j = rows[pr], cols[pc]
    overlap_x = np.minimum(b.hi_x[i], b.hi_x[j]) - np.maximum(b.lo_x[i], b.lo_x[j])  # (Q,) m
    overlap_y = np.minimum(b.hi_y[i], b.hi_y[j]) - np.maximum(b.lo_y[i], b.lo_y[j])
    overlap_z = np.minimum(b.hi_z[i], b.hi_z[j]) - np.maximum(b.lo_z[i], b.lo_z[j])
    meet = np.flatnonzero((overlap_x > 0) & (overlap_y > 0) & (overlap_z > 0))
    im, jm = i[meet], j[meet]
    bound = np.minimum(overlap_x[meet] * overlap_y[meet],
                       np.minimum(b.area[im], b.area[jm])) * overlap_z[meet]  # (Q,) m^3
    # IoU bound = bound / (volume_i + volume_j - bound) >= threshold - slack, divided out
    reach = meet[bound >= (threshold - _SLACK) * (b.volume[im] + b.volume[jm] - bound)]
    pr, pc, i, j = pr[reach], pc[reach], i[reach], j[reach]  # (Q',) need the exact IoU
    out = np.zeros((rows.size, cols.size), dtype=bool)
    if pr.size:
        iou = box_iou_3d_pairs(boxes[i], boxes[j])  # (Q',) by slice integration
        tie = np.flatnonzero(np.abs(iou - threshold) <= _TIE)
        if tie.size:
            iou[tie] = box_iou_3d_pairs(boxes[i[tie]], boxes[j[tie]], clip=True)
        hit = iou > threshold
        out[pr[hit], pc[hit]] = True
    return out


def _greedy_keep(
    boxes: NDArray[np.float64], labels: NDArray[np.integer], threshold: float, limit: int
) -> NDArray[np.int64]:
    """Greedy NMS of (n, 7) boxes already sorted by descending score, at most ``limit`` kept;
    returns the kept positions in order (see the module doc)."""
    n = len(boxes)
    kept: list[int] = []
    if n == 0 or limit == 0:
        return np.zeros(0, dtype=np.int64)
    bounds = _Bounds.of(boxes)
    alive = np.ones(n, dtype=bool)
    for start in range(0, n, _ROW_BLOCK):
        stop = min(n, start + _ROW_BLOCK)
        rows = start + np.flatnonzero(alive[start:stop])  # (r,) alive in the block
        if rows.size == 0:
            continue
        inner = _suppressing(boxes, labels, bounds, threshold, rows, rows, True)  # (r, r)
        block_kept = []
        for k, row in enumerate(rows.tolist()):
            if alive[row]:  # kept: no earlier kept box suppressed it
                block_kept.append(row)
                kept.append(row)
                if len(kept) == limit:
                    return np.array(kept, dtype=np.int64)
                alive[rows[inner[k]]] = False
        cols = stop + np.flatnonzero(alive[stop:])  # (c,) alive after the block
        if cols.size:
            outer = _suppressing(boxes, labels, bounds, threshold,
                                 np.array(block_kept, dtype=np.int64), cols, False)  # (k, c)
            alive[cols[outer.any(axis=0)]] = False
    return np.array(kept, dtype=np.int64)


def fuse_centres(boxes: ArrayLike, scores: ArrayLike, labels: ArrayLike, kept: ArrayLike,
                 threshold: float) -> NDArray[np.float64]:
    """The kept boxes with each centre moved to the score-weighted mean centre of every box of
    its label that overlaps it by a 3D IoU greater than ``threshold`` (itself included).

    A box the NMS keeps is the single highest-scoring proposal of its neighbourhood; the
    proposals it suppressed, and its overlapping neighbours, are further estimates of the same
    centre, and their weighted mean is a better one (weighted box fusion, Solovyev et al.,
    2021, applied to the centre only). The pairs are found with the NMS's own pre-check, so
    only overlapping boxes get an exact IoU.

    boxes: (N, 7) all candidates; scores: (N,) weights, >= 0; labels: (N,) int; kept: (K,)
    indices into them; threshold in [0, 1). Returns (K, 7) float64: the kept boxes, centres
    fused, sizes and yaws unchanged. A box whose weights sum to 0 keeps its own centre.
    """
    box_array = validate_boxes(boxes)
    n = len(box_array)
    score_array = np.asarray(scores, dtype=np.float64).reshape(-1)
    label_array = np.asarray(labels).reshape(-1)
    rows_all = np.asarray(kept, dtype=np.int64).reshape(-1)
    if score_array.shape != (n,) or label_array.shape != (n,):
        raise ValueError(f"scores and labels must hold one value per box ({n}), got "
                         f"{score_array.shape} and {label_array.shape}")
    if rows_all.size and (rows_all.min() < 0 or rows_all.max() >= n):
        raise ValueError(f"kept indices must lie in [0, {n}), got {rows_all.min()}.."
                         f"{rows_all.max()}")
    if not (isinstance(threshold, (int, float)) and 0.0 <= float(threshold) < 1.0):
        raise ValueError(f"threshold must lie in [0, 1), got {threshold!r}")
    if not (np.isfinite(score_array).all() and (score_array >= 0).all()):
        raise ValueError("scores must be finite and >= 0")
    out = box_array[rows_all].copy()
    if rows_all.size == 0:
        return out
    bounds = _Bounds.of(box_array)
    cols = np.arange(n, dtype=np.int64)
    for start in range(0, rows_all.size, _ROW_BLOCK):
        rows = rows_all[start:start + _ROW_BLOCK]
        near = _suppressing(box_array, label_array, bounds, float(threshold), rows, cols, False)
        near[np.arange(rows.size), rows] = True  # (r, N) itself included
        weight = near * score_array[None, :]  # (r, N)
        total = weight.sum(axis=1)  # (r,)
        ok = total > 0
        fused = (weight @ box_array[:, :3])[ok] / total[ok, None]  # (r', 3) metres
        out[start + np.flatnonzero(ok), :3] = fused
    return out


def merge_passes(boxes: ArrayLike, scores: ArrayLike, labels: ArrayLike, passes: ArrayLike,
                 n_passes: int, iou_threshold: float
                 ) -> tuple[NDArray[np.int64], NDArray[np.float64], NDArray[np.float64]]:
    """The detections of ``n_passes`` runs over the same scene (each its own random draw of
    points) merged into one set: greedy clusters of one label around the highest-scoring box
    not yet taken, the box's 3D IoU with its cluster's head greater than ``iou_threshold``
    (:func:`rotated_nms_3d`'s rule; each box joins the first head, by score, that would
    suppress it). Each pass gives a cluster at most one member, its best; the merged score is
    the sum of those members' scores over ``n_passes`` (a pass that did not see the object
    adds 0, so what every draw finds outranks what one draw happened to find), and the merged
    centre their score-weighted mean; size and yaw are the head's. This is weighted box fusion
    (Solovyev et al., 2021) over the draws, which the NMS inside each pass cannot do.

    boxes: (N, 7) every pass's detections, world frame; scores: (N,) >= 0; labels: (N,) int;
    passes: (N,) int in [0, n_passes), the pass of each box; n_passes >= 1; iou_threshold
    in [0, 1). Returns (heads (K,) int64 indices into the inputs, in descending merged
    score; boxes (K, 7) float64, the heads with merged centres; scores (K,) float64).
    """
    box_array = validate_boxes(boxes)
    n = len(box_array)
    score_array = np.asarray(scores, dtype=np.float64).reshape(-1)
    label_array = np.asarray(labels).reshape(-1)
    pass_array = np.asarray(passes).reshape(-1)
    if score_array.shape != (n,) or label_array.shape != (n,) or pass_array.shape != (n,):
        raise ValueError(f"scores, labels and passes must hold one value per box ({n}), got "
                         f"{score_array.shape}, {label_array.shape} and {pass_array.shape}")
    if isinstance(n_passes, bool) or not isinstance(n_passes, (int, np.integer)) or n_passes < 1:
        raise ValueError(f"n_passes must be an integer >= 1, got {n_passes!r}")
    if n and not (np.issubdtype(pass_array.dtype, np.integer)
                  and pass_array.min() >= 0 and pass_array.max() < n_passes):
        raise ValueError(f"passes must be integers in [0, {n_passes})")
    if not (isinstance(iou_threshold, (int, float)) and 0.0 <= float(iou_threshold) < 1.0):
        raise ValueError(f"iou_threshold must lie in [0, 1), got {iou_threshold!r}")
    if not (np.isfinite(score_array).all() and (score_array >= 0).all()):
        raise ValueError("scores must be finite and >= 0")
    if n == 0:
        return np.zeros(0, np.int64), np.zeros((0, 7)), np.zeros(0)
    heads = rotated_nms_3d(box_array, score_array, label_array, float(iou_threshold))  # (K,)
    near = _suppressing(box_array, label_array, _Bounds.of(box_array), float(iou_threshold),
                        heads, np.arange(n, dtype=np.int64), False)  # (K, N)
    near[np.arange(heads.size), heads] = True
    # a suppressed box joins the first head that suppresses it; the NMS kept every head
    # because no earlier head did, so a head's first row is its own
    cluster = np.where(near.any(axis=0), near.argmax(axis=0), -1)  # (N,) row in heads
    order = np.argsort(-score_array, kind="stable")
    order = order[cluster[order] >= 0]  # members, best first
    key = cluster[order] * n_passes + pass_array[order]
    _, first = np.unique(key, return_index=True)
    best = order[first]  # (M,) each cluster's best member of each pass
    rows = cluster[best]
    k = heads.size
    total = np.bincount(rows, weights=score_array[best], minlength=k)  # (K,)
    merged = box_array[heads].copy()
    ok = total > 0
    for axis in range(3):
        moment = np.bincount(rows, weights=score_array[best] * box_array[best, axis],
                             minlength=k)
        merged[ok, axis] = moment[ok] / total[ok]
    merged_scores = total / n_passes
    rank = np.argsort(-merged_scores, kind="stable")
    return heads[rank], merged[rank], merged_scores[rank]
