"""Pictures: 3D boxes projected on frames, a top-down view of a scene, contact sheets.

Everything draws with OpenCV on (H, W, 3) uint8 RGB arrays; no torch, no display needed.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import cv2
import numpy as np

from runtime.boxes import box_corners
from runtime.scene import CLASSES, Scene

# One colour per class id (RGB), chosen to stay apart on photos and on white.
CLASS_COLORS: tuple[tuple[int, int, int], ...] = (
    (230, 25, 75),    # chair
    (60, 180, 75),    # table
    (0, 130, 200),    # monitor
    (145, 30, 180),   # sofa
    (245, 130, 48),   # bed
    (70, 240, 240),   # trashbin
    (240, 50, 230),   # bathtub
    (170, 110, 40),   # bookshelf
    (128, 128, 0),    # cabinet
)

_NEAR = 0.05


def class_color(label: int) -> tuple[int, int, int]:
    return CLASS_COLORS[int(label) % len(CLASS_COLORS)]


def box_edges() -> np.ndarray:
    """(12, 2) corner indices of the box edges, derived from the corner order itself."""
    unit = box_corners(np.array([[0, 0, 0, 2, 2, 2, 0]], dtype=np.float64))[0]  # (8, 3) ±1
    edges = [(i, j) for i in range(8) for j in range(i + 1, 8)
             if np.abs(unit[i] - unit[j]).sum() == 2.0]
    return np.array(edges)


def project_segments(
    starts: np.ndarray, ends: np.ndarray, K: np.ndarray, pose: np.ndarray
) -> list[tuple[np.ndarray, np.ndarray]]:
    """Project world segments into a camera, clipped at the near plane.

    starts, ends: (S, 3) world frame, metres. K: (3, 3). pose: (4, 4) camera-to-world.
    Returns the visible segments as pairs of (2,) pixel coordinates.
    """
    w2c = np.linalg.inv(pose)
    a = starts @ w2c[:3, :3].T + w2c[:3, 3]
    b = ends @ w2c[:3, :3].T + w2c[:3, 3]
    out = []
    for p, q in zip(a, b):
        if p[2] < _NEAR and q[2] < _NEAR:
            continue
        if p[2] < _NEAR or q[2] < _NEAR:
            t = (_NEAR - p[2]) / (q[2] - p[2])
            cut = p + t * (q - p)
            p, q = (cut, q) if p[2] < _NEAR else (p, cut)
        pu = K @ p
        qu = K @ q
        out.append((pu[:2] / pu[2], qu[:2] / qu[2]))
    return out


def draw_boxes3d(
    image: np.ndarray,
    K: np.ndarray,
    pose: np.ndarray,
    boxes: np.ndarray,
    labels: np.ndarray,
    scores: np.ndarray | None = None,
    thickness: int = 2,
) -> np.ndarray:
    """Draw oriented 3D boxes projected into a frame; returns a new (H, W, 3) uint8 RGB image.

    boxes: (N, 7) world frame ``[x, y, z, dx, dy, dz, yaw]``; labels: (N,) class ids;
    scores: optional (N,) shown beside the class name.
    """
    out = np.ascontiguousarray(image.copy())
    if len(boxes) == 0:
        return out
    edges = box_edges()
    corners = box_corners(np.asarray(boxes, dtype=np.float64))  # (N, 8, 3)
    h, w = out.shape[:2]
    for n in range(len(boxes)):
        color = class_color(labels[n])
        segs = project_segments(corners[n, edges[:, 0]], corners[n, edges[:, 1]], K, pose)
        top = None
        for p, q in segs:
            ok, p1, q1 = cv2.clipLine((0, 0, w, h), _pt(p), _pt(q))
            if ok:
                cv2.line(out, p1, q1, color, thickness, cv2.LINE_AA)
                for c in (p1, q1):
                    if top is None or c[1] < top[1]:
                        top = c
        if top is not None:
            name = CLASSES[int(labels[n])]
            text = name if scores is None else f"{name} {float(scores[n]):.2f}"
            _label(out, text, (int(top[0]), int(top[1])), color)
    return out


def draw_boxes2d(image: np.ndarray, boxes: np.ndarray, labels: np.ndarray) -> np.ndarray:
    """Draw 2D boxes (M, 4) ``[x0, y0, x1, y1]`` pixels as thin dashed rectangles."""
    out = np.ascontiguousarray(image.copy())
    for (x0, y0, x1, y1), lab in zip(np.asarray(boxes, dtype=np.float64), labels):
        color = class_color(lab)
        for (ax, ay), (bx, by) in (((x0, y0), (x1, y0)), ((x1, y0), (x1, y1)),
                                   ((x1, y1), (x0, y1)), ((x0, y1), (x0, y0))):
            length = max(abs(bx - ax), abs(by - ay))
            n = max(int(length // 6), 1)
            for k in range(0, n, 2):
                t0, t1 = k / n, min((k + 1) / n, 1.0)
                cv2.line(out, _pt((ax + (bx - ax) * t0, ay + (by - ay) * t0)),
                         _pt((ax + (bx - ax) * t1, ay + (by - ay) * t1)), color, 1, cv2.LINE_AA)
    return out


def draw_top_down(
    boxes: np.ndarray,
    labels: np.ndarray,
    camera_centers: np.ndarray | None = None,
    camera_forward: np.ndarray | None = None,
    points: np.ndarray | None = None,
    size: int = 480,
    highlight: Sequence[int] = (),
    pred_boxes: np.ndarray | None = None,
    pred_labels: np.ndarray | None = None,
) -> np.ndarray:
    """A bird's-eye view (x right, y up) of boxes, points and a camera path.

    boxes: (N, 7) world frame; camera_centers: (F, 3); camera_forward: (F, 3) viewing
    directions; points: (P, 3) drawn as grey dots; highlight: camera indices to mark.
    pred_boxes / pred_labels: optional predictions drawn dashed over the ground truth.
    Returns (size, size, 3) uint8 RGB.
    """
    canvas = np.full((size, size, 3), 255, dtype=np.uint8)
    xy = [np.zeros((0, 2))]
    if len(boxes):
        xy.append(box_corners(boxes)[:, :, :2].reshape(-1, 2))
    if pred_boxes is not None and len(pred_boxes):
        xy.append(box_corners(pred_boxes)[:, :, :2].reshape(-1, 2))
    if camera_centers is not None and len(camera_centers):
        xy.append(camera_centers[:, :2])
    if points is not None and len(points):
        xy.append(np.percentile(points[:, :2], [1, 99], axis=0))
    allxy = np.concatenate(xy)
    if len(allxy) == 0:
        return canvas
    lo, hi = allxy.min(0) - 0.3, allxy.max(0) + 0.3
    scale = (size - 20) / float(max(hi - lo))

    def to_px(p: np.ndarray) -> np.ndarray:
        q = (p - lo) * scale + 10
        return np.stack([q[..., 0], size - q[..., 1]], axis=-1)

    if points is not None and len(points):
        px = to_px(points[:, :2]).astype(np.int32)
        keep = (px[:, 0] >= 0) & (px[:, 0] < size) & (px[:, 1] >= 0) & (px[:, 1] < size)
        canvas[px[keep, 1], px[keep, 0]] = (170, 170, 170)
    for bset, lset, dashed in ((boxes, labels, False), (pred_boxes, pred_labels, True)):
        if bset is None or lset is None or len(bset) == 0:
            continue
        corners = box_corners(bset)[:, :4, :2]
        for n, poly in enumerate(to_px(corners)):
            color = class_color(lset[n])
            pts = poly.astype(np.int32).reshape(-1, 1, 2)
            if dashed:
                cv2.polylines(canvas, [pts], True, color, 1, cv2.LINE_AA)
            else:
                cv2.polylines(canvas, [pts], True, color, 2, cv2.LINE_AA)
                corner = pts[:, 0].min(0)
                _label(canvas, CLASSES[int(lset[n])], (int(corner[0]), int(corner[1])), color)
    if camera_centers is not None and len(camera_centers):
        path = to_px(camera_centers[:, :2]).astype(np.int32)
        cv2.polylines(canvas, [path.reshape(-1, 1, 2)], False, (40, 40, 40), 1, cv2.LINE_AA)
        for i in highlight:
            c = tuple(int(v) for v in path[i])
            cv2.circle(canvas, c, 4, (0, 0, 0), -1, cv2.LINE_AA)
            if camera_forward is not None:
                d = camera_forward[i, :2]
                d = d / max(float(np.linalg.norm(d)), 1e-6)
                tip = tuple(int(v) for v in path[i] + np.array([d[0], -d[1]]) * 18)
                cv2.arrowedLine(canvas, c, tip, (0, 0, 0), 1, cv2.LINE_AA, tipLength=0.35)
    # scale bar: 1 m
    bar = int(round(scale))
    cv2.line(canvas, (10, size - 10), (10 + bar, size - 10), (0, 0, 0), 2)
    cv2.putText(canvas, "1 m", (14 + bar, size - 6), cv2.FONT_HERSHEY_SIMPLEX, 0.4, (0, 0, 0), 1,
                cv2.LINE_AA)
    return canvas


def contact_sheet(scene: Scene, num_frames: int = 8, columns: int = 4) -> np.ndarray:
    """A picture of a scene: frames with 3D ground truth and 2D boxes, and a top-down view.

    Returns (H, W, 3) uint8 RGB.
    """
    frames = scene.frames
    picks = np.unique(np.linspace(0, len(frames) - 1, min(num_frames, len(frames))).round())
    picks = picks.astype(int)
    gt_boxes, gt_labels = scene.gt_boxes()
    tiles = []
    for i in picks:
        f = frames[i]
        img = f.color()
        if f.boxes2d:
            b2 = np.array([b.bbox for b in f.boxes2d])
            img = draw_boxes2d(img, b2, np.array([b.class_id for b in f.boxes2d]))
        img = draw_boxes3d(img, f.K, f.pose, gt_boxes, gt_labels, thickness=1)
        img = cv2.resize(img, (320, int(round(320 * img.shape[0] / img.shape[1]))),
                         interpolation=cv2.INTER_AREA)
        _label(img, f"frame {f.frame_id}", (4, 14), (255, 255, 255), bg=(0, 0, 0))
        tiles.append(img)
    grid = tile_grid(tiles, columns)
    poses = np.stack([f.pose for f in frames])
    points = scene.scene_points()
    if points is not None and len(points):
        # floor and ceiling would cover the view: keep what stands between them
        z = points[:, 2]
        lo, hi = np.percentile(z, [2, 98])
        points = points[(z > lo + 0.05) & (z < hi - 0.05)]
    if points is not None and len(points) > 60000:
        points = points[np.random.default_rng(0).choice(len(points), 60000, replace=False)]
    top = draw_top_down(gt_boxes, gt_labels, poses[:, :3, 3], poses[:, :3, 2], points,
                        size=max(grid.shape[0], 360), highlight=[int(i) for i in picks])
    if top.shape[0] != grid.shape[0]:
        pad = np.full((top.shape[0] - grid.shape[0], grid.shape[1], 3), 255, np.uint8)
        grid = np.concatenate([grid, pad], axis=0)
    sheet = np.concatenate([grid, top], axis=1)
    legend = legend_strip(sheet.shape[1])
    header = np.full((24, sheet.shape[1], 3), 255, np.uint8)
    n_obj = len(scene.objects or ())
    _label(header, f"{scene.scene_id}: {len(frames)} frames, {n_obj} objects "
           "(solid: 3D ground truth, dashed: 2D boxes)", (6, 17), (0, 0, 0))
    return np.concatenate([header, sheet, legend], axis=0)


def tile_grid(tiles: Sequence[np.ndarray], columns: int) -> np.ndarray:
    """Images laid out row by row, ``columns`` per row, each resized to the first's size, on
    white; returns (rows * h, columns * w, 3) uint8."""
    th, tw = tiles[0].shape[:2]
    rows = (len(tiles) + columns - 1) // columns
    grid = np.full((rows * th, columns * tw, 3), 255, dtype=np.uint8)
    for k, t in enumerate(tiles):
        r, c = divmod(k, columns)
        grid[r * th:(r + 1) * th, c * tw:(c + 1) * tw] = cv2.resize(t, (tw, th))
    return grid


def legend_strip(width: int) -> np.ndarray:
    """A (22, width, 3) strip naming each class colour."""
    strip = np.full((22, width, 3), 255, np.uint8)
    x = 6
    for i, name in enumerate(CLASSES):
        cv2.rectangle(strip, (x, 6), (x + 12, 16), class_color(i), -1)
        cv2.putText(strip, name, (x + 16, 16), cv2.FONT_HERSHEY_SIMPLEX, 0.4, (0, 0, 0), 1,
                    cv2.LINE_AA)
        x += 24 + 8 * len(name)
    return strip


def save_png(path: str | Path, image: np.ndarray) -> Path:
    """Write an (H, W, 3) uint8 RGB image as PNG; creates the parent folder."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    ok, buf = cv2.imencode(".png", np.ascontiguousarray(image[:, :, ::-1]))
    if not ok:
        raise ValueError(f"{path}: cannot encode PNG")
    path.write_bytes(buf.tobytes())
    return path


def _pt(p: Sequence[float] | np.ndarray) -> tuple[int, int]:
    return int(round(float(p[0]))), int(round(float(p[1])))


def _label(img: np.ndarray, text: str, at: tuple[int, int], color: tuple[int, int, int],
           bg: tuple[int, int, int] | None = None) -> None:
    x, y = int(at[0]), max(int(at[1]) - 3, 10)
    if bg is not None:
        (tw, th), _ = cv2.getTextSize(text, cv2.FONT_HERSHEY_SIMPLEX, 0.4, 1)
        cv2.rectangle(img, (x - 2, y - th - 2), (x + tw + 2, y + 3), bg, -1)
    cv2.putText(img, text, (x, y), cv2.FONT_HERSHEY_SIMPLEX, 0.4, color, 1, cv2.LINE_AA)
