"""Pictures of a :class:`~sdk.detector.DetectionResult`: its keyframes with the predicted boxes
projected on them, and one overview sheet (a few frames and a top-down view of detections,
scattered points, camera path and, when given, the ground truth).

The drawing itself is :mod:`sdk.visualize`'s; this module only lays out predictions.
Torch-free; everything is (H, W, 3) uint8 RGB.
"""

from __future__ import annotations

from collections.abc import Sequence

import cv2
import numpy as np

from runtime.scene import Frame, scale_intrinsics
from sdk.detector import BOX_SOURCE_TEXT, DetectionResult
from sdk.visualize import draw_boxes2d, draw_boxes3d, draw_top_down, legend_strip, tile_grid

__all__ = ["detection_sheet", "frame_overlay", "pick_frames"]

TILE_WIDTH = 320
_TOP_DOWN_POINTS = 60000


def pick_frames(count: int, max_frames: int | None) -> list[int]:
    """Indices of up to ``max_frames`` of ``count`` frames, evenly spread, first and last kept
    (all of them when ``max_frames`` is None)."""
    if max_frames is not None and max_frames < 1:
        raise ValueError(f"max_frames must be >= 1 or None, got {max_frames}")
    if count == 0:
        return []
    if max_frames is None or max_frames >= count:
        return list(range(count))
    picks = np.unique(np.linspace(0, count - 1, max_frames).round()).astype(int)
    return [int(i) for i in picks]


def frame_overlay(result: DetectionResult, frame: Frame, thickness: int = 2,
                  width: int | None = None) -> np.ndarray:
    """One frame with the result's boxes projected on it (label and score beside each), and
    the frame's 2D boxes dashed when the result scattered inside them.

    frame: one of ``result.frames`` (any frame of the scene works: K (3, 3) pixels of its
    image, pose (4, 4) camera-to-world). width: resize the image to this many pixels wide
    (aspect kept) before drawing, so lines keep ``thickness`` pixels. Returns (H, W, 3) uint8
    RGB, at the image's size unless ``width`` is given.
    """
    img = frame.color()
    K = frame.K
    sx = sy = 1.0
    if width is not None and width != img.shape[1]:
        h = max(1, int(round(width * img.shape[0] / img.shape[1])))
        sx, sy = width / img.shape[1], h / img.shape[0]
        img = cv2.resize(img, (width, h), interpolation=cv2.INTER_AREA)
        K = scale_intrinsics(K, sx, sy)
    if result.used_2d_boxes and frame.boxes2d:
        b2 = np.array([b.bbox for b in frame.boxes2d], dtype=np.float64)  # (M, 4) pixels
        img = draw_boxes2d(img, b2 * np.array([sx, sy, sx, sy]),
                           np.array([b.class_id for b in frame.boxes2d]))
    return draw_boxes3d(img, K, frame.pose, result.boxes, result.labels, result.scores,
                        thickness=thickness)


def detection_sheet(
    result: DetectionResult,
    gt_boxes: np.ndarray | None = None,
    gt_labels: np.ndarray | None = None,
    num_frames: int = 8,
    columns: int = 4,
    title: str | None = None,
) -> np.ndarray:
    """An overview of a result: up to ``num_frames`` keyframes with the predicted boxes, and a
    top-down view of the predictions over the scattered points and the keyframes' camera path.

    gt_boxes: optional (M, 7) world-frame ground truth with gt_labels (M,) class ids; when
    given, the top-down view draws it solid and labelled and the predictions thin over it
    (otherwise the predictions are drawn solid). title: the header's first words (default:
    the model's name and version). Returns (H, W, 3) uint8 RGB.
    """
    if (gt_boxes is None) != (gt_labels is None):
        raise ValueError("detection_sheet needs gt_boxes and gt_labels together")
    has_gt = gt_boxes is not None and gt_labels is not None
    frames = result.frames
    if not frames:
        raise ValueError("detection_sheet: the result holds no frames to draw")
    picks = pick_frames(len(frames), num_frames)
    columns = max(1, min(columns, len(picks)))
    tiles = []
    for i in picks:
        img = frame_overlay(result, frames[i], thickness=1, width=TILE_WIDTH)
        _text(img, f"frame {frames[i].frame_id}", (4, 14), (255, 255, 255), bg=(0, 0, 0))
        tiles.append(img)
    grid = tile_grid(tiles, columns)

    poses = np.stack([f.pose for f in frames])  # (F, 4, 4)
    points = np.asarray(result.points, dtype=np.float32).reshape(-1, 3)
    if len(points) > _TOP_DOWN_POINTS:
        points = points[np.random.default_rng(0).choice(len(points), _TOP_DOWN_POINTS,
                                                        replace=False)]
    size = max(grid.shape[0], 360)
    if has_gt:
        top = draw_top_down(np.asarray(gt_boxes, dtype=np.float64).reshape(-1, 7),
                            np.asarray(gt_labels, dtype=np.int64), poses[:, :3, 3],
                            poses[:, :3, 2], points, size=size, highlight=picks,
                            pred_boxes=result.boxes, pred_labels=result.labels)
    else:
        top = draw_top_down(result.boxes, result.labels, poses[:, :3, 3], poses[:, :3, 2],
                            points, size=size, highlight=picks)
    if top.shape[0] != grid.shape[0]:
        pad = np.full((top.shape[0] - grid.shape[0], grid.shape[1], 3), 255, np.uint8)
        grid = np.concatenate([grid, pad], axis=0)
    sheet = np.concatenate([grid, top], axis=1)

    name = title or " ".join(v for v in (result.model.get("name"), result.model.get("version"))
                             if v)
    n_gt = 0 if gt_boxes is None else len(gt_boxes)
    key = (f"top-down: solid {n_gt} ground truth, thin predictions" if has_gt
           else "top-down: predictions")
    header = np.full((24, sheet.shape[1], 3), 255, np.uint8)
    _text(header, f"{name}: {len(result.detections)} detections on {len(frames)} keyframes"
          f" ({BOX_SOURCE_TEXT.get(result.box_source, result.box_source)}); {key}",
          (6, 17), (0, 0, 0))
    return np.concatenate([header, sheet, legend_strip(sheet.shape[1])], axis=0)


def _text(img: np.ndarray, text: str, at: Sequence[int], color: tuple[int, int, int],
          bg: tuple[int, int, int] | None = None) -> None:
    x, y = int(at[0]), int(at[1])
    if bg is not None:
        (w, h), _ = cv2.getTextSize(text, cv2.FONT_HERSHEY_SIMPLEX, 0.4, 1)
        cv2.rectangle(img, (x - 2, y - h - 2), (x + w + 2, y + 3), bg, -1)
    cv2.putText(img, text, (x, y), cv2.FONT_HERSHEY_SIMPLEX, 0.4, color, 1, cv2.LINE_AA)
