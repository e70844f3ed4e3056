"""2D boxes in the glue: the bundle's 2D detector decoded, IoU and class-wise NMS. Torch-free.

The ``detector2d`` graph (``train.detector2d``) gives class heatmaps and a box per cell;
:func:`decode_boxes2d` takes each frame's best 3x3 peaks (:func:`heatmap_peaks`) and the boxes
of their cells.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

__all__ = ["FrameBoxes", "box_iou_2d", "decode_boxes2d", "heatmap_peaks", "nms_2d"]


@dataclass(frozen=True, eq=False)
class FrameBoxes:
    """One frame's 2D detections: boxes (M, 4) float32 ``[x0, y0, x1, y1]`` pixels, labels
    (M,) int64 class ids, scores (M,) float32, highest first."""

    boxes: np.ndarray
    labels: np.ndarray
    scores: np.ndarray

    def __len__(self) -> int:
        return int(len(self.boxes))

    def scaled(self, sx: float, sy: float) -> FrameBoxes:
        """The same boxes in pixels of an image scaled by (sx, sy)."""
        b = self.boxes.astype(np.float32).copy()
        b[:, [0, 2]] *= sx
        b[:, [1, 3]] *= sy
        return FrameBoxes(b, self.labels, self.scores)


def box_iou_2d(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """(N, 4) and (M, 4) ``[x0, y0, x1, y1]`` -> (N, M) float64 IoU (0 for empty boxes)."""
    a = np.asarray(a, np.float64).reshape(-1, 4)
    b = np.asarray(b, np.float64).reshape(-1, 4)
    iw = np.minimum(a[:, None, 2], b[None, :, 2]) - np.maximum(a[:, None, 0], b[None, :, 0])
    ih = np.minimum(a[:, None, 3], b[None, :, 3]) - np.maximum(a[:, None, 1], b[None, :, 1])
    inter = np.clip(iw, 0, None) * np.clip(ih, 0, None)  # (N, M)
    area_a = np.clip(a[:, 2] - a[:, 0], 0, None) * np.clip(a[:, 3] - a[:, 1], 0, None)
    area_b = np.clip(b[:, 2] - b[:, 0], 0, None) * np.clip(b[:, 3] - b[:, 1], 0, None)
    union = area_a[:, None] + area_b[None, :] - inter
    return np.where(union > 0, inter / np.where(union > 0, union, 1.0), 0.0)


def nms_2d(boxes: np.ndarray, scores: np.ndarray, labels: np.ndarray | None,
           iou_threshold: float) -> np.ndarray:
    """Greedy NMS: keep the best box, drop the boxes of its label (any label when ``labels`` is
    None) that overlap it by more than ``iou_threshold``, repeat. Returns (K,) int64 indices
    into the input, by descending score (ties by index)."""
    b = np.asarray(boxes, np.float64).reshape(-1, 4)
    s = np.asarray(scores, np.float64).reshape(-1)
    if len(s) != len(b):
        raise ValueError(f"scores ({len(s)}) and boxes ({len(b)}) must have one row each")
    if not 0.0 <= float(iou_threshold) <= 1.0:
        raise ValueError(f"iou_threshold must be in [0, 1], got {iou_threshold}")
    if labels is not None:
        lab = np.asarray(labels).reshape(-1)
        if len(lab) != len(b):
            raise ValueError(f"labels ({len(lab)}) and boxes ({len(b)}) must have one row each")
    order = np.argsort(-s, kind="stable")
    if len(order) == 0:
        return np.zeros(0, np.int64)
    iou = box_iou_2d(b[order], b[order])  # (N, N) in score order
    if labels is not None:
        same = lab[order][:, None] == lab[order][None, :]
        iou = np.where(same, iou, 0.0)
    alive = np.ones(len(order), bool)
    keep = []
    for i in range(len(order)):
        if not alive[i]:
            continue
        keep.append(order[i])
        alive[i + 1:] &= iou[i, i + 1:] <= iou_threshold
    return np.asarray(keep, np.int64)


def heatmap_peaks(heatmap: np.ndarray) -> np.ndarray:
    """(..., h, w) scores -> the same with every cell that is not the maximum of its 3x3
    neighbourhood (within the map) set to 0; a plateau keeps all of its cells."""
    heat = np.asarray(heatmap, np.float32)
    pad = np.pad(heat, [(0, 0)] * (heat.ndim - 2) + [(1, 1), (1, 1)],
                 constant_values=-np.inf)
    h, w = heat.shape[-2:]
    best = heat.copy()
    for dy in range(3):
        for dx in range(3):
            np.maximum(best, pad[..., dy:dy + h, dx:dx + w], out=best)
    return np.where(heat >= best, heat, np.float32(0.0))


def decode_boxes2d(heatmap: np.ndarray, boxes: np.ndarray, score_threshold: float,
                   max_per_frame: int, image_size: tuple[int, int] | None = None,
                   iou_threshold: float = 0.7) -> list[FrameBoxes]:
    """Each frame's detections from the ``detector2d`` graph's outputs.

    heatmap: (F, NC, h, w) float32 class scores in [0, 1]; boxes: (F, 4, h, w)
    ``[x0, y0, x1, y1]`` network pixels of each cell's box; score_threshold: the least score
    kept; max_per_frame: at most this many per frame, best first; image_size: (W, H) to clip
    the boxes to (None: no clipping); iou_threshold: a class-wise NMS over the peaks (two
    peaks of one object a few cells apart), 1 keeps them all. Boxes under a pixel a side
    after clipping are dropped.
    """
    heat = np.asarray(heatmap, np.float32)
    reg = np.asarray(boxes, np.float32)
    if heat.ndim == 4:
        heat = heatmap_peaks(heat)
    if heat.ndim != 4 or reg.ndim != 4 or reg.shape[1] != 4 or \
            reg.shape[0] != heat.shape[0] or reg.shape[2:] != heat.shape[2:]:
        raise ValueError(f"heatmap (F, NC, h, w) and boxes (F, 4, h, w) must agree, got "
                         f"{heat.shape} and {reg.shape}")
    if max_per_frame < 1:
        raise ValueError(f"max_per_frame must be >= 1, got {max_per_frame}")
    f, nc, h, w = heat.shape
    out: list[FrameBoxes] = []
    for i in range(f):
        flat = heat[i].reshape(-1)  # (NC * h * w,)
        cand = np.flatnonzero(flat >= score_threshold)
        if len(cand) > 4 * max_per_frame:
            cand = cand[np.argpartition(-flat[cand], 4 * max_per_frame)[:4 * max_per_frame]]
        cand = cand[np.argsort(-flat[cand], kind="stable")]
        label, cell = np.divmod(cand, h * w)
        b = reg[i].reshape(4, -1)[:, cell].T.copy()  # (n, 4)
        if image_size is not None:
            b[:, [0, 2]] = np.clip(b[:, [0, 2]], 0, image_size[0])
            b[:, [1, 3]] = np.clip(b[:, [1, 3]], 0, image_size[1])
        ok = ((b[:, 2] - b[:, 0]) >= 1.0) & ((b[:, 3] - b[:, 1]) >= 1.0)
        b, label, score = b[ok], label[ok], flat[cand][ok]
        if iou_threshold < 1.0 and len(b):
            keep = nms_2d(b, score, label, iou_threshold)
            b, label, score = b[keep], label[keep], score[keep]
        out.append(FrameBoxes(b[:max_per_frame].astype(np.float32),
                              label[:max_per_frame].astype(np.int64),
                              score[:max_per_frame].astype(np.float32)))
    return out
