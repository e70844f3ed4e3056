"""The user's own 2D detector behind one small interface: an ONNX export or a Python callable.

ScatterDet scatters points inside the 2D boxes of each frame. Every adapter here is a callable
``detector(image) -> tuple[Box2D, ...]``: image (H, W, 3) uint8 RGB; boxes ``(x0, y0, x1, y1)``
in that image's pixels, labels one of :data:`runtime.scene.CLASSES`, checked by
:func:`runtime.scene.validate_boxes2d`, in descending score. A detection whose source label has
no entry in the class map is dropped (COCO "person"), and so is one scoring below
``score_threshold`` (kept: ``score >= score_threshold``).

- :class:`CallableDetector2D` wraps ``fn(image) -> iterable of {"label", "bbox", "score"?}``.
- :class:`OnnxDetector2D` runs an exported detector in onnxruntime, in one of two layouts that
  it reads off the graph: ``"yolo"`` (ultralytics YOLOv5u / v8 / v11: letterboxed square input,
  one ``(1, 4 + C, N)`` output, decoded and class-wise NMS'd here) or ``"torchvision"``
  (Faster R-CNN / RetinaNet / SSD: boxes, labels and scores after the model's own NMS).

:func:`as_detector2d` builds the right adapter from what a caller holds; :func:`load_class_map`
reads the CLI's ``--detector2d-classes``. Torch-free: numpy, OpenCV and onnxruntime only.
"""

from __future__ import annotations

import abc
import ast
import json
from collections.abc import Callable, Iterable, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any, ClassVar, Literal

import cv2
import numpy as np
from numpy.typing import NDArray

from runtime.boxes2d import nms_2d
from runtime.bundle import resolve_providers
from runtime.scene import CLASS_TO_ID, CLASSES, Box2D, SceneError, validate_boxes2d, validate_image

__all__ = [
    "COCO_TO_SCATTERDET",
    "CallableDetector2D",
    "Detector2D",
    "OnnxDetector2D",
    "OnnxLayout",
    "as_detector2d",
    "load_class_map",
]

ClassMap = Mapping[int | str, str]
"""A detector's label (int class index or str class name) -> one of :data:`CLASSES`."""

Layout = Literal["yolo", "torchvision"]

COCO_TO_SCATTERDET: dict[str, str] = {
    "chair": "chair",
    "couch": "sofa",
    "bed": "bed",
    "dining table": "table",
    "tv": "monitor",
    # A COCO detector scores one screen as "tv" or "laptop" depending on the view (a desk
    # monitor beside a keyboard often comes out "laptop"), and Scan2CAD's monitor is ShapeNet's
    # "display". Mapping both recovers those monitors; the price is that a real open laptop on
    # a desk also becomes a monitor box.
    "laptop": "monitor",
}
"""COCO class names -> ours. Nothing else in COCO is one of our nine classes: no COCO class
covers trash bins, bathtubs, bookshelves or cabinets, and "toilet", "bench", "refrigerator"
or "book" are other objects."""

COCO80_INDEX: dict[str, int] = {
    "chair": 56, "couch": 57, "bed": 59, "dining table": 60, "tv": 62, "laptop": 63}
"""0-based index of the COCO names we map, in the 80-class order of YOLO exports."""

COCO91_ID: dict[str, int] = {
    "chair": 62, "couch": 63, "bed": 65, "dining table": 67, "tv": 72, "laptop": 73}
"""1-based COCO category id (91 ids, background 0) of the names we map, as torchvision
detectors label them."""

DEFAULT_INPUT_SIZE = 640
"""YOLO input side (pixels) when the graph's is dynamic and neither input_size nor the
ultralytics ``imgsz`` metadata says otherwise."""

MAX_CANDIDATES = 1000
"""YOLO anchors kept for NMS, the highest-scoring ones: NMS builds their (K, K) IoU matrix, and
a low score_threshold can let thousands of the 8400 anchors of a 640 input through."""

LETTERBOX_GREY = 114
"""Pad value of the YOLO letterbox (ultralytics' choice), uint8."""

SUPPORTED_LAYOUTS = (
    "yolo: one input (1, 3, S, S) and one output (1, 4 + C, N) or (1, N, 4 + C); "
    "torchvision: outputs boxes (N, 4), labels (N,), scores (N,), optionally with a batch "
    "dim of 1"
)


# --------------------------------------------------------------------------------------------
# Checks shared by the adapters


def _check_fraction(value: Any, where: str) -> float:
    """``value`` as a float in [0, 1]; a ValueError naming ``where`` otherwise."""
    if isinstance(value, bool) or not isinstance(value, (int, float, np.integer, np.floating)):
        raise ValueError(f"{where} must be a number in [0, 1], got {value!r}")
    out = float(value)
    if not 0.0 <= out <= 1.0:
        raise ValueError(f"{where} must lie in [0, 1], got {out}")
    return out


def _check_class_map(class_map: Any, where: str = "class_map") -> dict[int | str, str]:
    """A copy of ``class_map`` with int keys made Python ints; every value one of CLASSES."""
    if not isinstance(class_map, Mapping):
        raise ValueError(f"{where} must map detector labels to class names, got "
                         f"{type(class_map).__name__}")
    if not class_map:
        raise ValueError(f"{where} is empty: every detection would be dropped")
    out: dict[int | str, str] = {}
    for key, value in class_map.items():
        if isinstance(key, bool) or not isinstance(key, (int, np.integer, str)):
            raise ValueError(f"{where} key {key!r} must be an int class index or a str name")
        if not isinstance(value, str) or value not in CLASS_TO_ID:
            raise ValueError(f"{where}[{key!r}] = {value!r} is not one of {', '.join(CLASSES)}")
        out[key if isinstance(key, str) else int(key)] = value
    return out


def _boxes_from_arrays(xyxy: NDArray[np.float64], scores: NDArray[np.float64],
                       class_ids: NDArray[np.int64], image_size: tuple[int, int],
                       where: str) -> tuple[Box2D, ...]:
    """Box2D of already mapped and thresholded detections, by descending score.

    xyxy: (K, 4) float64 image pixels, clipped here to the image; boxes left empty by the clip
    are dropped. scores: (K,) float64. class_ids: (K,) int64 indices into CLASSES.
    """
    w, h = image_size
    clipped = np.clip(xyxy, 0.0, np.array([w, h, w, h], dtype=np.float64))  # (K, 4)
    ok = (clipped[:, 2] > clipped[:, 0]) & (clipped[:, 3] > clipped[:, 1])
    clipped, scores, class_ids = clipped[ok], scores[ok], class_ids[ok]
    order = np.argsort(-scores, kind="stable")
    items = [Box2D(label=CLASSES[int(class_ids[i])],
                   bbox=(float(clipped[i, 0]), float(clipped[i, 1]), float(clipped[i, 2]),
                         float(clipped[i, 3])),
                   score=float(scores[i])) for i in order]
    return validate_boxes2d(items, image_size, where)


# --------------------------------------------------------------------------------------------
# The interface


class Detector2D(abc.ABC):
    """A 2D detector as ScatterDet calls it: ``detector(image) -> tuple[Box2D, ...]``.

    kind: ``"onnx"`` or ``"callable"``. score_threshold: detections scoring below it are
    dropped.
    """

    kind: ClassVar[str]
    score_threshold: float

    @abc.abstractmethod
    def __call__(self, image: np.ndarray) -> tuple[Box2D, ...]:
        """Boxes of ``image`` (H, W, 3) uint8 RGB, in its pixels, by descending score."""

    @abc.abstractmethod
    def describe(self) -> dict[str, Any]:
        """JSON-ready summary: kind, name, layout, class_map_size, score_threshold (and more)."""


class CallableDetector2D(Detector2D):
    """A Python function as a 2D detector.

    fn(image) with image (H, W, 3) uint8 RGB returns an iterable of mappings
    ``{"label": str | int, "bbox": (x0, y0, x1, y1) image pixels, "score": float in [0, 1]}``
    (score optional, default 1). Labels go through ``class_map`` when given (labels without an
    entry are dropped), else must be one of CLASSES. Boxes more than half a pixel outside the
    image, a failing fn or a malformed result raise a ValueError naming the detection and field.
    """

    kind: ClassVar[str] = "callable"

    def __init__(self, fn: Callable[[np.ndarray], Iterable[Mapping[str, Any]]], *,
                 class_map: ClassMap | None = None, score_threshold: float = 0.3) -> None:
        if not callable(fn):
            raise TypeError(f"fn must be callable, got {type(fn).__name__}")
        self.fn = fn
        self.name: str = getattr(fn, "__qualname__", type(fn).__qualname__)
        self.class_map = None if class_map is None else _check_class_map(class_map)
        self.score_threshold = _check_fraction(score_threshold, "score_threshold")

    def __repr__(self) -> str:
        return f"CallableDetector2D({self.name})"

    def describe(self) -> dict[str, Any]:
        return {"kind": self.kind, "name": self.name, "layout": None,
                "class_map_size": None if self.class_map is None else len(self.class_map),
                "score_threshold": self.score_threshold}

    def __call__(self, image: np.ndarray) -> tuple[Box2D, ...]:
        img = validate_image(image, "detector2d image")
        size = (int(img.shape[1]), int(img.shape[0]))
        try:
            raw = self.fn(img)
        except Exception as exc:
            raise ValueError(f"detector2d {self.name} raised {type(exc).__name__}: {exc}"
                             ) from exc
        if isinstance(raw, (str, bytes, Mapping)) or not isinstance(raw, Iterable):
            raise ValueError(f"detector2d {self.name} returned a {type(raw).__name__}, expected "
                             "an iterable of mappings with 'label', 'bbox' and 'score'")
        try:
            items = list(raw)
        except Exception as exc:
            raise ValueError(f"detector2d {self.name}: iterating its result raised "
                             f"{type(exc).__name__}: {exc}") from exc
        kept: list[Box2D] = []
        for i, item in enumerate(items):
            box = self._detection(item, f"detector2d returned detection {i}", size)
            if box is not None and box.score >= self.score_threshold:
                kept.append(box)
        kept.sort(key=lambda b: -b.score)
        return tuple(kept)

    def _detection(self, item: Any, at: str, size: tuple[int, int]) -> Box2D | None:
        """One returned detection as a Box2D; None when its label is not in the class map."""
        if not isinstance(item, Mapping):
            raise ValueError(f"{at} is a {type(item).__name__}, not a mapping with 'label' and "
                             "'bbox'")
        for key in ("label", "bbox"):
            if key not in item:
                raise ValueError(f"{at} without {key!r}")
        label = item["label"]
        if isinstance(label, np.integer):
            label = int(label)
        if isinstance(label, bool) or not isinstance(label, (int, str)):
            raise ValueError(f"{at} has 'label' {label!r} of type {type(label).__name__}, "
                             "expected a str or an int")
        if self.class_map is None:
            if label not in CLASS_TO_ID:
                raise ValueError(f"{at} has 'label' {label!r}, not one of {', '.join(CLASSES)}; "
                                 "pass a class_map to map the detector's labels")
            name = str(label)
        else:
            mapped = self.class_map.get(label)
            if mapped is None:
                return None
            name = mapped
        bbox = item["bbox"]
        if isinstance(bbox, (str, bytes, Mapping)) or not isinstance(bbox, Iterable):
            raise ValueError(f"{at} has 'bbox' {bbox!r}, expected 4 numbers x0, y0, x1, y1")
        try:
            coords = [float(v) for v in bbox]
        except (TypeError, ValueError):
            raise ValueError(f"{at} has 'bbox' {bbox!r}, expected 4 numbers x0, y0, x1, y1"
                             ) from None
        if len(coords) != 4:
            raise ValueError(f"{at} has 'bbox' of {len(coords)} numbers, expected 4 "
                             "(x0, y0, x1, y1)")
        score = item.get("score", 1.0)
        if isinstance(score, bool) or not isinstance(score, (int, float, np.integer,
                                                             np.floating)):
            raise ValueError(f"{at} has 'score' {score!r}, expected a number in [0, 1]")
        try:
            (box,) = validate_boxes2d([{"label": name, "bbox": coords, "score": float(score)}],
                                      size, "detector2d")
        except SceneError as exc:
            raise ValueError(f"{at}: {str(exc).removeprefix('detector2d[0]: ')}") from None
        return box


# --------------------------------------------------------------------------------------------
# ONNX exports


@dataclass(frozen=True)
class OnnxLayout:
    """What :class:`OnnxDetector2D` read off a graph.

    layout: ``"yolo"`` or ``"torchvision"``. input_name: the graph's one input; input_rank 4
    for ``(1, 3, H, W)``, 3 for ``(3, H, W)``; input_dtype: float32 or float16.
    input_size: ``(width, height)`` pixels the image is fitted to (YOLO: letterboxed;
    torchvision: resized), or None: the image goes in at its own size (torchvision with dynamic
    H, W). outputs: the output names read, YOLO ``(pred,)``, torchvision
    ``(boxes, labels, scores)``.
    """

    layout: Layout
    input_name: str
    input_rank: int
    input_dtype: type[np.floating[Any]]
    input_size: tuple[int, int] | None
    outputs: tuple[str, ...]


@dataclass(frozen=True)
class _Port:
    """One graph input or output: name, onnxruntime type string, shape (int, str or None)."""

    name: str
    type: str
    shape: tuple[int | str | None, ...]

    def describe(self) -> str:
        dims = ", ".join("?" if d is None else str(d) for d in self.shape)
        return f"{self.name!r} {self.type} ({dims})"


def _ports(args: Iterable[Any]) -> list[_Port]:
    out = []
    for a in args:
        shape = a.shape if isinstance(a.shape, (list, tuple)) else ()
        out.append(_Port(a.name, str(a.type), tuple(shape)))
    return out


def _is_float(p: _Port) -> bool:
    return p.type in ("tensor(float)", "tensor(float16)", "tensor(double)")


def _is_int(p: _Port) -> bool:
    return p.type.startswith("tensor(int") or p.type.startswith("tensor(uint")


def _is_rows(p: _Port, width: int | None) -> bool:
    """Shape (N, width) or (1, N, width); width None: (N,) or (1, N)."""
    if width is None:
        return len(p.shape) == 1 or (len(p.shape) == 2 and p.shape[0] in (1, None)
                                     and p.shape[1] != 4)
    return p.shape[-1:] == (width,) and (len(p.shape) == 2 or (len(p.shape) == 3
                                                               and p.shape[0] in (1, None)))


def _torchvision_outputs(outs: list[_Port]) -> tuple[str, str, str] | None:
    """Names of the (boxes, labels, scores) outputs: by name, else by dtype and shape."""
    named = [[o.name for o in outs if role in o.name.lower()] for role in ("box", "label",
                                                                           "score")]
    if all(len(n) == 1 for n in named) and len({n[0] for n in named}) == 3:
        return named[0][0], named[1][0], named[2][0]
    boxes = [o for o in outs if _is_float(o) and _is_rows(o, 4)]
    labels = [o for o in outs if _is_int(o) and _is_rows(o, None)]
    scores = [o for o in outs if _is_float(o) and _is_rows(o, None) and o not in boxes]
    if len(boxes) == len(labels) == len(scores) == 1:
        return boxes[0].name, labels[0].name, scores[0].name
    return None


def _parse_input_size(value: Any) -> tuple[int, int] | None:
    """input_size as (width, height): an int S is (S, S)."""
    if value is None:
        return None
    if isinstance(value, (int, np.integer)) and not isinstance(value, bool):
        pair: tuple[Any, ...] = (value, value)
    elif isinstance(value, (tuple, list)) and len(value) == 2:
        pair = tuple(value)
    else:
        raise ValueError(f"input_size must be an int or (width, height), got {value!r}")
    if any(isinstance(v, bool) or not isinstance(v, (int, np.integer)) or v < 1 for v in pair):
        raise ValueError(f"input_size must hold positive ints, got {value!r}")
    return int(pair[0]), int(pair[1])


def _literal(meta: Mapping[str, str], key: str, where: str) -> Any:
    """The Python literal in metadata entry ``key`` (ast.literal_eval, never eval)."""
    try:
        return ast.literal_eval(meta[key])
    except (ValueError, TypeError, SyntaxError, MemoryError, RecursionError):
        raise ValueError(f"{where}: metadata {key!r} is not a Python literal: "
                         f"{meta[key][:80]!r}") from None


def _metadata_names(meta: Mapping[str, str], where: str) -> dict[int, str] | None:
    """The ``names`` metadata entry (ultralytics: ``"{0: 'person', ...}"``) as index -> name."""
    if "names" not in meta:
        return None
    value = _literal(meta, "names", where)
    if isinstance(value, (list, tuple)):
        value = dict(enumerate(value))
    if not isinstance(value, dict) or not all(
            isinstance(k, int) and isinstance(v, str) for k, v in value.items()):
        raise ValueError(f"{where}: metadata 'names' must map class indices to names, got "
                         f"{meta['names'][:80]!r}")
    return dict(value)


def _metadata_imgsz(meta: Mapping[str, str], where: str) -> tuple[int, int] | None:
    """The ultralytics ``imgsz`` metadata entry (``[h, w]`` or an int) as (width, height)."""
    if "imgsz" not in meta:
        return None
    value = _literal(meta, "imgsz", where)
    if isinstance(value, (list, tuple)) and len(value) == 2:
        return _parse_input_size((value[1], value[0]))
    return _parse_input_size(value)


def _label_map(class_map: dict[int | str, str] | None, names: dict[int, str] | None,
               layout: Layout, where: str) -> dict[int, str]:
    """Source class index -> our class name, from class_map, the names metadata or COCO."""
    if class_map is None:
        if names is not None:
            out = {i: COCO_TO_SCATTERDET.get(n, n) for i, n in names.items()}
            out = {i: n for i, n in out.items() if n in CLASS_TO_ID}
            if not out:
                raise ValueError(f"{where}: none of the classes in its 'names' metadata maps to "
                                 f"{', '.join(CLASSES)}; pass a class_map")
            return out
        ids = COCO80_INDEX if layout == "yolo" else COCO91_ID
        return {ids[n]: ours for n, ours in COCO_TO_SCATTERDET.items()}
    resolved: dict[int, str] = {}
    for key, value in class_map.items():
        if isinstance(key, int):
            resolved[key] = value
            continue
        if names is None:
            raise ValueError(f"class_map key {key!r} is a class name, but {where} has no "
                             "'names' metadata to look it up in; key it by class index")
        hits = [i for i, n in names.items() if n == key]
        if not hits:
            raise ValueError(f"class_map key {key!r} is not a class name in the 'names' "
                             f"metadata of {where}")
        resolved.update({i: value for i in hits})
    return resolved


def _letterbox(image: np.ndarray, size: tuple[int, int]) -> tuple[np.ndarray, float, int, int]:
    """Fit ``image`` (h, w, 3) uint8 into ``size`` = (W, H): resized keeping its aspect by
    ``scale`` = min(W / w, H / h), centred, padded with LETTERBOX_GREY (ultralytics' LetterBox:
    an odd pad puts the extra pixel right / bottom). Returns (H, W, 3) uint8, scale, and the
    left and top pad in pixels; an input pixel x maps back to ``(x - left) / scale``."""
    h, w = image.shape[:2]
    W, H = size
    scale = min(W / w, H / h)
    nw, nh = max(1, round(w * scale)), max(1, round(h * scale))
    dw, dh = (W - nw) / 2, (H - nh) / 2
    left, right = round(dw - 0.1), round(dw + 0.1)
    top, bottom = round(dh - 0.1), round(dh + 0.1)
    resized = image if (nw, nh) == (w, h) else cv2.resize(image, (nw, nh),
                                                          interpolation=cv2.INTER_LINEAR)
    boxed = cv2.copyMakeBorder(resized, top, bottom, left, right, cv2.BORDER_CONSTANT,
                               value=(LETTERBOX_GREY,) * 3)
    return boxed, scale, left, top


class OnnxDetector2D(Detector2D):
    """An exported 2D detector run by onnxruntime.

    path: the .onnx file. class_map: detector label (int class index, or a class name of the
    graph's ``names`` metadata) -> one of CLASSES; None: the ``names`` metadata through
    :data:`COCO_TO_SCATTERDET` (names that already are ours map to themselves), else COCO's
    indices for the layout. score_threshold, iou_threshold: in [0, 1]; the IoU one is the YOLO
    layout's class-wise NMS (:func:`runtime.boxes2d.nms_2d` over the MAX_CANDIDATES best
    anchors, by our classes, so a "tv" and a "laptop" box on one screen merge).
    input_size: int S or (width, height) pixels for a graph whose input size is dynamic (YOLO
    default: the ``imgsz`` metadata, else 640); a fixed graph's own size wins and a different
    input_size is an error. providers: as :func:`runtime.bundle.resolve_providers` (default
    CPU). layout: "yolo" or "torchvision" to override the detection from the graph's outputs.
    """

    kind: ClassVar[str] = "onnx"

    def __init__(self, path: str | Path, *, class_map: ClassMap | None = None,
                 score_threshold: float = 0.3, iou_threshold: float = 0.5,
                 input_size: int | tuple[int, int] | None = None,
                 providers: list[str] | None = None, layout: Layout | None = None) -> None:
        self.path = Path(path)
        self.where = f"detector2d {self.path.name}"
        if not self.path.exists():
            raise ValueError(f"detector2d model {self.path} does not exist")
        if not self.path.is_file():
            raise ValueError(f"detector2d model {self.path} is not a file")
        if layout not in (None, "yolo", "torchvision"):
            raise ValueError(f"layout must be 'yolo', 'torchvision' or None, got {layout!r}")
        self.score_threshold = _check_fraction(score_threshold, "score_threshold")
        self.iou_threshold = _check_fraction(iou_threshold, "iou_threshold")
        checked = None if class_map is None else _check_class_map(class_map)
        asked_size = _parse_input_size(input_size)
        self.session = self._open(providers)
        meta = dict(self.session.get_modelmeta().custom_metadata_map)
        self.names = _metadata_names(meta, str(self.path))
        self.layout = self._read_layout(layout, asked_size, meta)
        self.label_map = _label_map(checked, self.names, self.layout.layout, str(self.path))
        top = max(self.label_map, default=-1)
        self._lut = np.full(max(top + 1, 0), -1, dtype=np.int64)  # source index -> our id
        for i, name in self.label_map.items():
            if i >= 0:
                self._lut[i] = CLASS_TO_ID[name]

    def __repr__(self) -> str:
        return f"OnnxDetector2D({str(self.path)!r}, layout={self.layout.layout!r})"

    def describe(self) -> dict[str, Any]:
        size = self.layout.input_size
        return {"kind": self.kind, "name": self.path.name, "layout": self.layout.layout,
                "class_map_size": len(self.label_map), "score_threshold": self.score_threshold,
                "iou_threshold": self.iou_threshold,
                "input_size": None if size is None else list(size)}

    def _open(self, providers: list[str] | None) -> Any:
        import onnxruntime as ort

        chosen = resolve_providers(providers)
        opts = ort.SessionOptions()
        opts.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
        try:
            return ort.InferenceSession(str(self.path), sess_options=opts, providers=chosen)
        except Exception as exc:  # onnxruntime raises its own types for a bad file
            raise ValueError(f"detector2d model {self.path} is not an ONNX model onnxruntime "
                             f"can load: {exc}") from exc

    def _unsupported(self, why: str, outs: list[_Port]) -> ValueError:
        return ValueError(f"{self.where}: {why}; its outputs are "
                          f"{'; '.join(o.describe() for o in outs)}. Supported layouts: "
                          f"{SUPPORTED_LAYOUTS}")

    def _read_layout(self, asked: Layout | None, size: tuple[int, int] | None,
                     meta: Mapping[str, str]) -> OnnxLayout:
        ins, outs = _ports(self.session.get_inputs()), _ports(self.session.get_outputs())
        if len(ins) != 1:
            raise ValueError(f"{self.where}: expected one image input, the graph has "
                             f"{'; '.join(i.describe() for i in ins)}")
        inp = ins[0]
        dtypes: dict[str, type[np.floating[Any]]] = {"tensor(float)": np.float32,
                                                     "tensor(float16)": np.float16}
        rank = len(inp.shape)
        batch = inp.shape[0] if rank == 4 else 1
        channels = inp.shape[-3] if rank >= 3 else 3
        fits = (rank in (3, 4) and (batch == 1 or not isinstance(batch, int))
                and (channels == 3 or not isinstance(channels, int)))
        if inp.type not in dtypes or not fits:
            raise ValueError(f"{self.where}: input {inp.describe()} is not a float image of "
                             "shape (1, 3, H, W) or (3, H, W)")
        h, w = inp.shape[-2], inp.shape[-1]
        fixed = (w, h) if isinstance(w, int) and isinstance(h, int) else None
        tv = _torchvision_outputs(outs)
        yolo = len(outs) >= 1 and _is_float(outs[0]) and len(outs[0].shape) == 3
        layout: Layout
        names: tuple[str, ...]
        if asked == "torchvision" or (asked is None and tv is not None):
            if tv is None:
                raise self._unsupported("no boxes, labels and scores outputs found", outs)
            layout, names = "torchvision", tv
        elif asked == "yolo" or (asked is None and yolo and len(outs) == 1):
            if not yolo:
                raise self._unsupported("the first output is not a rank-3 float tensor", outs)
            layout, names = "yolo", (outs[0].name,)
        else:
            raise self._unsupported("the layout cannot be recognised", outs)
        if layout == "yolo" and len(inp.shape) != 4:
            raise ValueError(f"{self.where}: a YOLO export takes (1, 3, S, S), got "
                             f"{inp.describe()}")
        if fixed is not None:
            if size is not None and size != fixed:
                raise ValueError(f"input_size {size} differs from the fixed input "
                                 f"{fixed[0]}x{fixed[1]} (width x height) of {self.path}")
            size = fixed
        elif size is None and layout == "yolo":
            size = _metadata_imgsz(meta, str(self.path)) or (DEFAULT_INPUT_SIZE,) * 2
        return OnnxLayout(layout=layout, input_name=inp.name, input_rank=len(inp.shape),
                          input_dtype=dtypes[inp.type], input_size=size, outputs=names)

    def _classes(self, labels: NDArray[np.int64]) -> NDArray[np.int64]:
        """Our class ids (N,) of source labels (N,); -1 where the class map has no entry."""
        inside = (labels >= 0) & (labels < len(self._lut))
        return np.where(inside, self._lut[np.where(inside, labels, 0)], -1)

    def _run(self, pixels: np.ndarray) -> list[np.ndarray]:
        """The graph's outputs for ``pixels`` (H, W, 3) uint8 RGB, scaled to [0, 1]."""
        x = np.ascontiguousarray(pixels.transpose(2, 0, 1), dtype=np.float32) / 255  # (3, H, W)
        x = x.astype(self.layout.input_dtype, copy=False)
        if self.layout.input_rank == 4:
            x = x[None]  # (1, 3, H, W)
        try:
            return list(self.session.run(list(self.layout.outputs), {self.layout.input_name: x}))
        except Exception as exc:
            raise ValueError(f"{self.where}: onnxruntime failed on an input of shape "
                             f"{x.shape}: {exc}") from exc

    def __call__(self, image: np.ndarray) -> tuple[Box2D, ...]:
        img = validate_image(image, "detector2d image")
        size = (int(img.shape[1]), int(img.shape[0]))
        if self.layout.layout == "yolo":
            return self._yolo(img, size)
        return self._torchvision(img, size)

    def _yolo(self, img: np.ndarray, size: tuple[int, int]) -> tuple[Box2D, ...]:
        target = self.layout.input_size
        if target is None:  # _read_layout sets it for every YOLO graph
            raise ValueError(f"{self.where}: YOLO layout without an input size")
        boxed, scale, left, top = _letterbox(img, target)
        (pred,) = self._run(boxed)
        rows = self._yolo_rows(np.asarray(pred))  # (N, 4 + C)
        cls_scores = rows[:, 4:].astype(np.float64)  # (N, C)
        best = np.argmax(cls_scores, axis=1)  # (N,)
        conf = cls_scores[np.arange(len(rows)), best]
        ours = self._classes(best.astype(np.int64))
        keep = np.flatnonzero((conf >= self.score_threshold) & (ours >= 0))
        keep = keep[np.argsort(-conf[keep], kind="stable")[:MAX_CANDIDATES]]
        cxcywh = rows[keep, :4].astype(np.float64)  # (K, 4) input pixels
        conf, ours = conf[keep], ours[keep]
        half = cxcywh[:, 2:] / 2
        xyxy = np.concatenate([cxcywh[:, :2] - half, cxcywh[:, :2] + half], axis=1)
        xyxy = (xyxy - np.array([left, top, left, top], dtype=np.float64)) / scale  # image px
        kept = nms_2d(xyxy, conf, ours, self.iou_threshold)
        return _boxes_from_arrays(xyxy[kept], conf[kept], ours[kept], size, self.where)

    def _yolo_rows(self, pred: np.ndarray) -> np.ndarray:
        """(N, 4 + C) rows of a (1, 4 + C, N) or (1, N, 4 + C) output."""
        if pred.ndim != 3 or pred.shape[0] != 1:
            raise ValueError(f"{self.where}: YOLO output has shape {pred.shape}, expected "
                             "(1, 4 + C, N) or (1, N, 4 + C)")
        a, b = pred.shape[1:]
        if self.names is not None:
            width = 4 + len(self.names)
            if a == width and b != width:
                return pred[0].T
            if b == width and a != width:
                return pred[0]
            raise ValueError(f"{self.where}: YOLO output of shape {pred.shape} is not "
                             f"(1, {width}, N) nor (1, N, {width}) for the {len(self.names)} "
                             "classes of its 'names' metadata")
        if a == b:
            raise ValueError(f"{self.where}: YOLO output of shape {pred.shape} is ambiguous: "
                             "4 + C equals N")
        width = min(a, b)
        if width < 5:
            raise ValueError(f"{self.where}: YOLO output of shape {pred.shape} has no class "
                             "scores")
        if width == 85:
            raise ValueError(f"{self.where}: YOLO output of shape {pred.shape} looks like "
                             "YOLOv5/v7 with an objectness column (4 + 1 + 80), which is not "
                             "supported; export with ultralytics (YOLOv5u, v8, v11)")
        return pred[0].T if a < b else pred[0]

    def _torchvision(self, img: np.ndarray, size: tuple[int, int]) -> tuple[Box2D, ...]:
        target = self.layout.input_size
        w, h = size
        if target is not None and target != size:
            pixels = cv2.resize(img, target, interpolation=cv2.INTER_LINEAR)
            sx, sy = w / target[0], h / target[1]
        else:
            pixels, sx, sy = img, 1.0, 1.0
        boxes, labels, scores = (np.asarray(o) for o in self._run(pixels))
        if boxes.ndim == 3 and boxes.shape[0] == 1:
            boxes = boxes[0]
        if labels.ndim == 2 and labels.shape[0] == 1:
            labels = labels[0]
        if scores.ndim == 2 and scores.shape[0] == 1:
            scores = scores[0]
        n = len(boxes)
        if boxes.shape != (n, 4) or labels.shape != (n,) or scores.shape != (n,):
            raise ValueError(f"{self.where}: outputs of shapes boxes {boxes.shape}, labels "
                             f"{labels.shape}, scores {scores.shape} are not (N, 4), (N,), (N,)")
        if not np.issubdtype(labels.dtype, np.integer):
            labels = np.rint(labels)
        ours = self._classes(labels.astype(np.int64))
        conf = scores.astype(np.float64)
        keep = (conf >= self.score_threshold) & (ours >= 0)
        xyxy = boxes[keep].astype(np.float64) * np.array([sx, sy, sx, sy])  # (K, 4) image px
        return _boxes_from_arrays(xyxy, conf[keep], ours[keep], size, self.where)


# --------------------------------------------------------------------------------------------
# Builders


def as_detector2d(spec: Any, *, class_map: ClassMap | None = None,
                  score_threshold: float | None = None) -> Detector2D:
    """The adapter for ``spec``: a str or Path is an ONNX file (:class:`OnnxDetector2D`), a
    callable is wrapped (:class:`CallableDetector2D`), an adapter is returned as it is (then
    class_map and score_threshold must be left unset). score_threshold default 0.3."""
    if isinstance(spec, Detector2D):
        if class_map is not None or score_threshold is not None:
            raise ValueError(f"class_map and score_threshold configure a new adapter; {spec!r} "
                             "is one already")
        return spec
    threshold = 0.3 if score_threshold is None else score_threshold
    if isinstance(spec, (str, Path)):
        return OnnxDetector2D(spec, class_map=class_map, score_threshold=threshold)
    if callable(spec):
        return CallableDetector2D(spec, class_map=class_map, score_threshold=threshold)
    raise TypeError(f"a 2D detector is an ONNX path, a callable or a Detector2D, got "
                    f"{type(spec).__name__}")


def load_class_map(text_or_path: str | Path) -> dict[int | str, str] | None:
    """Read ``--detector2d-classes``: a JSON file or JSON object string mapping detector labels
    to our class names (keys that are digit strings become int class indices), or ``"coco"``
    for the adapters' defaults, returned as None."""
    where = "detector2d classes"
    if isinstance(text_or_path, str):
        stripped = text_or_path.strip()
        if stripped.lower() == "coco":
            return None
        if stripped.startswith("{"):
            text, source = stripped, "the JSON string"
        else:
            text_or_path = Path(stripped)
    elif not isinstance(text_or_path, Path):
        raise TypeError(f"{where}: expected a str or Path, got {type(text_or_path).__name__}")
    if isinstance(text_or_path, Path):
        if not text_or_path.is_file():
            raise ValueError(f"{where}: {str(text_or_path)!r} is neither 'coco', a JSON object "
                             "nor a file")
        text, source = text_or_path.read_text(encoding="utf-8"), str(text_or_path)
    try:
        data = json.loads(text)
    except json.JSONDecodeError as exc:
        raise ValueError(f"{where}: {source} is not valid JSON: {exc}") from None
    if not isinstance(data, dict):
        raise ValueError(f"{where}: {source} must hold a JSON object of label -> class name, "
                         f"got {type(data).__name__}")
    keyed = {int(k) if k.isascii() and k.isdigit() else k: v for k, v in data.items()}
    return _check_class_map(keyed, where)
