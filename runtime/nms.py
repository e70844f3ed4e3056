"""Greedy non-maximum suppression of oriented 3D boxes by exact 3D IoU.

Boxes follow ``shared/FORMAT.md`` "Oriented 3D boxes" (see :mod:`runtime.boxes`).

Algorithm: boxes are split by label (one group for all when no labels are given, so boxes of
different labels never suppress each other) and each group is sorted by descending score. The
greedy pass walks a group in blocks of 64 boxes: the boxes of a block that are still alive when
the block starts get their IoU rows against all later boxes of the group in one vectorised
:func:`runtime.boxes.box_iou_3d` call, thresholded to booleans, and the pass then applies the
row of each box it keeps. Why: one call per kept box (the textbook top-versus-rest loop) pays
Python and validation overhead hundreds of times, while the full matrix computes rows of boxes
that end up suppressed and both halves of a symmetric matrix; the block scheme computes only
rows of boxes alive at their block's start and only against later boxes (about half the pairs,
fewer when much is suppressed), with 64 x n bytes of booleans at a time. ``box_iou_3d`` itself
skips pairs whose footprints or z ranges cannot touch, so sparse scenes are cheap.
"""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import ArrayLike, NDArray

from runtime.boxes import box_iou_3d, validate_boxes

__all__ = ["rotated_nms_3d"]

# Boxes whose IoU rows are computed together (one box_iou_3d call per block).
_ROW_BLOCK = 64


def rotated_nms_3d(
    boxes: ArrayLike,
    scores: ArrayLike,
    labels: ArrayLike | None,
    iou_threshold: float,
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

    Returns:
        keep: (K,) int64 indices into ``boxes`` of the kept boxes, in descending score.

    Raises:
        ValueError: ``boxes`` fails :func:`runtime.boxes.validate_boxes`, ``scores`` or
            ``labels`` do not have shape (N,), scores are not finite, labels are not integers,
            or ``iou_threshold`` is outside [0, 1].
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

    order = np.argsort(-score_array, kind="stable")  # (N,) descending score, ties by index
    keep_mask = np.zeros(n, dtype=bool)
    for label in np.unique(label_array):
        group = order[label_array[order] == label]  # (n_g,) this label, descending score
        keep_mask[group[_greedy_keep(box_array[group], threshold)]] = True
    return order[keep_mask[order]].astype(np.int64)


def _greedy_keep(boxes: NDArray[np.float64], threshold: float) -> NDArray[np.int64]:
    """Greedy NMS of (n, 7) boxes already sorted by descending score; returns kept positions.

    Walks the boxes in blocks of ``_ROW_BLOCK``: the boxes of a block still alive when it starts
    get their IoU rows against every later box in one call, then the greedy pass over the
    block applies the rows of the boxes it keeps.
    """
    n = len(boxes)
    alive = np.ones(n, dtype=bool)
    for start in range(0, n, _ROW_BLOCK):
        rows = start + np.flatnonzero(alive[start : start + _ROW_BLOCK])  # (r,) still alive
        if rows.size == 0:
            continue
        suppresses = box_iou_3d(boxes[rows], boxes[start:]) > threshold  # (r, n - start)
        for k, i in enumerate(rows):
            if alive[i]:  # kept: no earlier kept box suppressed it
                alive[i + 1 :] &= ~suppresses[k, i + 1 - start :]
    return np.flatnonzero(alive).astype(np.int64)
