"""The browser viewer: one self-contained HTML page (three.js and the viewer's script inlined,
data embedded) that shows a :class:`~sdk.detector.DetectionResult` in 3D, offline.

    from sdk import Detector
    from sdk.viewer import save_viewer
    detector = Detector()
    save_viewer(detector.detect("scans/scene0000_00"), "out/viewer.html", detector.classes)

The page itself is built from ``viewer/`` (``npm ci && npm run build`` there, which
``scripts/setup.sh`` runs) into ``viewer/dist/viewer.html``, a template with one data slot;
this module fills the slot with a JSON document (:data:`VIEWER_FORMAT`):

- ``mode``: ``"result"`` (a result to show) or ``"upload"`` (the service's form, no result);
- the constants the page draws with, taken from here so that they are written once:
  ``classes``, ``class_colors`` (:data:`sdk.visualize.CLASS_COLORS`, sRGB), ``box_edges``
  (corner index pairs of :func:`runtime.boxes.box_corners`' order), ``score_colors`` (256
  sRGB colours of :func:`sdk.io.score_colors`, surface score 0 to 1) and ``threshold``
  (the slider's starting value);
- ``result``: detections as in ``detections.json`` plus ``class_id``; ``points`` (P, 3)
  and ``surface_scores`` (P,) as base64 little-endian float32 (world frame, metres);
  ``frames``: each keyframe's ``id``, ``K`` (3, 3) pixels of its full-size image, ``pose``
  (4, 4) camera-to-world, ``width``/``height`` of that image and ``image`` (a JPEG data URL,
  at most :data:`FRAME_WIDTH` pixels wide); ``meshes``: per reconstructed detection its
  ``vertices`` (V, 3) uint16 base64, world frame ``origin + vertices * step`` (metres), and
  ``faces`` (T, 3) base64 uint16 or uint32 (``index_bytes`` 2 or 4); ``box_source``: where
  the 2D boxes came from (``DetectionResult.box_source``: given, bundle, user or none).

Torch-free.
"""

from __future__ import annotations

import base64
import json
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from runtime.scene import CLASSES, Frame
from sdk.detector import DetectionResult
from sdk.io import _parent_made, score_colors
from sdk.visualize import CLASS_COLORS, box_edges

__all__ = ["DEFAULT_THRESHOLD", "FRAME_WIDTH", "VIEWER_FORMAT", "ViewerNotBuilt",
           "page_constants", "render_page", "result_payload", "save_viewer", "upload_page",
           "viewer_html", "viewer_template_path"]

VIEWER_FORMAT = "scatterdet-viewer/1"
DEFAULT_THRESHOLD = 0.2
"""Where the page's score slider starts (the README's pictures show boxes from 0.2)."""
FRAME_WIDTH = 320
"""Widest keyframe picture embedded, pixels (larger frames are scaled down, aspect kept)."""
DATA_SLOT = "/*SCATTERDET_DATA*/"
"""The placeholder of the built template that the JSON document replaces (once)."""

_ROOT = Path(__file__).resolve().parent.parent
_JPEG_QUALITY = 85


class ViewerNotBuilt(ValueError):
    """The viewer's template (``viewer/dist/viewer.html``) is missing or not a template."""


def viewer_template_path() -> Path:
    """The built page template: the copy an installed wheel carries (``sdk/viewer_page/``,
    put there by setup.py), else ``viewer/dist/viewer.html`` of the checkout."""
    packaged = Path(__file__).resolve().parent / "viewer_page" / "viewer.html"
    if packaged.is_file():
        return packaged
    return _ROOT / "viewer" / "dist" / "viewer.html"


def _template(path: str | Path | None) -> str:
    where = Path(path) if path is not None else viewer_template_path()
    if not where.is_file():
        raise ViewerNotBuilt(f"{where}: the viewer page is not built; run scripts/setup.sh "
                             "(or `npm ci && npm run build` in viewer/)")
    text = where.read_text(encoding="utf-8")
    if text.count(DATA_SLOT) != 1:
        raise ViewerNotBuilt(f"{where}: expected the data slot {DATA_SLOT} exactly once, found "
                             f"it {text.count(DATA_SLOT)} times; rebuild it (npm run build in "
                             "viewer/)")
    return text


def page_constants(classes: Sequence[str] | None = None,
                   threshold: float = DEFAULT_THRESHOLD) -> dict[str, Any]:
    """The part of the page's document every page has: class names and colours, box edges,
    the surface-score colour map, the slider's starting threshold (in [0, 1])."""
    names = [str(c) for c in (CLASSES if classes is None else classes)]
    if not names:
        raise ValueError("the viewer needs at least one class name")
    if not 0.0 <= float(threshold) <= 1.0:
        raise ValueError(f"viewer threshold must lie in [0, 1], got {threshold}")
    ramp = score_colors(np.linspace(0.0, 1.0, 256))[:, :3]  # (256, 3) uint8 sRGB
    return {
        "format": VIEWER_FORMAT,
        "classes": names,
        "class_colors": [list(CLASS_COLORS[i % len(CLASS_COLORS)]) for i in range(len(names))],
        "box_edges": box_edges().tolist(),
        "score_colors": ramp.tolist(),
        "threshold": float(threshold),
    }


def _b64(array: np.ndarray, dtype: str) -> str:
    return base64.b64encode(np.ascontiguousarray(array, dtype=dtype).tobytes()).decode("ascii")


def _finite(array: np.ndarray, what: str) -> np.ndarray:
    if not np.isfinite(array).all():
        raise ValueError(f"viewer: {what} holds NaN or inf")
    return array


def _frame_entry(frame: Frame, width: int) -> dict[str, Any]:
    """One keyframe: camera, image size and a JPEG data URL of its picture."""
    img = frame.color()  # (H, W, 3) uint8 RGB
    if img.shape[1] > width:
        h = max(1, int(round(width * img.shape[0] / img.shape[1])))
        img = cv2.resize(img, (width, h), interpolation=cv2.INTER_AREA)
    ok, jpeg = cv2.imencode(".jpg", np.ascontiguousarray(img[:, :, ::-1]),
                            [cv2.IMWRITE_JPEG_QUALITY, _JPEG_QUALITY])
    if not ok:
        raise ValueError(f"viewer: frame {frame.frame_id}: its picture cannot be encoded")
    return {
        "id": int(frame.frame_id),
        "K": _finite(np.asarray(frame.K, dtype=np.float64), f"frame {frame.frame_id}.K").tolist(),
        "pose": _finite(np.asarray(frame.pose, dtype=np.float64),
                        f"frame {frame.frame_id}.pose").tolist(),
        "width": int(frame.image_size[0]),
        "height": int(frame.image_size[1]),
        "image": "data:image/jpeg;base64," + base64.b64encode(jpeg.tobytes()).decode("ascii"),
    }


def _mesh_entries(result: DetectionResult, meshes: Mapping[int, Any] | None
                  ) -> list[dict[str, Any]]:
    """Meshes with their vertices quantised to 16 bits over the mesh's bounds (steps under
    0.1 mm for objects up to 6 m) and 16-bit faces when they index fewer than 65536 vertices:
    a quarter of float32 and int32 arrays, for pages that stay light."""
    out = []
    for i, mesh in sorted((meshes or {}).items()):
        if not 0 <= int(i) < len(result.detections):
            raise ValueError(f"viewer: meshes: detection index {i} is out of range (the result "
                             f"has {len(result.detections)} detections)")
        vertices = np.asarray(getattr(mesh, "vertices", None), dtype=np.float64).reshape(-1, 3)
        faces = np.asarray(getattr(mesh, "faces", None), dtype=np.int64).reshape(-1, 3)
        if not len(vertices) or not len(faces):
            continue
        if faces.min() < 0 or faces.max() >= len(vertices):
            raise ValueError(f"viewer: meshes[{i}]: a face indexes a vertex it does not have")
        _finite(vertices, f"meshes[{i}] vertices")
        origin = vertices.min(axis=0)  # (3,) world frame, metres
        step = np.maximum(vertices.max(axis=0) - origin, 1e-9) / 65535.0  # (3,) metres
        levels = np.round((vertices - origin) / step).astype(np.uint16)  # (V, 3)
        index = "<u2" if len(vertices) < 65536 else "<u4"
        out.append({"detection": int(i), "origin": origin.tolist(), "step": step.tolist(),
                    "vertices": _b64(levels, "<u2"), "faces": _b64(faces, index),
                    "index_bytes": 2 if index == "<u2" else 4})
    return out


def result_payload(
    result: DetectionResult,
    classes: Sequence[str] | None = None,
    *,
    title: str = "",
    threshold: float = DEFAULT_THRESHOLD,
    meshes: Mapping[int, Any] | None = None,
    frame_width: int = FRAME_WIDTH,
) -> dict[str, Any]:
    """The page's document for a result (see the module docstring).

    classes: the model's class names (default: the nine of FORMAT.md); every detection's
    class id must index it. meshes: detection index -> mesh with ``vertices`` and ``faces``
    (world frame; default ``result.meshes``). frame_width: widest embedded picture.
    """
    doc = page_constants(classes, threshold)
    names = doc["classes"]
    if frame_width < 8:
        raise ValueError(f"viewer frame_width must be >= 8 pixels, got {frame_width}")
    detections = []
    for k, det in enumerate(result.detections):
        if not 0 <= det.class_id < len(names):
            raise ValueError(f"viewer: detection {k} has class id {det.class_id}, outside the "
                             f"{len(names)} classes")
        entry = det.to_dict()
        _finite(np.asarray([entry["score"], *entry["center"], *entry["size"], entry["yaw"]],
                           dtype=np.float64), f"detection {k}")
        detections.append({**entry, "label": names[det.class_id], "class_id": int(det.class_id)})
    points = np.asarray(result.points, dtype=np.float32).reshape(-1, 3)
    scores = np.asarray(result.surface_scores, dtype=np.float32).reshape(-1)
    if len(points) != len(scores):
        raise ValueError(f"viewer: the result has {len(points)} points but {len(scores)} "
                         "surface scores")
    doc.update(mode="result", title=str(title), model=dict(result.model))
    doc["result"] = {
        "detections": detections,
        "points": _b64(_finite(points, "points"), "<f4"),
        "surface_scores": _b64(np.nan_to_num(scores, nan=0.0), "<f4"),
        "frames": [_frame_entry(f, frame_width) for f in result.frames],
        "meshes": _mesh_entries(result, result.meshes if meshes is None else meshes),
        "used_2d_boxes": bool(result.used_2d_boxes),
        "box_source": str(result.box_source),
        "warnings": list(result.skipped),
    }
    return doc


def render_page(doc: Mapping[str, Any], template: str | Path | None = None) -> str:
    """The page with ``doc`` embedded: strict JSON (no NaN), with ``<``, ``>`` and ``&``
    escaped so that no string can end the script element it sits in."""
    try:
        text = json.dumps(doc, allow_nan=False, separators=(",", ":"))
    except ValueError as exc:
        raise ValueError(f"viewer: the page's data holds a non-finite number ({exc})") from None
    text = text.replace("<", "\\u003c").replace(">", "\\u003e").replace("&", "\\u0026")
    return _template(template).replace(DATA_SLOT, text, 1)


def viewer_html(result: DetectionResult, classes: Sequence[str] | None = None, *,
                template: str | Path | None = None, **options: Any) -> str:
    """The viewer page of a result (options as :func:`result_payload`)."""
    return render_page(result_payload(result, classes, **options), template)


def save_viewer(result: DetectionResult, path: str | Path,
                classes: Sequence[str] | None = None, *, template: str | Path | None = None,
                **options: Any) -> Path:
    """Write :func:`viewer_html` to ``path`` (its folder made when missing); returns the path.

    Raises ViewerNotBuilt (a ValueError) when the page template is not built.
    """
    html = viewer_html(result, classes, template=template, **options)
    out = _parent_made(path)
    out.write_text(html, encoding="utf-8")
    return out


def upload_page(classes: Sequence[str] | None = None, threshold: float = DEFAULT_THRESHOLD,
                template: str | Path | None = None) -> str:
    """The service's page: the same viewer with the upload form instead of a result."""
    return render_page({**page_constants(classes, threshold), "mode": "upload"}, template)
