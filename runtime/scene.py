"""The scene contract of ``shared/FORMAT.md``: typed frames and scenes, one reader, one writer.

A scene directory has the layout that ScanNet's exporter (SensReader) produces::

    <scene>/color/<id>.jpg|png   pose/<id>.txt   intrinsic/intrinsic_color.txt
            depth/<id>.png       intrinsic/intrinsic_depth.txt   boxes2d/<id>.json
            annotation.json      scene_points.ply                meshes/<object_id>.ply

Everything here is torch-free. Validation of each kind of input (pose, intrinsics, 2D boxes,
depth, annotation) lives in one helper per kind, shared by the reader, the SDK and the service;
each raises :class:`SceneError` naming the file (or frame) and the problem. A frame whose pose
holds NaN or inf is skipped with a :class:`SceneWarning`, as ScanNet requires.
"""

from __future__ import annotations

import dataclasses
import json
import math
import re
import warnings
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from runtime.boxes import rotation_z

CLASSES: tuple[str, ...] = (
    "chair",
    "table",
    "monitor",
    "sofa",
    "bed",
    "trashbin",
    "bathtub",
    "bookshelf",
    "cabinet",
)
"""The nine Scan2CAD categories of the paper's Table 2; index = class id."""

CLASS_TO_ID: dict[str, int] = {name: i for i, name in enumerate(CLASSES)}

COLOR_EXTENSIONS = (".jpg", ".jpeg", ".png")
RIGID_TOLERANCE = 1e-3
BOX_TOLERANCE_PX = 0.5
_ID_PATTERN = re.compile(r"[0-9]+")  # fullmatch: ASCII digits only (\d takes any script's)


class SceneError(ValueError):
    """Input that breaks the scene contract. The message names the file or frame and the problem."""


class SceneWarning(UserWarning):
    """A frame skipped as the contract says (for example a pose with NaN or inf)."""


@dataclass(frozen=True)
class Box2D:
    """One 2D detection of a frame.

    bbox: (x0, y0, x1, y1) pixels of the colour image, x0 < x1, y0 < y1, inside the image.
    """

    label: str
    bbox: tuple[float, float, float, float]
    score: float = 1.0

    @property
    def class_id(self) -> int:
        return CLASS_TO_ID[self.label]


@dataclass(frozen=True)
class Object3D:
    """One ground-truth object: an oriented box in the world frame (z up, metres).

    center: geometric centre of the box; size: full extents (dx, dy, dz) along the box axes;
    yaw: rotation about world +z in radians, counter-clockwise seen from above.
    """

    id: int
    label: str
    center: tuple[float, float, float]
    size: tuple[float, float, float]
    yaw: float

    @property
    def class_id(self) -> int:
        return CLASS_TO_ID[self.label]

    @property
    def box(self) -> np.ndarray:
        """(7,) float64 ``[x, y, z, dx, dy, dz, yaw]``."""
        return np.array([*self.center, *self.size, self.yaw], dtype=np.float64)


@dataclass(frozen=True)
class SkippedFrame:
    """A frame the reader left out, and why."""

    frame_id: int
    reason: str


@dataclass(frozen=True, eq=False)
class Frame:
    """One posed RGB frame.

    K: (3, 3) float64 intrinsics in pixels of the colour image.
    pose: (4, 4) float64 camera-to-world ``T_wc`` (OpenCV camera: x right, y down, z forward).
    image_size: (width, height) of the colour image in pixels.
    image: (H, W, 3) uint8 RGB held in memory, or None when it is read from ``color_path``.
    depth: (h, w) float32 metres (0 = no measurement) in memory, or None (see ``depth_path``).
    depth_K: (3, 3) float64 intrinsics of the depth frame when it differs from the colour one.
    boxes2d: the frame's 2D detections; None when the frame has none given (not even an
        empty list), an empty tuple when it was given no boxes.
    """

    frame_id: int
    K: np.ndarray
    pose: np.ndarray
    image_size: tuple[int, int]
    image: np.ndarray | None = None
    color_path: Path | None = None
    depth: np.ndarray | None = None
    depth_path: Path | None = None
    depth_K: np.ndarray | None = None
    boxes2d: tuple[Box2D, ...] | None = None

    def color(self) -> np.ndarray:
        """The colour image: (H, W, 3) uint8 RGB."""
        if self.image is not None:
            return self.image
        if self.color_path is None:
            raise SceneError(f"frame {self.frame_id} has neither an image nor a colour file")
        return read_color(self.color_path)

    def depth_m(self) -> np.ndarray | None:
        """The depth frame: (h, w) float32 metres, 0 = no measurement; None when absent."""
        if self.depth is not None:
            return self.depth
        if self.depth_path is None:
            return None
        return read_depth(self.depth_path)

    def depth_intrinsics(self, depth_shape: tuple[int, int]) -> np.ndarray:
        """(3, 3) intrinsics of a depth frame of ``depth_shape`` = (h, w)."""
        if self.depth_K is not None:
            return self.depth_K
        w, h = self.image_size
        return scale_intrinsics(self.K, depth_shape[1] / w, depth_shape[0] / h)

    @property
    def has_boxes(self) -> bool:
        return bool(self.boxes2d)


@dataclass(frozen=True, eq=False)
class Scene:
    """A posed-image scene: its valid frames sorted by id, and what ground truth it has.

    objects: ground-truth boxes from ``annotation.json``, or None when the file is absent.
    skipped: frames left out (NaN/inf poses), with the reason.
    """

    scene_id: str
    frames: tuple[Frame, ...]
    objects: tuple[Object3D, ...] | None = None
    root: Path | None = None
    skipped: tuple[SkippedFrame, ...] = ()
    mesh_paths: Mapping[int, Path] = field(default_factory=dict)

    def scene_points(self) -> np.ndarray | None:
        """(N, 3) float32 ground-truth surface points (world frame, metres), or None."""
        if self.root is None:
            return None
        path = self.root / "scene_points.ply"
        if not _present(path):
            return None
        return read_points(path)

    def gt_boxes(self) -> tuple[np.ndarray, np.ndarray]:
        """Ground truth as arrays: boxes (M, 7) float64 and class ids (M,) int64."""
        objects = self.objects or ()
        boxes = np.array([o.box for o in objects], dtype=np.float64).reshape(-1, 7)
        labels = np.array([o.class_id for o in objects], dtype=np.int64)
        return boxes, labels


def turn_scene(scene: Scene, yaw: float, shift: Sequence[float] | np.ndarray = (0.0, 0.0, 0.0)
               ) -> Scene:
    """The same scene in a world frame turned by ``yaw`` radians about +z and then shifted by
    ``shift`` (3,) metres: every pose and ground-truth box moves, the images and camera-frame
    depth stay. Raw scans come in such frames (FORMAT.md: only gravity is fixed); a detector
    must give the same boxes, turned. The turned scene has no ``root``, so world-frame files
    (scene points, meshes) of the original are not mixed in."""
    M = rotation_z(yaw)
    M[:3, 3] = np.asarray(shift, dtype=np.float64).reshape(3)
    frames = tuple(dataclasses.replace(f, pose=M @ f.pose) for f in scene.frames)
    objects = None
    if scene.objects is not None:
        moved = []
        for o in scene.objects:
            x, y, z = (float(v) for v in M[:3, :3] @ np.asarray(o.center) + M[:3, 3])
            moved.append(dataclasses.replace(o, center=(x, y, z),
                                             yaw=float(math.remainder(o.yaw + yaw, 2 * math.pi))))
        objects = tuple(moved)
    return Scene(scene_id=scene.scene_id, frames=frames, objects=objects, root=None,
                 skipped=scene.skipped)


# --------------------------------------------------------------------------------------------
# Validation: one helper per kind of input, shared by reader, SDK and service.


def scale_intrinsics(K: np.ndarray, sx: float, sy: float) -> np.ndarray:
    """K of the same camera after resizing the image by (sx, sy); pixel-centre convention kept."""
    out = np.array(K, dtype=np.float64, copy=True)
    out[0, :] *= sx
    out[1, :] *= sy
    return out


INTRINSICS_TOLERANCE = 1e-6
"""How far the fixed entries of K (K[1,0], K[2,0], K[2,1] = 0, K[2,2] = 1) may lie from their
values."""

MAX_INTRINSICS_PX = 1e12
"""The largest magnitude of an entry of K (pixels): far beyond any camera, and small enough
that scaling K to the network's image size cannot overflow."""


def validate_intrinsics(matrix: Any, where: str) -> np.ndarray:
    """Check a 3x3 or 4x4 intrinsics matrix; return K (3, 3) float64 with its fixed entries
    exact (0 below the diagonal, K[2,2] = 1): within ``INTRINSICS_TOLERANCE`` they are noise,
    which scaling K to another image size would otherwise grow past the tolerance.

    Raises SceneError when the shape is wrong, values are not finite or beyond
    ``MAX_INTRINSICS_PX``, or K is singular.
    """
    K = np.asarray(matrix, dtype=np.float64)
    if K.shape not in ((3, 3), (4, 4)):
        raise SceneError(f"{where}: intrinsics must be 3x3 or 4x4, got shape {K.shape}")
    K = K[:3, :3]
    if not np.all(np.isfinite(K)):
        raise SceneError(f"{where}: intrinsics hold NaN or inf")
    if np.abs(K).max() > MAX_INTRINSICS_PX:
        raise SceneError(f"{where}: an entry beyond {MAX_INTRINSICS_PX:g} pixels in magnitude")
    fx, fy = K[0, 0], K[1, 1]
    if fx <= 0 or fy <= 0:
        raise SceneError(f"{where}: focal lengths must be positive, got fx={fx:g}, fy={fy:g}")
    lower = (abs(K[1, 0]), abs(K[2, 0]), abs(K[2, 1]), abs(K[2, 2] - 1))
    if max(lower) > INTRINSICS_TOLERANCE:
        raise SceneError(
            f"{where}: intrinsics must be [[fx,s,cx],[0,fy,cy],[0,0,1]], got {K.tolist()}"
        )
    K = K.copy()  # (K may be a view of the caller's array)
    K[1, 0] = K[2, 0] = K[2, 1] = 0.0
    K[2, 2] = 1.0
    return K


BOTTOM_ROW_TOLERANCE = 1e-6
"""How far a pose's bottom row may lie from 0 0 0 1."""


def pose_checks(poses: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """What makes a stack of camera-to-world poses (N, 4, 4) float64 valid, per pose: finite
    (N,) bool; ``|R^T R - I|`` (N,) and ``det R`` (N,) (0 and 1 where not finite); the bottom
    row's largest difference from 0 0 0 1 (N,). :func:`pose_rotation_ok` and the bottom row
    within ``BOTTOM_ROW_TOLERANCE`` make a finite pose rigid."""
    finite = np.isfinite(poses).all(axis=(1, 2))
    R = np.where(finite[:, None, None], poses[:, :3, :3], np.eye(3))
    with np.errstate(over="ignore", invalid="ignore"):  # huge entries: err and det go inf
        err = np.abs(np.swapaxes(R, 1, 2) @ R - np.eye(3)).max(axis=(1, 2))
        det = np.linalg.det(R)
    bottom = np.abs(np.where(finite[:, None], poses[:, 3], (0.0, 0.0, 0.0, 1.0))
                    - np.array([0.0, 0.0, 0.0, 1.0])).max(axis=1)
    return finite, err, det, bottom


def pose_rotation_ok(err: np.ndarray | float, det: np.ndarray | float) -> np.ndarray:
    """Whether a pose's rotation block is a rotation, from :func:`pose_checks`' figures."""
    return np.logical_and(np.less(err, RIGID_TOLERANCE), np.greater(det, 0))


def pose_rigid(err: np.ndarray, det: np.ndarray, bottom: np.ndarray) -> np.ndarray:
    """(N,) bool: the finite poses of :func:`pose_checks` that are rigid camera-to-world."""
    return pose_rotation_ok(err, det) & (bottom <= BOTTOM_ROW_TOLERANCE)


def _pose_error(T: np.ndarray, err: float, det: float, bottom: float,
                where: str) -> SceneError | None:
    """The SceneError of a finite pose that :func:`pose_checks` found not rigid, else None."""
    if not pose_rotation_ok(err, det):
        return SceneError(f"{where}: pose is not rigid: |R^T R - I| = {err:.2e}, "
                          f"det R = {det:.3f}")
    if bottom > BOTTOM_ROW_TOLERANCE:
        return SceneError(f"{where}: pose bottom row must be 0 0 0 1, got {T[3].tolist()}")
    return None


def validate_pose(matrix: Any, where: str) -> np.ndarray | None:
    """Check a camera-to-world pose; return it (4, 4) float64, or None when it is not finite.

    A pose with NaN or inf marks the frame invalid (the caller skips it); a finite pose that
    is not rigid (|R^T R - I| >= 1e-3 or det R <= 0, or a bottom row other than 0 0 0 1)
    raises SceneError.
    """
    T = np.asarray(matrix, dtype=np.float64)
    if T.shape != (4, 4):
        raise SceneError(f"{where}: pose must be 4x4, got shape {T.shape}")
    finite, err, det, bottom = pose_checks(T[None])
    if not finite[0]:
        return None
    bad = _pose_error(T, float(err[0]), float(det[0]), float(bottom[0]), where)
    if bad is not None:
        raise bad
    return T


def validate_boxes2d(items: Any, image_size: tuple[int, int], where: str) -> tuple[Box2D, ...]:
    """Check a list of 2D detections (the boxes2d JSON contract) against an image size.

    items: sequence of ``{"label": str, "bbox": [x0, y0, x1, y1], "score": float?}`` or Box2D.
    Boxes within BOX_TOLERANCE_PX outside the image are clipped; beyond that they are refused.
    """
    if not isinstance(items, (list, tuple)):
        raise SceneError(f"{where}: expected a list of boxes, got {type(items).__name__}")
    width, height = image_size
    out: list[Box2D] = []
    for i, item in enumerate(items):
        at = f"{where}[{i}]"
        if isinstance(item, Box2D):
            label, bbox, score = item.label, item.bbox, item.score
        elif isinstance(item, Mapping):
            if "label" not in item or "bbox" not in item:
                raise SceneError(f"{at}: a box needs 'label' and 'bbox'")
            label, bbox, score = item["label"], item["bbox"], item.get("score", 1.0)
        else:
            raise SceneError(f"{at}: expected an object with label and bbox")
        if not isinstance(label, str) or label not in CLASS_TO_ID:
            raise SceneError(f"{at}: label {label!r} is not one of {', '.join(CLASSES)}")
        try:
            x0, y0, x1, y1 = _numbers(bbox)
            score = float(score)
        except (TypeError, ValueError, OverflowError):
            raise SceneError(f"{at}: bbox must be 4 numbers and score a number") from None
        if not all(math.isfinite(v) for v in (x0, y0, x1, y1, score)):
            raise SceneError(f"{at}: bbox or score is not finite")
        if not (x0 < x1 and y0 < y1):
            raise SceneError(f"{at}: bbox needs x0 < x1 and y0 < y1, got {[x0, y0, x1, y1]}")
        tol = BOX_TOLERANCE_PX
        if x0 < -tol or y0 < -tol or x1 > width + tol or y1 > height + tol:
            raise SceneError(
                f"{at}: bbox {[x0, y0, x1, y1]} lies outside the {width}x{height} image"
            )
        if not 0.0 <= score <= 1.0:
            raise SceneError(f"{at}: score must lie in [0, 1], got {score}")
        clipped = (max(x0, 0.0), max(y0, 0.0), min(x1, float(width)), min(y1, float(height)))
        out.append(Box2D(label=label, bbox=clipped, score=score))
    return tuple(out)


def validate_depth(depth: Any, where: str) -> np.ndarray:
    """Check an in-memory depth frame; return (h, w) float32 metres (0 = no measurement)."""
    d = np.asarray(depth)
    if d.ndim != 2:
        raise SceneError(f"{where}: depth must be a 2D array, got shape {d.shape}")
    if d.dtype == np.uint16:
        return d.astype(np.float32) / 1000.0
    if d.dtype not in (np.float32, np.float64):
        raise SceneError(
            f"{where}: depth must be uint16 millimetres or float metres, got {d.dtype}"
        )
    d = d.astype(np.float32)
    d[~np.isfinite(d)] = 0.0
    if (d < 0).any():
        raise SceneError(f"{where}: depth holds negative values")
    return d


MIN_IMAGE_SIDE = 8
"""The smallest width and height of a colour image, pixels."""


def validate_image(image: Any, where: str) -> np.ndarray:
    """Check an in-memory colour image; return (H, W, 3) uint8 RGB."""
    img = np.asarray(image)
    if img.ndim == 2:
        img = np.repeat(img[:, :, None], 3, axis=2)
    if img.ndim != 3 or img.shape[2] not in (3, 4):
        raise SceneError(f"{where}: image must be (H, W, 3) RGB, got shape {img.shape}")
    if img.dtype != np.uint8:
        raise SceneError(f"{where}: image must be uint8, got {img.dtype}")
    if img.shape[0] < MIN_IMAGE_SIDE or img.shape[1] < MIN_IMAGE_SIDE:
        raise SceneError(f"{where}: image of {img.shape[1]}x{img.shape[0]} pixels is too small")
    return np.ascontiguousarray(img[:, :, :3])


def validate_annotation(data: Any, where: str) -> tuple[str | None, tuple[Object3D, ...]]:
    """Check the annotation.json contract; return (scene_id, objects)."""
    if not isinstance(data, Mapping):
        raise SceneError(f"{where}: expected a JSON object")
    classes = data.get("classes")
    if classes is not None and (not isinstance(classes, list) or tuple(classes) != CLASSES):
        raise SceneError(f"{where}: 'classes' must be {list(CLASSES)}, got {classes}")
    objects = data.get("objects", [])
    if not isinstance(objects, list):
        raise SceneError(f"{where}: 'objects' must be a list")
    out: list[Object3D] = []
    seen: set[int] = set()
    for i, obj in enumerate(objects):
        at = f"{where}: objects[{i}]"
        if not isinstance(obj, Mapping):
            raise SceneError(f"{at}: expected an object")
        for key in ("id", "label", "center", "size", "yaw"):
            if key not in obj:
                raise SceneError(f"{at}: missing '{key}'")
        if not isinstance(obj["label"], str) or obj["label"] not in CLASS_TO_ID:
            raise SceneError(f"{at}: label {obj['label']!r} is not one of {', '.join(CLASSES)}")
        try:
            oid = int(obj["id"])
            center = _numbers(obj["center"])
            size = _numbers(obj["size"])
            yaw = float(obj["yaw"])
        except (TypeError, ValueError, OverflowError):
            raise SceneError(f"{at}: id, center, size and yaw must be numbers") from None
        if len(center) != 3 or len(size) != 3:
            raise SceneError(f"{at}: center and size need 3 numbers each")
        if not all(math.isfinite(v) for v in (*center, *size, yaw)):
            raise SceneError(f"{at}: center, size or yaw is not finite")
        if min(size) <= 0:
            raise SceneError(f"{at}: size must be positive, got {list(size)}")
        if oid in seen:
            raise SceneError(f"{at}: duplicate object id {oid}")
        seen.add(oid)
        out.append(Object3D(oid, obj["label"], center, size, yaw))  # type: ignore[arg-type]
    scene_id = data.get("scene_id")
    if scene_id is not None and (isinstance(scene_id, bool)
                                 or not isinstance(scene_id, (str, int)) or scene_id == ""):
        raise SceneError(f"{where}: 'scene_id' must be a name, got {scene_id!r}")
    return (str(scene_id) if scene_id is not None else None), tuple(out)


def _numbers(values: Any) -> tuple[float, ...]:
    """A list (tuple, array) of numbers as floats; TypeError for a string or a mapping (whose
    characters or keys would otherwise pass for numbers), ValueError / OverflowError as
    ``float`` gives them."""
    if isinstance(values, (str, bytes, Mapping)):
        raise TypeError(f"expected a list of numbers, got {type(values).__name__}")
    return tuple(float(v) for v in values)


# --------------------------------------------------------------------------------------------
# Reading.


def check_regular_file(path: Path) -> None:
    """SceneError unless ``path`` is a regular file or a symbolic link to one (which may lie
    outside the scene). Every reader here checks first: opening a pipe blocks until someone
    writes to it and a device such as /dev/zero never ends."""
    if path.is_file():
        return
    if path.is_symlink():
        what = "a symbolic link to a missing file" if not path.exists() else (
            "a symbolic link to something that is not a regular file")
    else:
        what = "missing" if not path.exists() else (
            "not a regular file (a directory, pipe or device)")
    raise SceneError(f"{path}: {what}")


def _present(path: Path) -> bool:
    """Whether an optional file is there: a symbolic link to nothing counts (the reader then
    says it is broken) rather than passing for an absent file."""
    return path.exists() or path.is_symlink()


def read_matrix(path: Path) -> np.ndarray:
    """A whitespace-separated matrix text file as float64; SceneError when unreadable."""
    check_regular_file(path)
    try:
        rows = [line.split() for line in path.read_text().splitlines() if line.strip()]
        return np.array([[float(v) for v in row] for row in rows], dtype=np.float64)
    except (OSError, UnicodeDecodeError) as exc:
        raise SceneError(f"{path}: cannot read ({exc})") from None
    except ValueError:
        raise SceneError(f"{path}: not a whitespace-separated matrix of numbers") from None


def decode_color(data: np.ndarray) -> np.ndarray | None:
    """Encoded JPEG/PNG bytes (a uint8 array) as (H, W, 3) uint8 RGB, or None when OpenCV
    cannot decode them. The one decoder of colour frames: files (:func:`read_color`) and the
    service's uploads alike.

    The pixels are the stored ones: an EXIF orientation tag is ignored (OpenCV would otherwise
    turn the image), so the decoded size is the header's (:func:`image_size_of`, which the 2D
    boxes are checked against and the intrinsics scaled with) and K, given for the pixel grid
    the camera wrote, stays true (FORMAT.md)."""
    import cv2

    try:
        img = cv2.imdecode(data, cv2.IMREAD_COLOR | cv2.IMREAD_IGNORE_ORIENTATION)
    except cv2.error:
        return None
    if img is None or img.ndim != 3 or img.shape[2] != 3:
        return None
    return cv2.cvtColor(img, cv2.COLOR_BGR2RGB)  # the same bytes as img[..., ::-1], 3x faster


def read_color(path: Path) -> np.ndarray:
    """A colour frame as (H, W, 3) uint8 RGB; its header is read first, and an image of more
    than :data:`MAX_IMAGE_PIXELS` is refused before it is decoded."""
    image_size_of(path)
    try:
        data = np.fromfile(path, dtype=np.uint8)
    except OSError as exc:
        raise SceneError(f"{path}: cannot read ({exc})") from None
    if data.size == 0:
        raise SceneError(f"{path}: empty image file")
    img = decode_color(data)
    if img is None:
        raise SceneError(f"{path}: cannot decode image (corrupt or not JPEG/PNG)")
    return img


def read_depth(path: Path) -> np.ndarray:
    """A depth frame (uint16 PNG, millimetres) as (h, w) float32 metres, 0 = no measurement."""
    import cv2

    check_regular_file(path)
    img = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if img is None:
        raise SceneError(f"{path}: cannot decode depth image")
    if img.dtype != np.uint16 or img.ndim != 2:
        chans = 1 if img.ndim == 2 else img.shape[2]
        raise SceneError(
            f"{path}: depth must be a 16-bit single-channel PNG in millimetres, "
            f"got {img.dtype} with {chans} channel(s)"
        )
    return img.astype(np.float32) / 1000.0


_EMPTY_PLY = (b"ply\nformat binary_little_endian 1.0\nelement vertex 0\nproperty float x\n"
              b"property float y\nproperty float z\nend_header\n")


def read_points(path: Path) -> np.ndarray:
    """Vertices of a PLY point cloud or mesh as (N, 3) float32."""
    import trimesh

    check_regular_file(path)
    with path.open("rb") as fh:
        if fh.read(len(_EMPTY_PLY) + 1) == _EMPTY_PLY:
            return np.zeros((0, 3), np.float32)
    try:
        geom = trimesh.load(path, process=False)
    except Exception as exc:  # trimesh raises many kinds
        raise SceneError(f"{path}: cannot read PLY ({exc})") from None
    verts = np.asarray(getattr(geom, "vertices", np.zeros((0, 3))), dtype=np.float32)
    return verts.reshape(-1, 3)


MAX_IMAGE_PIXELS = 100_000_000
"""The most pixels (width x height, from the header) of a colour frame the scene reader and
``read_color`` accept: 100 Mpx is 0.28 GiB decoded; a crafted header could otherwise ask
OpenCV for up to its own limit of 2^30 px (3 GiB). The service's uploads have a lower,
configurable limit (``service.limits.Limits.max_image_pixels``)."""


def image_size_of(path: Path) -> tuple[int, int]:
    """(width, height) of a JPEG/PNG from its header, without decoding the pixels.

    ``imagesize`` reads only up to the size field (1.3 ms for the benchmark scene's 50 JPEG
    headers, against 3.6 ms for Pillow, which parses every marker before it). The size is the
    stored one, as Pillow gives it: no EXIF rotation."""
    import imagesize

    check_regular_file(path)
    try:
        w, h = imagesize.get(path, exif_rotation=False)
    except (OSError, ValueError):
        w = h = -1
    if w <= 0 or h <= 0:
        raise SceneError(f"{path}: cannot read image header (corrupt or not JPEG/PNG)")
    if w * h > MAX_IMAGE_PIXELS:
        raise SceneError(f"{path}: a {w}x{h} image ({w * h:,} pixels) is more than the "
                         f"{MAX_IMAGE_PIXELS:,} a frame may have; scale it down first")
    return int(w), int(h)


def _frame_files(folder: Path, extensions: Sequence[str]) -> dict[int, Path]:
    files: dict[int, Path] = {}
    if not folder.is_dir():
        return files
    for p in folder.iterdir():
        if p.suffix.lower() in extensions and _ID_PATTERN.fullmatch(p.stem):
            fid = int(p.stem)
            if fid in files:
                raise SceneError(
                    f"{folder}: frame {fid} has two files ({files[fid].name}, {p.name})"
                )
            files[fid] = p
    return files


def _read_json(path: Path) -> Any:
    check_regular_file(path)
    try:
        return json.loads(path.read_text())
    except (OSError, UnicodeDecodeError) as exc:
        raise SceneError(f"{path}: cannot read ({exc})") from None
    except json.JSONDecodeError as exc:
        raise SceneError(f"{path}: invalid JSON ({exc.msg} at line {exc.lineno})") from None
    except (ValueError, RecursionError) as exc:  # a number of over 4300 digits; deep nesting
        raise SceneError(f"{path}: invalid JSON ({exc})") from None


def read_scene(root: str | Path) -> Scene:
    """Read a scene directory (the contract of FORMAT.md).

    Images and depth are not decoded here (frames read them on demand); poses, intrinsics,
    2D boxes and the annotation are read and validated. Raises SceneError naming the file
    for anything outside the contract; frames with NaN/inf poses are skipped with a warning.
    """
    root = Path(root)
    try:
        is_dir = root.is_dir()
    except OSError as exc:  # a name too long for the file system
        raise SceneError(f"{root}: cannot read ({exc.strerror})") from None
    if not is_dir:
        raise SceneError(f"{root}: not a directory")
    colors = _frame_files(root / "color", COLOR_EXTENSIONS)
    if not colors:
        raise SceneError(f"{root / 'color'}: no colour frames (<id>.jpg or <id>.png)")
    poses = _frame_files(root / "pose", (".txt",))
    depths = _frame_files(root / "depth", (".png",))
    k_path = root / "intrinsic" / "intrinsic_color.txt"
    if not _present(k_path):
        raise SceneError(f"{k_path}: missing (the colour intrinsics)")
    K = validate_intrinsics(read_matrix(k_path), str(k_path))
    kd_path = root / "intrinsic" / "intrinsic_depth.txt"
    depth_K = validate_intrinsics(read_matrix(kd_path), str(kd_path)) if _present(kd_path) else None

    frames: list[Frame] = []
    skipped: list[SkippedFrame] = []
    ids = sorted(colors)
    matrices = []
    for fid in ids:
        if fid not in poses:
            raise SceneError(f"{colors[fid]}: no pose file pose/{fid}.txt for this image")
        T = read_matrix(poses[fid])
        if T.shape != (4, 4):
            raise SceneError(f"{poses[fid]}: pose must be 4x4, got shape {T.shape}")
        matrices.append(T)
    stack = np.stack(matrices)  # colors is not empty
    finite, err, det, bottom = pose_checks(stack)  # all frames at once: validate_pose's rules
    for k, fid in enumerate(ids):
        pose_path = poses[fid]
        if not finite[k]:
            reason = f"{pose_path}: pose holds NaN or inf; frame {fid} skipped"
            warnings.warn(reason, SceneWarning, stacklevel=2)
            skipped.append(SkippedFrame(fid, reason))
            continue
        pose = stack[k]
        bad = _pose_error(pose, float(err[k]), float(det[k]), float(bottom[k]), str(pose_path))
        if bad is not None:
            raise bad
        size = image_size_of(colors[fid])
        boxes: tuple[Box2D, ...] | None = None
        box_path = root / "boxes2d" / f"{fid}.json"
        if _present(box_path):
            boxes = validate_boxes2d(_read_json(box_path), size, str(box_path))
        frames.append(
            Frame(
                frame_id=fid,
                K=K,
                pose=pose,
                image_size=size,
                color_path=colors[fid],
                depth_path=depths.get(fid),
                depth_K=depth_K,
                boxes2d=boxes,
            )
        )
    if not frames:
        raise SceneError(f"{root}: no valid frame (all {len(skipped)} poses are NaN/inf)")

    objects: tuple[Object3D, ...] | None = None
    scene_id = root.name
    ann_path = root / "annotation.json"
    if _present(ann_path):
        ann_id, objects = validate_annotation(_read_json(ann_path), str(ann_path))
        scene_id = ann_id or scene_id
    mesh_dir = root / "meshes"
    mesh_paths = _frame_files(mesh_dir, (".ply",))
    return Scene(
        scene_id=scene_id,
        frames=tuple(frames),
        objects=objects,
        root=root,
        skipped=tuple(skipped),
        mesh_paths=mesh_paths,
    )


# --------------------------------------------------------------------------------------------
# Writing.


def _format_matrix(m: np.ndarray) -> str:
    return "\n".join(" ".join(f"{v:.9g}" for v in row) for row in m) + "\n"


def _write_image(path: Path, rgb: np.ndarray) -> None:
    import cv2

    params = [cv2.IMWRITE_JPEG_QUALITY, 95] if path.suffix == ".jpg" else []
    ok, buf = cv2.imencode(path.suffix, np.ascontiguousarray(rgb[:, :, ::-1]), params)
    if not ok:
        raise SceneError(f"{path}: cannot encode image")
    path.write_bytes(buf.tobytes())


def write_scene(
    root: str | Path,
    scene_id: str,
    frames: Sequence[Frame],
    objects: Sequence[Object3D] | None = None,
    scene_points: np.ndarray | None = None,
    meshes: Mapping[int, Any] | None = None,
    color_format: str = "jpg",
) -> Path:
    """Write a scene directory that :func:`read_scene` reads back.

    frames: with ``image`` (H, W, 3) uint8 RGB in memory (or a ``color_path`` to copy), the
        same K for every frame (the contract has one intrinsics file), optional ``depth``
        (h, w) float32 metres written as uint16 millimetres, optional ``boxes2d``.
    scene_points: (N, 3) float32 world-frame surface samples; meshes: object id -> trimesh.
    """
    import trimesh

    if color_format not in ("jpg", "png"):
        raise ValueError(f"color_format must be 'jpg' or 'png', got {color_format!r}")
    if not frames:
        raise ValueError("write_scene needs at least one frame")
    root = Path(root)
    for sub in ("color", "pose", "intrinsic"):
        (root / sub).mkdir(parents=True, exist_ok=True)
    K = np.asarray(frames[0].K, dtype=np.float64)
    for f in frames:
        if not np.allclose(f.K, K):
            raise ValueError(f"frame {f.frame_id}: every frame must share one K in a scene dir")
    K4 = np.eye(4)
    K4[:3, :3] = K
    (root / "intrinsic" / "intrinsic_color.txt").write_text(_format_matrix(K4))
    depth_K = frames[0].depth_K
    if depth_K is not None:
        D4 = np.eye(4)
        D4[:3, :3] = depth_K
        (root / "intrinsic" / "intrinsic_depth.txt").write_text(_format_matrix(D4))

    import cv2

    for f in frames:
        color = root / "color" / f"{f.frame_id}.{color_format}"
        _write_image(color, f.color())
        (root / "pose" / f"{f.frame_id}.txt").write_text(_format_matrix(np.asarray(f.pose)))
        depth = f.depth_m()
        if depth is not None:
            (root / "depth").mkdir(exist_ok=True)
            mm = np.clip(np.round(np.nan_to_num(depth) * 1000.0), 0, 65535).astype(np.uint16)
            cv2.imwrite(str(root / "depth" / f"{f.frame_id}.png"), mm)
        if f.boxes2d is not None:
            (root / "boxes2d").mkdir(exist_ok=True)
            items = [{"label": b.label, "bbox": [round(v, 2) for v in b.bbox], "score": b.score}
                     for b in f.boxes2d]
            (root / "boxes2d" / f"{f.frame_id}.json").write_text(json.dumps(items))

    if objects is not None:
        ann = {
            "scene_id": scene_id,
            "classes": list(CLASSES),
            "objects": [
                {"id": o.id, "label": o.label, "center": [round(float(v), 6) for v in o.center],
                 "size": [round(float(v), 6) for v in o.size], "yaw": round(float(o.yaw), 6)}
                for o in objects
            ],
        }
        (root / "annotation.json").write_text(json.dumps(ann, indent=1))
    if scene_points is not None:
        pts = np.asarray(scene_points, dtype=np.float32).reshape(-1, 3)
        if len(pts):
            trimesh.PointCloud(pts).export(root / "scene_points.ply")
        else:  # trimesh cannot export an empty cloud; an empty PLY still says "no points"
            (root / "scene_points.ply").write_bytes(_EMPTY_PLY)
    if meshes:
        (root / "meshes").mkdir(exist_ok=True)
        for oid, mesh in meshes.items():
            mesh.export(root / "meshes" / f"{oid}.ply")
    return root
