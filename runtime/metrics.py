"""Detection and reconstruction metrics of the paper, as fixed in ``shared/FORMAT.md`` "Metrics".

Detection: VOC 11-point interpolated average precision and recall per class at 3D IoU
thresholds (0.25 and 0.5 by default), with VoteNet's ``eval_det`` matching rule:

- the detections of a class are taken in descending score over all scenes (equal scores keep
  scene order, then detection order within the scene);
- each is compared with the ground-truth box of its class in its scene with the highest 3D IoU
  (exact for yaw-rotated boxes, :func:`runtime.boxes.box_iou_3d`; the first such box on ties);
- it is a true positive when that IoU is strictly above the threshold and that box was not
  matched before, otherwise a false positive (duplicates are false positives, and a detection
  whose best box is already taken is not re-matched to its second best);
- recall is over all detections kept: true positives / ground-truth boxes of the class;
- AP is the mean over recall levels t = 0, 0.1, ..., 1 of the highest precision at recall >= t
  (0 when recall never reaches t). The levels are exactly k / 10, so a recall of 3 / 10 counts
  for t = 0.3 (VoteNet's ``np.arange(0, 1.1, 0.1)`` gives t = 0.30000000000000004 and misses it);
- mAP and mean recall are over the classes that have ground truth in the evaluated scenes;
  a class without ground truth has AP and recall None and is left out of the means.

Reconstruction (paper, equations of Chamfer distance and F-score): both use squared
nearest-neighbour distances, ``min_q ||p - q||^2``.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy.spatial import cKDTree

from runtime.boxes import box_iou_3d, validate_boxes

__all__ = [
    "DetectionReport",
    "SceneDetections",
    "SceneGroundTruth",
    "ThresholdResult",
    "DepthErrors",
    "best_f1_threshold",
    "chamfer_distance",
    "evaluate_boxes2d",
    "evaluate_detections",
    "f_score",
]

# The 11 recall levels of VOC 2007 interpolated AP: 0, 0.1, ..., 1.0, each exactly k / 10.
_RECALL_LEVELS = np.arange(11) / 10.0


def _validate_labels(labels: ArrayLike, n: int, name: str) -> NDArray[np.int64]:
    """Coerce (n,) integer class ids to int64; ValueError naming ``name`` otherwise."""
    array = np.asarray(labels)
    if array.shape != (n,):
        raise ValueError(f"{name} must have shape ({n},) to match the boxes, got {array.shape}")
    if n and not np.issubdtype(array.dtype, np.integer):
        raise ValueError(f"{name} must be integer class ids, got dtype {array.dtype}")
    if n and array.min() < 0:
        raise ValueError(f"{name} must be non-negative class ids, got {int(array.min())}")
    return np.ascontiguousarray(array, dtype=np.int64)


@dataclass(frozen=True)
class SceneDetections:
    """The detections of one scene.

    Attributes:
        boxes: (N, 7) float64 ``[x, y, z, dx, dy, dz, yaw]``, world frame, metres and radians.
        labels: (N,) int64 class ids (indices into the evaluated class list).
        scores: (N,) float64 finite confidences; higher is better.
    """

    boxes: NDArray[np.float64]
    labels: NDArray[np.int64]
    scores: NDArray[np.float64]

    def __post_init__(self) -> None:
        boxes = validate_boxes(self.boxes, "detection boxes")
        labels = _validate_labels(self.labels, len(boxes), "detection labels")
        scores = np.ascontiguousarray(self.scores, dtype=np.float64)
        if scores.shape != (len(boxes),):
            raise ValueError(
                f"detection scores must have shape ({len(boxes)},) to match the boxes, "
                f"got {scores.shape}"
            )
        if not np.isfinite(scores).all():
            raise ValueError("detection scores must be finite")
        object.__setattr__(self, "boxes", boxes)
        object.__setattr__(self, "labels", labels)
        object.__setattr__(self, "scores", scores)


@dataclass(frozen=True)
class SceneGroundTruth:
    """The ground-truth boxes of one scene.

    Attributes:
        boxes: (M, 7) float64 ``[x, y, z, dx, dy, dz, yaw]``, world frame, metres and radians.
        labels: (M,) int64 class ids (indices into the evaluated class list).
    """

    boxes: NDArray[np.float64]
    labels: NDArray[np.int64]

    def __post_init__(self) -> None:
        boxes = validate_boxes(self.boxes, "ground-truth boxes")
        labels = _validate_labels(self.labels, len(boxes), "ground-truth labels")
        object.__setattr__(self, "boxes", boxes)
        object.__setattr__(self, "labels", labels)


@dataclass(frozen=True)
class ThresholdResult:
    """Per-class AP and recall at one IoU threshold.

    Attributes:
        iou_threshold: the 3D IoU a true positive must exceed.
        ap: per class, in class order, 11-point AP in [0, 1]; None for a class without GT.
        recall: per class, recall in [0, 1] over all detections; None for a class without GT.
        mean_ap: mean of ``ap`` over the classes with GT; None when no class has GT.
        mean_recall: mean of ``recall`` over the classes with GT; None when no class has GT.
    """

    iou_threshold: float
    ap: tuple[float | None, ...]
    recall: tuple[float | None, ...]
    mean_ap: float | None
    mean_recall: float | None


@dataclass(frozen=True)
class DetectionReport:
    """Result of :func:`evaluate_detections`.

    Attributes:
        classes: class names, index = class id.
        num_ground_truth: per class, number of ground-truth boxes over the evaluated scenes.
        num_detections: per class, number of detections over the evaluated scenes.
        results: one :class:`ThresholdResult` per IoU threshold, in the order requested.
    """

    classes: tuple[str, ...]
    num_ground_truth: tuple[int, ...]
    num_detections: tuple[int, ...]
    results: tuple[ThresholdResult, ...]

    @property
    def iou_thresholds(self) -> tuple[float, ...]:
        """The IoU thresholds of ``results``, in order."""
        return tuple(result.iou_threshold for result in self.results)

    def at(self, iou_threshold: float) -> ThresholdResult:
        """The result at ``iou_threshold``; ValueError when it was not evaluated."""
        for result in self.results:
            if math.isclose(result.iou_threshold, iou_threshold, rel_tol=0.0, abs_tol=1e-12):
                return result
        raise ValueError(
            f"IoU threshold {iou_threshold} was not evaluated; have {list(self.iou_thresholds)}"
        )

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready summary: plain str / int / float / None, keyed ``ap@0.25``, ``recall@0.25``.

        Shape: ``{"iou_thresholds": [...], "classes": {name: {"num_ground_truth": int,
        "num_detections": int, "ap@t": float | None, "recall@t": float | None, ...}},
        "mean": {"ap@t": float | None, "recall@t": float | None, ...}}``.
        """
        per_class: dict[str, dict[str, Any]] = {}
        for c, name in enumerate(self.classes):
            entry: dict[str, Any] = {
                "num_ground_truth": self.num_ground_truth[c],
                "num_detections": self.num_detections[c],
            }
            for result in self.results:
                key = _threshold_key(result.iou_threshold)
                entry[f"ap@{key}"] = result.ap[c]
                entry[f"recall@{key}"] = result.recall[c]
            per_class[name] = entry
        mean: dict[str, float | None] = {}
        for result in self.results:
            key = _threshold_key(result.iou_threshold)
            mean[f"ap@{key}"] = result.mean_ap
            mean[f"recall@{key}"] = result.mean_recall
        return {
            "iou_thresholds": list(self.iou_thresholds),
            "classes": per_class,
            "mean": mean,
        }

    def to_markdown(self, digits: int = 2) -> str:
        """A table shaped like the paper's Table 2.

        Rows are the classes in order, then ``mean``; columns ``AP@t`` and ``R@t`` for each
        threshold in order. Values have ``digits`` decimals; a class without ground truth
        shows ``n/a`` (and is not part of the mean).
        """
        header = ["Category"]
        for result in self.results:
            key = _threshold_key(result.iou_threshold)
            header += [f"AP@{key}", f"R@{key}"]
        lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
        rows: list[tuple[str, list[float | None]]] = []
        for c, name in enumerate(self.classes):
            rows.append((name, [v for r in self.results for v in (r.ap[c], r.recall[c])]))
        rows.append(("mean", [v for r in self.results for v in (r.mean_ap, r.mean_recall)]))
        for name, values in rows:
            cells = [name] + ["n/a" if v is None else f"{v:.{digits}f}" for v in values]
            lines.append("| " + " | ".join(cells) + " |")
        return "\n".join(lines) + "\n"


def _threshold_key(threshold: float) -> str:
    """``0.25`` -> ``"0.25"``, ``0.5`` -> ``"0.5"``: the shortest text of a threshold."""
    return f"{threshold:g}"


def evaluate_detections(
    predictions: Sequence[SceneDetections],
    ground_truth: Sequence[SceneGroundTruth],
    classes: Sequence[str],
    iou_thresholds: Sequence[float] = (0.25, 0.5),
) -> DetectionReport:
    """VOC 11-point AP and recall per class at 3D IoU thresholds, VoteNet's matching rule.

    See the module docstring for the exact rule.

    Args:
        predictions: one :class:`SceneDetections` per scene.
        ground_truth: one :class:`SceneGroundTruth` per scene, in the same scene order.
        classes: class names; labels are indices into it.
        iou_thresholds: distinct 3D IoU thresholds in [0, 1).

    Returns:
        The :class:`DetectionReport`.

    Raises:
        ValueError: the two sequences differ in length, ``classes`` is empty or repeats a name,
            a threshold is outside [0, 1) or repeated, or a label is not a class id.
    """
    if len(predictions) != len(ground_truth):
        raise ValueError(
            f"predictions has {len(predictions)} scenes but ground_truth has {len(ground_truth)}"
        )
    class_names = tuple(str(name) for name in classes)
    if not class_names:
        raise ValueError("classes must not be empty")
    if len(set(class_names)) != len(class_names):
        raise ValueError(f"classes must be distinct, got {list(class_names)}")
    thresholds = tuple(float(t) for t in iou_thresholds)
    for t in thresholds:
        if not (math.isfinite(t) and 0.0 <= t < 1.0):
            raise ValueError(f"IoU thresholds must be in [0, 1), got {t}")
    if not thresholds or len(set(thresholds)) != len(thresholds):
        raise ValueError(f"IoU thresholds must be distinct and non-empty, got {list(thresholds)}")
    num_classes = len(class_names)
    for i, (pred, gt) in enumerate(zip(predictions, ground_truth, strict=True)):
        for what, labels in (("predictions", pred.labels), ("ground_truth", gt.labels)):
            if len(labels) and int(labels.max()) >= num_classes:
                raise ValueError(
                    f"{what}[{i}] has label {int(labels.max())}, but there are only "
                    f"{num_classes} classes"
                )

    return _report(predictions, ground_truth, class_names, thresholds, box_iou_3d)


def evaluate_boxes2d(
    predictions: Sequence[Any],
    ground_truth: Sequence[tuple[ArrayLike, ArrayLike]],
    classes: Sequence[str],
    iou_thresholds: Sequence[float] = (0.5,),
) -> DetectionReport:
    """VOC 11-point AP and recall per class of 2D detections at 2D IoU thresholds, over frames.

    The rule of :func:`evaluate_detections` with 2D IoU (``runtime.boxes2d.box_iou_2d``) and
    frames in place of scenes. predictions: per frame an object with ``boxes`` (N, 4)
    ``[x0, y0, x1, y1]``, ``labels`` (N,) and ``scores`` (N,) (a
    ``runtime.boxes2d.FrameBoxes``); ground_truth: per frame (boxes (M, 4), labels (M,)), in
    the same pixels.
    """
    from runtime.boxes2d import box_iou_2d

    if len(predictions) != len(ground_truth):
        raise ValueError(f"predictions has {len(predictions)} frames but ground_truth has "
                         f"{len(ground_truth)}")
    preds = [_Frame2D(np.asarray(p.boxes, np.float64).reshape(-1, 4),
                      np.asarray(p.labels, np.int64).reshape(-1),
                      np.asarray(p.scores, np.float64).reshape(-1)) for p in predictions]
    gts = [_Frame2D(np.asarray(b, np.float64).reshape(-1, 4), np.asarray(lab, np.int64).reshape(-1),
                    np.zeros(0)) for b, lab in ground_truth]
    thresholds = tuple(float(t) for t in iou_thresholds)
    class_names = tuple(str(name) for name in classes)
    for t in thresholds:
        if not (math.isfinite(t) and 0.0 <= t < 1.0):
            raise ValueError(f"IoU thresholds must be in [0, 1), got {t}")
    for i, (pred, gt) in enumerate(zip(preds, gts)):
        for what, labels in (("predictions", pred.labels), ("ground_truth", gt.labels)):
            if len(labels) and (int(labels.max()) >= len(class_names) or int(labels.min()) < 0):
                raise ValueError(f"{what}[{i}] has a label outside the {len(class_names)} "
                                 "classes")
    return _report(preds, gts, class_names, thresholds, box_iou_2d)


@dataclass(frozen=True)
class _Frame2D:
    boxes: NDArray[np.float64]
    labels: NDArray[np.int64]
    scores: NDArray[np.float64]


def _report(predictions: Sequence[Any], ground_truth: Sequence[Any], class_names: tuple[str, ...],
            thresholds: tuple[float, ...], iou_fn: Any) -> DetectionReport:
    """The report of :func:`evaluate_detections` under any pairwise IoU function."""
    num_classes = len(class_names)
    labels_all, scores_all, best_iou_all, best_gt_all, gt_labels_all = _best_matches(
        predictions, ground_truth, iou_fn)
    num_gt = np.bincount(gt_labels_all, minlength=num_classes)  # (C,)
    num_det = np.bincount(labels_all, minlength=num_classes)  # (C,)

    ap: dict[float, list[float | None]] = {t: [] for t in thresholds}
    recall: dict[float, list[float | None]] = {t: [] for t in thresholds}
    for c in range(num_classes):
        members = np.flatnonzero(labels_all == c)  # (D_c,) scene order
        members = members[np.argsort(-scores_all[members], kind="stable")]  # descending score
        for t in thresholds:
            if num_gt[c] == 0:
                ap[t].append(None)
                recall[t].append(None)
                continue
            true_positive = _match(best_iou_all[members], best_gt_all[members], t)
            class_ap, class_recall = _average_precision(true_positive, int(num_gt[c]))
            ap[t].append(class_ap)
            recall[t].append(class_recall)

    results = tuple(
        ThresholdResult(
            iou_threshold=t,
            ap=tuple(ap[t]),
            recall=tuple(recall[t]),
            mean_ap=_mean(ap[t]),
            mean_recall=_mean(recall[t]),
        )
        for t in thresholds
    )
    return DetectionReport(
        classes=class_names,
        num_ground_truth=tuple(int(n) for n in num_gt),
        num_detections=tuple(int(n) for n in num_det),
        results=results,
    )


def _best_matches(
    predictions: Sequence[Any], ground_truth: Sequence[Any], iou_fn: Any = box_iou_3d
) -> tuple[NDArray[np.int64], NDArray[np.float64], NDArray[np.float64], NDArray[np.int64],
           NDArray[np.int64]]:
    """Every detection's label (D,), score (D,), best IoU with a GT box of its class in its scene
    (D,) and that box's global index (D,) (-1 when none), in scene order; and the GT labels
    (G,)."""
    # For every detection: its best IoU with a GT box of its class in its scene, and that box as
    # a global GT index (-1 when the scene has none of its class). Independent of the threshold.
    det_label, det_score, det_best_iou, det_best_gt = [], [], [], []
    gt_labels = []
    gt_offset = 0
    for pred, gt in zip(predictions, ground_truth, strict=True):
        iou = iou_fn(pred.boxes, gt.boxes)  # (N, M)
        iou[pred.labels[:, None] != gt.labels[None, :]] = -np.inf  # other classes never match
        if gt.labels.size:
            best = np.argmax(iou, axis=1)  # (N,) first best on ties
            best_iou = iou[np.arange(len(best)), best]  # (N,)
            best_gt = np.where(np.isfinite(best_iou), best + gt_offset, -1)
        else:
            best_iou = np.full(len(pred.labels), -np.inf)
            best_gt = np.full(len(pred.labels), -1, dtype=np.int64)
        det_label.append(pred.labels)
        det_score.append(pred.scores)
        det_best_iou.append(best_iou)
        det_best_gt.append(best_gt)
        gt_labels.append(gt.labels)
        gt_offset += len(gt.labels)
    labels_all = np.concatenate([np.zeros(0, np.int64), *det_label])  # (D,) scene order
    scores_all = np.concatenate([np.zeros(0), *det_score])  # (D,)
    best_iou_all = np.concatenate([np.zeros(0), *det_best_iou])  # (D,)
    best_gt_all = np.concatenate([np.zeros(0, np.int64), *det_best_gt])  # (D,)
    gt_labels_all = np.concatenate([np.zeros(0, np.int64), *gt_labels])  # (G,)
    return labels_all, scores_all, best_iou_all, best_gt_all, gt_labels_all


def best_f1_threshold(
    predictions: Sequence[SceneDetections],
    ground_truth: Sequence[SceneGroundTruth],
    iou_threshold: float = 0.25,
) -> dict[str, float]:
    """The score threshold that maximises F1 over all classes at one IoU threshold.

    True positives follow :func:`evaluate_detections`' rule (per class, descending score, each
    GT box matched once); a cut at score s keeps the detections scoring at least s, and since
    matching is greedy in score order their flags do not depend on the cut. Returns
    ``{"threshold", "f1", "precision", "recall", "detections"}`` (detections kept per scene on
    average); threshold 0 with F1 0 when nothing matches.
    """
    labels, scores, best_iou, best_gt, gt_labels = _best_matches(predictions, ground_truth)
    tp = np.zeros(len(labels), dtype=bool)
    for c in np.unique(labels):
        members = np.flatnonzero(labels == c)
        members = members[np.argsort(-scores[members], kind="stable")]
        tp[members] = _match(best_iou[members], best_gt[members], iou_threshold)
    order = np.argsort(-scores, kind="stable")
    cum_tp = np.cumsum(tp[order], dtype=np.float64)
    kept = np.arange(1, len(order) + 1, dtype=np.float64)
    # only cut between distinct scores: every detection tied with the last kept one stays
    last = np.r_[scores[order][1:] != scores[order][:-1], True] if len(order) else np.zeros(0, bool)
    precision = cum_tp / kept
    recall = cum_tp / max(len(gt_labels), 1)
    f1 = np.where(cum_tp > 0, 2 * precision * recall / np.maximum(precision + recall, 1e-12), 0.0)
    f1 = np.where(last, f1, -1.0)
    if not len(order) or f1.max() <= 0:
        return {"threshold": 0.0, "f1": 0.0, "precision": 0.0, "recall": 0.0,
                "detections": float(len(order)) / max(len(predictions), 1)}
    i = int(np.argmax(f1))
    return {"threshold": float(scores[order][i]), "f1": float(f1[i]),
            "precision": float(precision[i]), "recall": float(recall[i]),
            "detections": float(i + 1) / max(len(predictions), 1)}


def _match(
    best_iou: NDArray[np.float64], best_gt: NDArray[np.int64], threshold: float
) -> NDArray[np.bool_]:
    """True-positive flags of detections in descending score (VoteNet's ``eval_det_cls``).

    Args:
        best_iou: (D,) each detection's highest IoU with a GT box of its class in its scene
            (-inf when there is none).
        best_gt: (D,) global index of that GT box (-1 when there is none).
        threshold: IoU a true positive must exceed.

    Returns:
        (D,) bool: above the threshold and the first such detection of its GT box. Detections at
        or below the threshold never take a box, so "not matched before" is "first occurrence
        among the detections above the threshold".
    """
    true_positive = np.zeros(len(best_iou), dtype=bool)
    above = np.flatnonzero(best_iou > threshold)  # (A,) in descending score
    _, first = np.unique(best_gt[above], return_index=True)  # first detection of each GT box
    true_positive[above[first]] = True
    return true_positive


def _average_precision(true_positive: NDArray[np.bool_], num_gt: int) -> tuple[float, float]:
    """VOC 11-point AP and final recall from (D,) TP flags in descending score and #GT > 0."""
    if len(true_positive) == 0:
        return 0.0, 0.0
    tp = np.cumsum(true_positive, dtype=np.float64)  # (D,)
    fp = np.cumsum(~true_positive, dtype=np.float64)  # (D,)
    recall = tp / num_gt
    precision = tp / np.maximum(tp + fp, np.finfo(np.float64).eps)
    reached = recall[None, :] >= _RECALL_LEVELS[:, None]  # (11, D)
    best = np.where(reached, precision[None, :], 0.0).max(axis=1)  # (11,), 0 when never reached
    return float(best.mean()), float(recall[-1])


def _mean(values: Sequence[float | None]) -> float | None:
    """Mean of the non-None values; None when all are None."""
    present = [v for v in values if v is not None]
    return float(np.mean(present)) if present else None


def _validate_points(points: ArrayLike, name: str) -> NDArray[np.float64]:
    """Coerce a non-empty (N, 3) finite point set to float64; ValueError naming ``name``."""
    try:
        array = np.asarray(points, dtype=np.float64)
    except (TypeError, ValueError) as error:
        raise ValueError(f"{name} must be a numeric (N, 3) array: {error}") from None
    if array.ndim != 2 or array.shape[1] != 3:
        raise ValueError(f"{name} must have shape (N, 3), got {array.shape}")
    if len(array) == 0:
        raise ValueError(f"{name} must not be empty")
    if not np.isfinite(array).all():
        raise ValueError(f"{name} has NaN or inf coordinates")
    return array


def _squared_nn_distances(
    pred: ArrayLike, gt: ArrayLike
) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """Squared distances (m^2) from each pred point to gt, (N,), and each gt point to pred, (M,)."""
    pred_points, gt_points = _validate_points(pred, "pred"), _validate_points(gt, "gt")
    pred_to_gt, _ = cKDTree(gt_points).query(pred_points, k=1)  # (N,) metres
    gt_to_pred, _ = cKDTree(pred_points).query(gt_points, k=1)  # (M,) metres
    return np.square(pred_to_gt), np.square(gt_to_pred)


def chamfer_distance(pred: ArrayLike, gt: ArrayLike) -> float:
    """Chamfer distance of the paper: mean squared NN distance both ways, summed.

    ``CD = 1/N_G sum_{p in G} min_{q in R} ||p - q||^2
    + 1/N_R sum_{q in R} min_{p in G} ||p - q||^2``.

    Args:
        pred: (N, 3) reconstructed points R, metres, any common frame with ``gt``.
        gt: (M, 3) ground-truth points G, same frame and unit.

    Returns:
        The distance in square metres (>= 0).

    Raises:
        ValueError: a point set is empty, not (N, 3), or not finite.
    """
    pred_to_gt, gt_to_pred = _squared_nn_distances(pred, gt)
    return float(gt_to_pred.mean() + pred_to_gt.mean())


def f_score(pred: ArrayLike, gt: ArrayLike, threshold: float) -> float:
    """F-score of the paper at ``threshold``, in percent.

    ``P = 1/N_R #{q in R : min_p ||p - q||^2 < d}``,
    ``R = 1/N_G #{p in G : min_q ||p - q||^2 < d}``, ``F = 2 P R / (P + R)`` (0 when
    P + R = 0). As in the paper's equation, ``threshold`` (d) is compared with the *squared*
    distance; the paper uses d = 0.004.

    Args:
        pred: (N, 3) reconstructed points R, metres.
        gt: (M, 3) ground-truth points G, same frame and unit.
        threshold: d, in square metres, > 0.

    Returns:
        F-score in percent, 0..100.

    Raises:
        ValueError: a point set is empty, not (N, 3), or not finite, or ``threshold`` is not a
            positive finite number.
    """
    d = float(threshold)
    if not (math.isfinite(d) and d > 0.0):
        raise ValueError(f"threshold must be a positive squared distance, got {threshold}")
    pred_to_gt, gt_to_pred = _squared_nn_distances(pred, gt)
    precision = float(np.mean(pred_to_gt < d))
    recall = float(np.mean(gt_to_pred < d))
    if precision + recall == 0.0:
        return 0.0
    return 100.0 * 2.0 * precision * recall / (precision + recall)


@dataclass
class DepthErrors:
    """Monocular depth errors accumulated over frames, on the pixels with ground truth.

    Call :meth:`add` with each predicted / ground-truth pair ((F, h, w) float metres, ground
    truth 0 = no measurement); :meth:`summary` gives AbsRel = mean |d - d*| / d*, RMSE
    (metres), mean absolute error (metres), the fraction with max(d / d*, d* / d) < 1.25 and
    the scale: the median over the pixels of d* / d (above 1: the prediction is too near, below
    1: too far; the factor a global rescale would need).
    """

    pixels: int = 0
    abs_rel: float = 0.0
    squared: float = 0.0
    absolute: float = 0.0
    within: int = 0
    ratios: list[NDArray[np.float32]] = field(default_factory=list, repr=False)

    def add(self, predicted: ArrayLike, ground_truth: ArrayLike) -> None:
        pred = np.asarray(predicted, dtype=np.float64)
        gt = np.asarray(ground_truth, dtype=np.float64)
        if pred.shape != gt.shape:
            raise ValueError(f"predicted depth has shape {pred.shape}, ground truth {gt.shape}")
        valid = (gt > 0) & np.isfinite(gt) & np.isfinite(pred)
        p, g = np.maximum(pred[valid], 1e-6), gt[valid]
        err = np.abs(p - g)
        self.pixels += int(valid.sum())
        self.abs_rel += float((err / g).sum())
        self.squared += float((err ** 2).sum())
        self.absolute += float(err.sum())
        self.within += int((np.maximum(p / g, g / p) < 1.25).sum())
        self.ratios.append((g / p).astype(np.float32))

    def merge(self, other: DepthErrors) -> None:
        """Add everything ``other`` has accumulated (a scene's errors into a pooled one)."""
        self.pixels += other.pixels
        self.abs_rel += other.abs_rel
        self.squared += other.squared
        self.absolute += other.absolute
        self.within += other.within
        self.ratios.extend(other.ratios)

    def summary(self) -> dict[str, float | int | None]:
        n = self.pixels
        if n == 0:
            return {"pixels": 0, "abs_rel": None, "rmse": None, "mae": None, "delta1": None,
                    "scale": None}
        return {"pixels": n, "abs_rel": self.abs_rel / n, "rmse": float(np.sqrt(self.squared / n)),
                "mae": self.absolute / n, "delta1": self.within / n,
                "scale": float(np.median(np.concatenate(self.ratios)))}
