"""Multi-view refinement of the detected boxes from the frames' 2D boxes (glue).

The scattered points of an object lie where the predicted depth puts them, smeared along the
rays by more than the object's size, so a detected centre is off by decimetres; the 2D boxes
the points were scattered from say where the object is in every frame that saw it, without
any depth. Each detection is projected into every keyframe and matched to the frame's 2D box
of its class that overlaps its projection most (2D IoU); then its centre, size and heading are
fitted so that the bounding rectangles of the projected box meet the matched 2D boxes' edges
in all those frames at once (Gauss-Newton, Cauchy-weighted pixel residuals; the matching is
redone after each round). Edges on the image border (a clipped 2D box or a projection that
leaves the image) and frames where the box is behind the camera are left out. The size is fitted
too, so that a silhouette smaller than the box does not pull the centre away from the camera;
the box keeps the share ``keep_size`` of its change (0: the detected size); the fitted heading
is kept when ``fit_yaw``. A detection matched in fewer than ``min_views`` frames, or whose fit
would move it by more than ``max_shift``, keeps its box. Each score is then multiplied by the
detection's multi-view support (``rescore``): how well the 2D boxes of the frames that see it
agree with it.

What is projected is the detection's class hull when the parameters carry them
(``RefineParams.hulls``), else its box's 8 corners. A 2D box bounds the object's silhouette,
which for most classes is far from its 3D box's (a chair's back and seat leave the box's upper
front empty, a monitor is a thin panel on a foot): the hull is the Minkowski mean of the
training objects' convex hulls in their unit box frame (``train.shape_library.class_hulls``),
so the extent of its projection in any direction is about the mean silhouette's. On val it
moved the refined chairs' AP@0.25 / @0.5 from 0.65 / 0.35 to 0.78 / 0.51 (docs/MODEL.md, "How
the decoding was chosen").

A hull with a back makes the heading matter: fitted from a wrong heading, the back lands on the
wrong side and drags the centre. The detections of ``flip_classes`` are also fitted from half
a turn, those of ``quarter_classes`` from all three other quarter turns, in the same batch as
the detections' own fits; each keeps the fit of lowest :func:`fit_cost`. For chairs (a
quarter turn off in 34% of the head's val detections) that moved val AP@0.5 from 0.51 to 0.64.

Boxes are ``[x, y, z, dx, dy, dz, yaw]``, world frame, metres and radians; 2D boxes
``[x0, y0, x1, y1]`` in the pixels of the intrinsics given with them (the runtime: network
pixels, which the pixel parameters are in).
"""

from __future__ import annotations

import functools
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, fields
from typing import Any

import numpy as np

from runtime._jit import kernel
from runtime.boxes import UNIT_CORNERS, box_points

NEAR = 0.1
"""Metres: a corner closer to the camera than this (or behind it) leaves the frame out."""


@dataclass(frozen=True)
class RefineParams:
    """The refinement's parameters (the bundle manifest's ``model_config.refine``).

    min_views: least frames matched to move a box; min_iou: least 2D IoU of a projection with
    its matched 2D box; max_shift: metres, the largest centre move kept; robust_px: pixels,
    scale of the Cauchy weights of the edge residuals; size_prior / yaw_prior: squared pixels
    per squared metre / radian pulling the fitted size / heading towards the detected one;
    fit_yaw: keep the fitted heading; rounds: match-and-fit rounds; steps: Gauss-Newton steps
    per round; border: pixels, an edge this close to the image border counts as clipped;
    rescore: exponent of the multi-view support each score is multiplied by (0: scores kept;
    :func:`refine_boxes`); keep_size: the share of the fitted change of the size that the box
    keeps (0: the detected size, 1: the fitted one); flip_classes: class ids whose detections
    are fitted a second time from half a turn (a chair's hull has a back, and the head's
    heading can be off by pi); quarter_classes: class ids whose detections are fitted from a
    quarter turn either way as well (length and width swapped, so that the start covers the
    same ground) and from half a turn (a near-square chair's heading can be off by pi/2); of
    a detection's fits the one with the lowest :func:`fit_cost` is kept; hulls: per class id, T
    points of the unit box frame (``x, y, z`` in about ``[-0.5, 0.5]``, the box's size 1)
    whose projections stand for the object's silhouette in the fit, the matching and the
    support (the class hulls that training computes from the shape library,
    ``train.shape_library.class_hulls``); None: every box's 8 corners.
    """

    min_views: int = 3
    min_iou: float = 0.1
    max_shift: float = 1.0
    robust_px: float = 2.0
    size_prior: float = 75.0
    yaw_prior: float = 75.0
    fit_yaw: bool = True
    rounds: int = 3
    steps: int = 4
    border: float = 0.5
    rescore: float = 0.5
    keep_size: float = 0.0
    flip_classes: tuple[int, ...] = ()
    quarter_classes: tuple[int, ...] = ()
    hulls: tuple[tuple[tuple[float, float, float], ...], ...] | None = None

    @functools.cached_property
    def _hull_array(self) -> np.ndarray | None:
        if self.hulls is None:
            return None
        arr = np.array(self.hulls, dtype=np.float64)
        arr.flags.writeable = False  # one array per parameters, shared by every call
        return arr

    def hull_array(self) -> np.ndarray | None:
        """:attr:`hulls` as (C, T, 3) float64 (read-only, converted once), or None."""
        return self._hull_array

    def detection_hulls(self, labels: np.ndarray) -> np.ndarray | None:
        """(N, T, 3) the hull of each detection's class id in ``labels`` (N,), or None without
        hulls; ValueError for a class id that has none."""
        class_hulls = self._hull_array
        if class_hulls is None:
            return None
        labels = np.asarray(labels).reshape(-1)
        if len(labels) and labels.max() >= len(class_hulls):
            raise ValueError(f"class id {int(labels.max())} has no hull ({len(class_hulls)} "
                             "classes in the refinement's hulls)")
        return class_hulls[labels]

    @classmethod
    def from_mapping(cls, data: Mapping[str, Any], where: str = "refine") -> RefineParams:
        """From a config mapping; unknown keys and values of the wrong type or range raise
        ValueError naming the key."""
        if not isinstance(data, Mapping):
            raise ValueError(f"{where} must be an object of refinement parameters, got "
                             f"{data!r}")
        known = {f.name: f for f in fields(cls)}
        unknown = sorted(set(data) - set(known))
        if unknown:
            raise ValueError(f"{where}: unknown parameters {unknown}; known: {sorted(known)}")
        vals: dict[str, Any] = {}
        for name, value in data.items():
            if name == "hulls":
                vals[name] = None if value is None else _check_hulls(value, f"{where}.hulls")
                continue
            if name in ("flip_classes", "quarter_classes"):
                if not isinstance(value, (list, tuple)) or any(
                        isinstance(c, bool) or not isinstance(c, int) or c < 0 for c in value):
                    raise ValueError(f"{where}.{name} must be a list of class ids, got "
                                     f"{value!r}")
                vals[name] = tuple(int(c) for c in value)
                continue
            kind = type(getattr(cls(), name))
            if kind is bool:
                if not isinstance(value, bool):
                    raise ValueError(f"{where}.{name} must be true or false, got {value!r}")
            elif isinstance(value, bool) or not isinstance(value, (int, float)) or (
                    kind is int and not float(value).is_integer()):
                raise ValueError(f"{where}.{name} must be a {kind.__name__}, got {value!r}")
            elif not (value >= 0 if name in ("min_iou", "size_prior", "yaw_prior", "border",
                                             "rescore", "keep_size")
                      else value > 0):
                raise ValueError(f"{where}.{name} must be positive, got {value!r}")
            vals[name] = kind(value)
        for name in ("min_iou", "keep_size"):
            if vals.get(name, 0.0) > 1.0:
                raise ValueError(f"{where}.{name} must be in [0, 1], got {vals[name]!r}")
        return cls(**vals)


HULL_REACH = 0.75
"""Largest |coordinate| of a hull point in the unit box frame (the box spans 0.5)."""


def _check_hulls(value: Any, where: str) -> tuple[tuple[tuple[float, float, float], ...], ...]:
    """Class hulls from JSON: a list per class of the same number (>= 4) of finite [x, y, z]
    within :data:`HULL_REACH`; ValueError naming ``where`` otherwise."""
    try:
        arr = np.array(value, dtype=np.float64)
    except (TypeError, ValueError):
        raise ValueError(f"{where} must be a list per class of [x, y, z] points, all classes "
                         "with the same number of points") from None
    if arr.ndim != 3 or arr.shape[0] < 1 or arr.shape[1] < 4 or arr.shape[2] != 3:
        raise ValueError(f"{where} must have shape (classes, points >= 4, 3), got "
                         f"{arr.shape}")
    if not np.isfinite(arr).all() or np.abs(arr).max() > HULL_REACH:
        raise ValueError(f"{where}: every coordinate must be finite and within "
                         f"+-{HULL_REACH} (the unit box frame)")
    return tuple(tuple((float(x), float(y), float(z)) for x, y, z in c) for c in arr)


def project_rects(boxes: np.ndarray, world_to_camera: np.ndarray, K: np.ndarray,
                  hulls: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Image rectangles of the projected boxes.

    boxes: (N, 7) float64 world; world_to_camera: (F, 4, 4); K: (F, 3, 3) pixels; hulls:
    (N, T, 3) unit-box-frame points whose projections make each rectangle (the class hulls
    of :func:`class_hulls`), None for the box's 8 corners.
    Returns rects (N, F, 4) float64 ``[x0, y0, x1, y1]`` pixels (unclipped) and in_front
    (N, F) bool: every point at least :data:`NEAR` in front of the camera.
    """
    boxes = _kernel_array(boxes).reshape(-1, 7)
    w2c, Kc, pts = _kernel_views(len(boxes), world_to_camera, K, hulls)
    rects = np.empty((len(boxes), len(w2c), 4))
    in_front = np.empty((len(boxes), len(w2c)), dtype=np.bool_)
    _rects_kernel(boxes, pts, w2c, Kc, NEAR, rects, in_front)
    return rects, in_front


def _kernel_views(n: int, world_to_camera: np.ndarray, K: np.ndarray,
                  hulls: np.ndarray | None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The compiled kernels' camera and hull arguments for ``n`` boxes: world_to_camera
    (F, 4, 4), K (F, 3, 3) and the unit-frame points (n, T, 3) (the 8 corners without hulls),
    as :func:`_kernel_array`."""
    w2c = _kernel_array(world_to_camera)
    Kc = _kernel_array(np.broadcast_to(K, (len(w2c), 3, 3)))
    pts = np.broadcast_to(UNIT_CORNERS, (n, 8, 3)) if hulls is None else hulls
    return w2c, Kc, _kernel_array(pts)


def _kernel_array(value: Any, dtype: Any = np.float64) -> np.ndarray:
    """``value`` as a C-contiguous, writable array of ``dtype`` (a read-only view, such as a
    broadcast, copied): the kernels then always see one argument type, which numba compiles
    once (``runtime.warmup``), whatever views the caller passes."""
    return np.require(value, dtype, ("C", "W"))


@kernel
def _rects_kernel(boxes: np.ndarray, pts: np.ndarray, w2c: np.ndarray, K: np.ndarray,
                  near: float, rects: np.ndarray, in_front: np.ndarray) -> None:
    """:func:`project_rects` compiled: the arithmetic of ``runtime.boxes.box_points`` and
    :func:`_project` (numpy, which :func:`rects_jacobian` runs and the tests hold it to) one
    point at a time, without the (N, F, T, 3) camera-frame array."""
    nt = pts.shape[1]
    wx, wy, wz = np.empty(nt), np.empty(nt), np.empty(nt)
    for i in range(boxes.shape[0]):
        c, s = np.cos(boxes[i, 6]), np.sin(boxes[i, 6])
        for t in range(nt):
            lx, ly = pts[i, t, 0] * boxes[i, 3], pts[i, t, 1] * boxes[i, 4]
            wx[t] = c * lx - s * ly + boxes[i, 0]
            wy[t] = s * lx + c * ly + boxes[i, 1]
            wz[t] = pts[i, t, 2] * boxes[i, 5] + boxes[i, 2]
        for f in range(w2c.shape[0]):
            a = w2c[f]
            front = True
            x0, y0, x1, y1 = np.inf, np.inf, -np.inf, -np.inf
            for t in range(nt):
                x = a[0, 0] * wx[t] + a[0, 1] * wy[t] + a[0, 2] * wz[t] + a[0, 3]
                y = a[1, 0] * wx[t] + a[1, 1] * wy[t] + a[1, 2] * wz[t] + a[1, 3]
                z = a[2, 0] * wx[t] + a[2, 1] * wy[t] + a[2, 2] * wz[t] + a[2, 3]
                if not z > near:
                    front = False
                    z = near
                u = K[f, 0, 0] * x / z + K[f, 0, 2]
                v = K[f, 1, 1] * y / z + K[f, 1, 2]
                x0, x1 = min(x0, u), max(x1, u)
                y0, y1 = min(y0, v), max(y1, v)
            rects[i, f, 0], rects[i, f, 1], rects[i, f, 2], rects[i, f, 3] = x0, y0, x1, y1
            in_front[i, f] = front


def rects_jacobian(boxes: np.ndarray, world_to_camera: np.ndarray, K: np.ndarray,
                   hulls: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """:func:`project_rects` and its Jacobian (N, F, 4, 7): d rect edge / d box column, the
    derivative of the point that makes each edge."""
    rects, _, jac = _project(boxes, world_to_camera, K, hulls, jacobian=True)
    assert jac is not None  # asked for
    return rects, jac


def _project(boxes: np.ndarray, world_to_camera: np.ndarray, K: np.ndarray,
             hulls: np.ndarray | None, *, jacobian: bool
             ) -> tuple[np.ndarray, np.ndarray, np.ndarray | None]:
    boxes = np.asarray(boxes, dtype=np.float64).reshape(-1, 7)
    corners = box_points(boxes, UNIT_CORNERS if hulls is None else hulls)  # (N, T, 3)
    nt = corners.shape[1]
    R, t = world_to_camera[:, :3, :3], world_to_camera[:, :3, 3]  # (F, 3, 3), (F, 3)
    cam = (corners.reshape(-1, 3) @ R.reshape(-1, 3).T).reshape(len(boxes), nt, len(R), 3)
    cam = cam.transpose(0, 2, 1, 3) + t[None, :, None, :]  # (N, F, T, 3)
    z = cam[..., 2]
    in_front = (z > NEAR).all(axis=2)
    zs = np.where(z > NEAR, z, NEAR)
    fx, fy = K[None, :, None, 0, 0], K[None, :, None, 1, 1]  # (1, F, 1)
    u = fx * cam[..., 0] / zs + K[None, :, None, 0, 2]  # (N, F, T)
    v = fy * cam[..., 1] / zs + K[None, :, None, 1, 2]
    pick = np.stack([u.argmin(2), v.argmin(2), u.argmax(2), v.argmax(2)], axis=-1)  # (N, F, 4)
    rects = np.stack([u.min(2), v.min(2), u.max(2), v.max(2)], axis=-1)  # (N, F, 4)
    if not jacobian:
        return rects, in_front, None
    n = len(boxes)
    arm = corners - boxes[:, None, :3]  # (N, T, 3) world offsets of the points
    c, s_ = np.cos(boxes[:, 6]), np.sin(boxes[:, 6])
    local = np.stack([c[:, None] * arm[..., 0] + s_[:, None] * arm[..., 1],
                      -s_[:, None] * arm[..., 0] + c[:, None] * arm[..., 1],
                      arm[..., 2]], axis=-1)  # (N, T, 3) box-frame offsets
    dw = np.zeros((n, nt, 7, 3))  # d world point / d box column
    dw[:, :, 0, 0] = dw[:, :, 1, 1] = dw[:, :, 2, 2] = 1.0
    half = np.where(boxes[:, None, 3:6] > 0, local / np.maximum(boxes[:, None, 3:6], 1e-9), 0.0)
    dw[:, :, 3, :2] = half[..., 0, None] * np.stack([c, s_], -1)[:, None]
    dw[:, :, 4, :2] = half[..., 1, None] * np.stack([-s_, c], -1)[:, None]
    dw[:, :, 5, 2] = half[..., 2]
    dw[:, :, 6, 0], dw[:, :, 6, 1] = -arm[..., 1], arm[..., 0]
    nf = len(R)
    idx = pick.reshape(n, nf * 4)  # the corner that makes each edge
    dwp = dw[np.arange(n)[:, None], idx].reshape(n, nf, 4 * 7, 3)
    dc = np.matmul(dwp, R.transpose(0, 2, 1)[None]).reshape(n, nf, 4, 7, 3)  # camera frame
    cp = np.take_along_axis(cam, pick[..., None], axis=2)  # (N, F, 4, 3) the picked corners
    zz = np.maximum(cp[..., 2], NEAR)[..., None]  # (N, F, 4, 1)
    f4 = np.stack([fx, fy, fx, fy], axis=-1)[..., 0, :, None]  # (1, F, 4, 1)
    # x for the x0 / x1 edges, y for y0 / y1
    num = np.stack([cp[:, :, e, a] for e, a in enumerate((0, 1, 0, 1))], axis=2)[..., None]
    dnum = np.stack([dc[:, :, e, :, a] for e, a in enumerate((0, 1, 0, 1))], axis=2)
    jac = f4 * (dnum - num / zz * dc[..., 2]) / zz  # (N, F, 4, 7)
    return rects, in_front, jac


def pad_frame_boxes(frame_boxes: Sequence[np.ndarray], frame_labels: Sequence[np.ndarray]
                    ) -> tuple[np.ndarray, np.ndarray]:
    """Per-frame 2D boxes (M_f, 4) and class ids (M_f,) as one (F, M, 4) float64 array and
    (F, M) int64 ids, M the most of any frame, padding rows with id -1."""
    f = len(frame_boxes)
    m = max([len(np.asarray(b).reshape(-1, 4)) for b in frame_boxes] + [1])
    boxes = np.zeros((f, m, 4))
    labels = np.full((f, m), -1, dtype=np.int64)
    for j, (b, lab) in enumerate(zip(frame_boxes, frame_labels)):
        b = np.asarray(b, dtype=np.float64).reshape(-1, 4)
        boxes[j, :len(b)] = b
        labels[j, :len(b)] = np.asarray(lab).reshape(-1)
    return boxes, labels


def best_boxes(rects: np.ndarray, labels: np.ndarray, boxes: np.ndarray, box_labels: np.ndarray
               ) -> tuple[np.ndarray, np.ndarray]:
    """For each detection and frame, the frame's 2D box of the detection's class that its
    rectangle overlaps most.

    rects: (N, F, 4) (clipped) projections; labels: (N,); boxes / box_labels: (F, M, 4) /
    (F, M) from :func:`pad_frame_boxes`. Returns iou (N, F) float64 (0 without such a box) and
    index (N, F) int64 into M.
    """
    r = rects[:, :, None, :]  # (N, F, 1, 4)
    b = boxes[None]  # (1, F, M, 4)
    w = np.clip(np.minimum(r[..., 2], b[..., 2]) - np.maximum(r[..., 0], b[..., 0]), 0.0, None)
    h = np.clip(np.minimum(r[..., 3], b[..., 3]) - np.maximum(r[..., 1], b[..., 1]), 0.0, None)
    inter = w * h  # (N, F, M)
    area_r = (r[..., 2] - r[..., 0]) * (r[..., 3] - r[..., 1])
    area_b = (b[..., 2] - b[..., 0]) * (b[..., 3] - b[..., 1])
    iou = inter / np.maximum(area_r + area_b - inter, 1e-9)
    iou[box_labels[None] != labels[:, None, None]] = 0.0
    index = iou.argmax(axis=2)
    return np.take_along_axis(iou, index[..., None], axis=2)[..., 0], index


def match_views(rects: np.ndarray, usable: np.ndarray, labels: np.ndarray,
                boxes: np.ndarray, box_labels: np.ndarray,
                image_size: tuple[int, int], params: RefineParams
                ) -> tuple[np.ndarray, np.ndarray]:
    """The 2D box each detection matches in each frame, and which of its edges to fit.

    rects: (N, F, 4) projections (unclipped); usable: (N, F) bool; labels: (N,) class ids;
    boxes / box_labels: the frames' 2D boxes from :func:`pad_frame_boxes`. A detection matches
    the frame's 2D box of its class that overlaps its clipped projection most, by at least
    ``min_iou``; an edge counts where neither the 2D box's nor the projection's edge lies on
    the image border (within ``border``). Returns targets (N, F, 4) float64 (the matched 2D
    box, zeros where none) and edges (N, F, 4) bool.
    """
    w, h = image_size
    e = params.border
    limits = np.array([e, e, w - e, h - e])
    clipped = _clip_to_image(rects, image_size)
    free = np.concatenate([rects[..., :2] >= limits[:2], rects[..., 2:] <= limits[2:]],
                          axis=-1)  # (N, F, 4) edges of the projection inside the image
    iou, index = best_boxes(clipped, labels, boxes, box_labels)
    hit = usable & (iou >= params.min_iou) & (iou > 0)  # (N, F)
    tb = boxes[np.arange(boxes.shape[0])[None, :], index]  # (N, F, 4)
    inner = np.concatenate([tb[..., :2] >= limits[:2], tb[..., 2:] <= limits[2:]], axis=-1)
    targets = np.where(hit[..., None], tb, 0.0)
    return targets, hit[..., None] & inner & free


def refine_boxes(boxes: np.ndarray, labels: np.ndarray, frame_boxes: Sequence[np.ndarray],
                 frame_labels: Sequence[np.ndarray], K: np.ndarray, camera_to_world: np.ndarray,
                 image_size: tuple[int, int], params: RefineParams
                 ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Detected boxes fitted to the frames' 2D boxes (see the module's docstring).

    boxes: (N, 7) world; labels: (N,) class ids; frame_boxes / frame_labels: per frame
    (M_f, 4) pixels of ``K`` / (M_f,) class ids; K: (F, 3, 3) (or one (3, 3)); camera_to_world:
    (F, 4, 4); image_size: (width, height) pixels; the projections are those of the class hulls
    of ``params`` (the box corners without them). Returns the boxes (N, 7) float64 (centre
    moved, heading with ``fit_yaw``, size moved by ``keep_size`` of its fit); views (N,) int64:
    the frames each box was fitted in, 0 for a box kept as it was; and support (N,) float64 in
    [0, 1]: over the frames where the (fitted) box lies in front of the camera with its centre
    inside the image, the mean 2D IoU of its clipped projection with the best 2D box of its
    class (0 in a frame without one; 0 where no frame sees it): how well the frames' 2D boxes
    bear it out.
    """
    boxes = np.array(boxes, dtype=np.float64).reshape(-1, 7)
    labels = np.asarray(labels).reshape(-1)
    n = len(boxes)
    if n == 0 or len(frame_boxes) == 0:
        return boxes, np.zeros(n, dtype=np.int64), np.zeros(n)
    w2c = np.linalg.inv(np.asarray(camera_to_world, dtype=np.float64))
    K = np.broadcast_to(np.asarray(K, dtype=np.float64), (len(w2c), 3, 3))
    fb, fl = pad_frame_boxes(frame_boxes, frame_labels)
    hulls = params.detection_hulls(labels)  # (N, T, 3) or None
    # the fits from other headings (flip_classes, quarter_classes) run in the same batch as
    # the detections' own; of a detection's fits the one that meets the 2D boxes best wins
    starts, owners = [boxes], [np.arange(n)]
    quarter = np.isin(labels, params.quarter_classes)
    half = np.isin(labels, params.flip_classes) | quarter
    for turn, rows in ((np.pi, half), (np.pi / 2, quarter), (-np.pi / 2, quarter)):
        if rows.any():
            start = boxes[rows].copy()
            start[:, 6] = (start[:, 6] + turn + np.pi) % (2 * np.pi) - np.pi
            if abs(turn) < np.pi:  # a quarter turn: length and width trade places
                start[:, [3, 4]] = start[:, [4, 3]]
            starts.append(start)
            owners.append(np.flatnonzero(rows))
    owner = np.concatenate(owners)
    fits, views_all, support_all = _fit_rounds(np.concatenate(starts), labels[owner], fb, fl,
                                               w2c, K, image_size, params,
                                               None if hulls is None else hulls[owner])
    cur, views, support = fits[:n].copy(), views_all[:n].copy(), support_all[:n].copy()
    if len(owner) > n:  # every heading is in [-pi, pi) already: the starts' and _fit_rounds'
        cost = fit_cost(fits, labels[owner], fb, fl, w2c, K, image_size, params,
                        None if hulls is None else hulls[owner])
        best = cost[:n].copy()
        for j in range(n, len(owner)):  # in order: a tie keeps the earlier fit
            i = owner[j]
            if cost[j] < best[i]:
                best[i] = cost[j]
                cur[i], views[i], support[i] = fits[j], views_all[j], support_all[j]
    moved = np.any(cur != boxes, axis=1)
    return cur, np.where(moved, views, 0).astype(np.int64), support


def _fit_rounds(boxes: np.ndarray, labels: np.ndarray, fb: np.ndarray, fl: np.ndarray,
                w2c: np.ndarray, K: np.ndarray, image_size: tuple[int, int],
                params: RefineParams, hulls: np.ndarray | None
                ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """:func:`refine_boxes`' match-and-fit rounds from ``boxes`` (N, 7) (also the priors);
    returns the boxes, the frames of the last round's fit (N,) and the support (N,)."""
    reg = regulariser(params)
    cur = boxes.copy()
    views = np.zeros(len(boxes), dtype=np.int64)
    for _ in range(params.rounds):
        rects, front = project_rects(cur, w2c, K, hulls)
        targets, edges = match_views(rects, front, labels, fb, fl, image_size, params)
        views = edges.any(axis=2).sum(axis=1)
        live = views >= params.min_views
        if not live.any():
            break
        sub, tgt, m = cur[live], targets[live], edges[live]
        prior = boxes[live]
        sub = fit_boxes(sub, prior, tgt, m, w2c, K, reg, params.robust_px, params.steps,
                        None if hulls is None else hulls[live])
        if params.keep_size:
            sub[:, 3:6] = prior[:, 3:6] + params.keep_size * (sub[:, 3:6] - prior[:, 3:6])
        else:  # bit for bit the detected size
            sub[:, 3:6] = prior[:, 3:6]
        if not params.fit_yaw:
            sub[:, 6] = prior[:, 6]
        far = np.linalg.norm(sub[:, :3] - prior[:, :3], axis=1) > params.max_shift
        sub[far] = prior[far]
        cur[live] = sub
    turned = cur[:, 6] != boxes[:, 6]
    cur[turned, 6] = (cur[turned, 6] + np.pi) % (2 * np.pi) - np.pi
    support = multiview_support(cur, labels, fb, fl, w2c, K, image_size, hulls)
    return cur, views, support


def fit_cost(boxes: np.ndarray, labels: np.ndarray, frame_boxes: np.ndarray,
             frame_labels: np.ndarray, world_to_camera: np.ndarray, K: np.ndarray,
             image_size: tuple[int, int], params: RefineParams,
             hulls: np.ndarray | None = None) -> np.ndarray:
    """(N,) float64: how far world boxes (N, 7) are from meeting the frames' 2D boxes (padded
    by :func:`pad_frame_boxes`): over the edges :func:`match_views` fits, the mean Cauchy cost
    ``log(1 + (r / robust_px)^2)`` of the pixel residuals ``r``, the loss the fit minimises;
    inf for a box matched in fewer than ``min_views`` frames (not fitted)."""
    rects, front = project_rects(boxes, world_to_camera, K, hulls)
    targets, edges = match_views(rects, front, np.asarray(labels).reshape(-1), frame_boxes,
                                 frame_labels, image_size, params)
    loss = np.log1p(((rects - targets) / params.robust_px) ** 2)
    count = edges.sum(axis=(1, 2))
    fitted = edges.any(axis=2).sum(axis=1) >= params.min_views
    return np.where(fitted, np.where(edges, loss, 0.0).sum(axis=(1, 2)) / np.maximum(count, 1),
                    np.inf)


def regulariser(params: RefineParams) -> np.ndarray:
    """(7,) weights pulling each box column towards the detection in :func:`fit_boxes`: next
    to nothing on the centre, ``size_prior`` on the size, ``yaw_prior`` on the heading."""
    return np.array([1e-6] * 3 + [params.size_prior] * 3 + [params.yaw_prior])


def _clip_to_image(rects: np.ndarray, image_size: tuple[int, int]) -> np.ndarray:
    w, h = image_size
    return np.clip(rects, 0.0, np.array([w, h, w, h], dtype=np.float64))


def fit_boxes(boxes: np.ndarray, prior: np.ndarray, targets: np.ndarray, edges: np.ndarray,
              world_to_camera: np.ndarray, K: np.ndarray, reg: np.ndarray, robust_px: float,
              steps: int, hulls: np.ndarray | None = None) -> np.ndarray:
    """``steps`` Gauss-Newton steps of the boxes on their matched edges (compiled).

    boxes / prior: (L, 7) float64 world, the start and what the regulariser ``reg`` (7,)
    (squared pixels per unit of each column) pulls towards; targets: (L, F, 4) matched 2D
    boxes; edges: (L, F, 4) bool, the edges to fit; world_to_camera: (F, 4, 4); K: (F, 3, 3);
    hulls: (L, T, 3) unit-box-frame points that make the projections (None: the 8 corners).
    Each step minimises the Cauchy-weighted (scale ``robust_px``) squared pixel residuals of
    the projections' edges (:func:`rects_jacobian`) plus the regulariser, then clips every
    size to [0.5, 1.5] of its prior. Returns the fitted (L, 7) float64; the same arithmetic as
    ``runtime.reference.fit_boxes_reference`` (numpy), which the tests hold it close to.
    """
    out = np.array(boxes, dtype=np.float64, copy=True).reshape(-1, 7)
    if len(out) == 0:
        return out
    w2c, Kc, pts = _kernel_views(len(out), world_to_camera, K, hulls)
    _fit_kernel(out, _kernel_array(prior), _kernel_array(targets),
                _kernel_array(edges, np.bool_), w2c, Kc,
                _kernel_array(reg), float(robust_px), int(steps),
                pts, NEAR)
    return out


@kernel
def _fit_kernel(boxes: np.ndarray, prior: np.ndarray, targets: np.ndarray, edges: np.ndarray,
                w2c: np.ndarray, K: np.ndarray, reg: np.ndarray, robust: float, steps: int,
                hulls: np.ndarray, near: float) -> None:
    """:func:`fit_boxes` in place on ``boxes``, one box and one matched frame at a time: all T
    points projected, the derivatives only of the (at most 4) points that make the edges."""
    n_f = w2c.shape[0]
    n_t = hulls.shape[1]
    uv = np.empty((n_t, 2))
    cam = np.empty((n_t, 5))  # per point: x_cam, y_cam, z (clamped), world offset x, y
    duv = np.empty(7)
    for i in range(boxes.shape[0]):
        for _ in range(steps):
            jtj = np.zeros((7, 7))
            jtr = np.zeros(7)
            b = boxes[i]
            c, s = np.cos(b[6]), np.sin(b[6])
            for f in range(n_f):
                if not (edges[i, f, 0] or edges[i, f, 1] or edges[i, f, 2] or edges[i, f, 3]):
                    continue
                R = w2c[f]
                fx, fy, cx, cy = K[f, 0, 0], K[f, 1, 1], K[f, 0, 2], K[f, 1, 2]
                for k in range(n_t):
                    lx = hulls[i, k, 0] * b[3]
                    ly = hulls[i, k, 1] * b[4]
                    lz = hulls[i, k, 2] * b[5]
                    ax, ay = c * lx - s * ly, s * lx + c * ly  # world offset of the point
                    wx, wy, wz = b[0] + ax, b[1] + ay, b[2] + lz
                    xc = R[0, 0] * wx + R[0, 1] * wy + R[0, 2] * wz + R[0, 3]
                    yc = R[1, 0] * wx + R[1, 1] * wy + R[1, 2] * wz + R[1, 3]
                    zc = R[2, 0] * wx + R[2, 1] * wy + R[2, 2] * wz + R[2, 3]
                    z = zc if zc > near else near
                    uv[k, 0] = fx * xc / z + cx
                    uv[k, 1] = fy * yc / z + cy
                    cam[k, 0], cam[k, 1], cam[k, 2], cam[k, 3], cam[k, 4] = xc, yc, z, ax, ay
                for e in range(4):
                    if not edges[i, f, e]:
                        continue
                    a = e % 2  # u for x0 / x1, v for y0 / y1
                    best = 0
                    for k in range(1, n_t):
                        if (uv[k, a] < uv[best, a]) if e < 2 else (uv[k, a] > uv[best, a]):
                            best = k
                    xc, yc, z, ax, ay = (cam[best, 0], cam[best, 1], cam[best, 2],
                                         cam[best, 3], cam[best, 4])
                    # d world point / d column: x, y, z; dx, dy, dz; yaw; then d u (or v)
                    for p in range(7):
                        gx, gy, gz = 0.0, 0.0, 0.0
                        if p == 0:
                            gx = 1.0
                        elif p == 1:
                            gy = 1.0
                        elif p == 2:
                            gz = 1.0
                        elif p == 3:
                            gx, gy = hulls[i, best, 0] * c, hulls[i, best, 0] * s
                        elif p == 4:
                            gx, gy = -hulls[i, best, 1] * s, hulls[i, best, 1] * c
                        elif p == 5:
                            gz = hulls[i, best, 2]
                        else:
                            gx, gy = -ay, ax
                        dz = R[2, 0] * gx + R[2, 1] * gy + R[2, 2] * gz
                        if a == 0:
                            dx = R[0, 0] * gx + R[0, 1] * gy + R[0, 2] * gz
                            duv[p] = fx * (dx - xc / z * dz) / z
                        else:
                            dy = R[1, 0] * gx + R[1, 1] * gy + R[1, 2] * gz
                            duv[p] = fy * (dy - yc / z * dz) / z
                    r = uv[best, a] - targets[i, f, e]
                    q = r / robust
                    w = 1.0 / (1.0 + q * q)
                    for p in range(7):
                        jp = duv[p] * w
                        jtr[p] += jp * r
                        for p2 in range(7):
                            jtj[p, p2] += jp * duv[p2]
            for p in range(7):
                jtj[p, p] += reg[p]
                jtr[p] += reg[p] * (b[p] - prior[i, p])
            delta = np.linalg.solve(jtj, jtr)
            for p in range(7):
                b[p] -= delta[p]
            for p in range(3, 6):
                lo, hi = 0.5 * prior[i, p], 1.5 * prior[i, p]
                b[p] = lo if b[p] < lo else (hi if b[p] > hi else b[p])


def multiview_support(boxes: np.ndarray, labels: np.ndarray, frame_boxes: np.ndarray,
                      frame_labels: np.ndarray, world_to_camera: np.ndarray,
                      K: np.ndarray, image_size: tuple[int, int],
                      hulls: np.ndarray | None = None) -> np.ndarray:
    """(N,) float64: the support of :func:`refine_boxes` of world boxes (N, 7); the frames'
    2D boxes padded by :func:`pad_frame_boxes`; hulls (N, T, 3) as :func:`project_rects`'."""
    w, h = image_size
    rects, front = project_rects(boxes, world_to_camera, K, hulls)
    cx = 0.5 * (rects[..., 0] + rects[..., 2])
    cy = 0.5 * (rects[..., 1] + rects[..., 3])
    seen = front & (cx >= 0) & (cx <= w) & (cy >= 0) & (cy <= h)  # (N, F)
    best, _ = best_boxes(_clip_to_image(rects, image_size), np.asarray(labels).reshape(-1),
                         frame_boxes, frame_labels)  # (N, F)
    count = seen.sum(axis=1)
    return np.where(count > 0, np.where(seen, best, 0.0).sum(axis=1) / np.maximum(count, 1), 0.0)
