"""Write a :class:`~sdk.detector.DetectionResult` to files: JSON, PLY, GLB and PNG.

    from sdk import Detector
    from sdk.io import save_outputs
    result = Detector().detect("scans/scene0000_00")
    save_outputs(result, "out/scene0000_00")   # detections.json points.ply scene.glb ...

- ``result_json`` / ``save_json``: ``DetectionResult.to_dict()`` as strict JSON.
- ``save_points_ply``: the scattered points coloured by their surface score (viridis:
  dark purple = 0, yellow = 1).
- ``boxes_mesh`` / ``save_boxes_ply``: the box wireframes as one triangle mesh of thin square
  beams (one per edge), faces coloured by class. Beams rather than line primitives: glTF
  viewers draw ``LINES`` one pixel wide (and trimesh writes paths without colour), PLY has
  no line primitive trimesh writes, while a mesh shows in every viewer.
- ``detection_scene`` / ``save_scene_glb`` / ``scene_glb_bytes``: a trimesh.Scene (and its
  GLB) with the points (a ``POINTS`` primitive), one beam mesh per detection with a PBR
  material of its class colour, and optional meshes per detection (reconstructions).
- ``save_frame_overlays``: the keyframes with the projected boxes, one PNG each.

All coordinates are the world frame of the scene (z up, metres), as in the JSON. glTF is y-up,
so the GLB's nodes carry :data:`Z_UP_TO_Y_UP` as their transform (viewers show the floor
down) while the vertices stay in world coordinates. Torch-free.
"""

from __future__ import annotations

import json
import struct
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import trimesh

from runtime.boxes import box_corners
from sdk.detector import DetectionResult
from sdk.overlay import detection_sheet, frame_overlay, pick_frames
from sdk.visualize import class_color, save_png

__all__ = [
    "BOX_LINE_WIDTH",
    "OUTPUT_FILES",
    "Z_UP_TO_Y_UP",
    "boxes_mesh",
    "detection_scene",
    "result_json",
    "save_boxes_ply",
    "save_frame_overlays",
    "save_json",
    "save_outputs",
    "save_points_ply",
    "save_scene_glb",
    "scene_glb_bytes",
    "score_colors",
]

BOX_LINE_WIDTH = 0.02
"""Side of the square beams that draw box edges, metres."""

OUTPUT_FILES = {"json": "detections.json", "points": "points.ply", "glb": "scene.glb",
                "overview": "overview.png", "frames": "frames"}
"""What :func:`save_outputs` writes in its folder (``frames`` is a folder of <id>.png)."""

Z_UP_TO_Y_UP = np.array([[1.0, 0.0, 0.0, 0.0], [0.0, 0.0, 1.0, 0.0], [0.0, -1.0, 0.0, 0.0],
                         [0.0, 0.0, 0.0, 1.0]])
"""(4, 4) rotation taking the world's z-up frame to glTF's y-up one (x stays, z becomes y)."""


# --------------------------------------------------------------------------------------------
# JSON


def result_json(result: DetectionResult, include_points: bool = False,
                where: str | Path = "result") -> str:
    """``result.to_dict(include_points)`` as strict JSON text (no NaN), newline-terminated:
    what :func:`save_json` writes. Indented for reading when the points are left out, compact
    when they are included. ``where`` names the result in the error of a non-finite number."""
    data = result.to_dict(include_points=include_points)
    try:
        text = json.dumps(data, indent=None if include_points else 2, allow_nan=False)
    except ValueError as exc:
        raise ValueError(f"{where}: the result holds a non-finite number ({exc})") from None
    return text + "\n"


def save_json(result: DetectionResult, path: str | Path, include_points: bool = False) -> Path:
    """Write :func:`result_json` to ``path``; returns the path."""
    text = result_json(result, include_points, where=path)
    out = _parent_made(path)
    out.write_text(text, encoding="utf-8")
    return out


# --------------------------------------------------------------------------------------------
# Points


def score_colors(scores: np.ndarray) -> np.ndarray:
    """Viridis colours of surface scores: (P,) in [0, 1] -> (P, 4) uint8 sRGB + alpha 255."""
    s = np.clip(np.nan_to_num(np.asarray(scores, dtype=np.float64).reshape(-1)), 0.0, 1.0)
    levels = np.round(s * 255.0).astype(np.uint8).reshape(-1, 1)  # (P, 1)
    rgba = np.full((len(s), 4), 255, dtype=np.uint8)
    if len(s):
        bgr = cv2.applyColorMap(levels, cv2.COLORMAP_VIRIDIS).reshape(-1, 3)  # (P, 3) BGR
        rgba[:, :3] = bgr[:, ::-1]
    return rgba


def save_points_ply(result: DetectionResult, path: str | Path) -> Path:
    """Write the scattered points (world frame, metres) as a binary PLY with per-vertex RGBA
    from :func:`score_colors` of their surface scores; returns the path."""
    points = _points(result)
    out = _parent_made(path)
    if len(points) == 0:  # trimesh cannot export an empty cloud
        out.write_bytes(_empty_ply(("red", "green", "blue", "alpha"), faces=False))
        return out
    cloud = trimesh.PointCloud(points, colors=score_colors(result.surface_scores))
    cloud.export(out, file_type="ply")
    return out


# --------------------------------------------------------------------------------------------
# Boxes


def _unit_box_faces() -> np.ndarray:
    """(12, 3) int64 triangles over :func:`box_corners`' corner order, wound outward."""
    unit = box_corners(np.array([[0, 0, 0, 2, 2, 2, 0]], dtype=np.float64))[0]  # (8, 3) ±1
    faces = []
    for axis in range(3):
        u, v = (a for a in range(3) if a != axis)
        for sign in (-1.0, 1.0):
            idx = np.flatnonzero(unit[:, axis] == sign)  # (4,) corners of this side
            ring = idx[np.argsort(np.arctan2(unit[idx, v], unit[idx, u]))]
            for tri in ((ring[0], ring[1], ring[2]), (ring[0], ring[2], ring[3])):
                a, b, c = unit[list(tri)]
                outward = np.cross(b - a, c - a)[axis] * sign > 0
                faces.append(tri if outward else tri[::-1])
    return np.array(faces, dtype=np.int64)


_BOX_FACES = _unit_box_faces()
# Beams per box edge in the box's own frame: (12, 3) centre offsets in half sizes, and (12, 3)
# which axis the beam runs along (1) or not (0).
_EDGE_AXES = np.repeat(np.eye(3), 4, axis=0)  # (12, 3)
_EDGE_OFFSETS = np.array([[0, sy, sz] for sy in (-1, 1) for sz in (-1, 1)]
                         + [[sx, 0, sz] for sx in (-1, 1) for sz in (-1, 1)]
                         + [[sx, sy, 0] for sx in (-1, 1) for sy in (-1, 1)], dtype=np.float64)


def _beams(boxes: np.ndarray, width: float) -> tuple[np.ndarray, np.ndarray]:
    """Square beams along the 12 edges of each box, each ``width`` thick and ``width`` longer
    than its edge so that corners close.

    boxes: (N, 7) world frame. Returns vertices (N, 96, 3) float64 world frame (12 beams x 8
    corners per box) and faces (144, 3) int64 indexing one box's 96 vertices.
    """
    if width <= 0 or not np.isfinite(width):
        raise ValueError(f"box line width must be positive, got {width}")
    boxes = np.asarray(boxes, dtype=np.float64).reshape(-1, 7)
    n = len(boxes)
    half = boxes[:, None, 3:6] / 2.0  # (N, 1, 3)
    local = _EDGE_OFFSETS[None] * half  # (N, 12, 3) beam centres in the box frame
    c, s = np.cos(boxes[:, 6]), np.sin(boxes[:, 6])  # (N,)
    world = np.stack([c[:, None] * local[..., 0] - s[:, None] * local[..., 1],
                      s[:, None] * local[..., 0] + c[:, None] * local[..., 1],
                      local[..., 2]], axis=-1) + boxes[:, None, :3]  # (N, 12, 3)
    sizes = _EDGE_AXES[None] * boxes[:, None, 3:6] + width  # (N, 12, 3)
    yaw = np.broadcast_to(boxes[:, None, 6:7], (n, 12, 1))
    beams = np.concatenate([world, sizes, yaw], axis=-1).reshape(-1, 7)  # (12N, 7)
    verts = box_corners(beams).reshape(n, 96, 3) if n else np.zeros((0, 96, 3))
    faces = (_BOX_FACES[None] + 8 * np.arange(12)[:, None, None]).reshape(-1, 3)  # (144, 3)
    return verts, faces


def boxes_mesh(result: DetectionResult, line_width: float = BOX_LINE_WIDTH) -> trimesh.Trimesh:
    """The wireframes of all detections as one triangle mesh (world frame, metres).

    Each edge is a square beam ``line_width`` metres thick; faces carry the class colour of
    their detection (:func:`sdk.visualize.class_color`, sRGB). Detection ``i`` owns vertices
    ``96 i .. 96 i + 95`` and faces ``144 i .. 144 i + 143``.
    """
    verts, faces = _beams(result.boxes, line_width)
    n = len(verts)
    all_faces = (faces[None] + 96 * np.arange(n)[:, None, None]).reshape(-1, 3)  # (144N, 3)
    colors = np.repeat(_rgba(result.labels), len(faces), axis=0)  # (144N, 4)
    return trimesh.Trimesh(vertices=verts.reshape(-1, 3), faces=all_faces,
                           face_colors=colors if n else None, process=False)


def save_boxes_ply(result: DetectionResult, path: str | Path,
                   line_width: float = BOX_LINE_WIDTH) -> Path:
    """Write :func:`boxes_mesh` as a binary PLY with per-face RGBA; returns the path."""
    out = _parent_made(path)
    if not result.detections:  # trimesh writes an empty mesh without its end_header
        out.write_bytes(_empty_ply((), faces=True))
        return out
    boxes_mesh(result, line_width).export(out, file_type="ply")
    return out


# --------------------------------------------------------------------------------------------
# Scene (GLB)


def detection_scene(
    result: DetectionResult,
    include_points: bool = True,
    meshes: Mapping[int, Any] | None = None,
    line_width: float = BOX_LINE_WIDTH,
    y_up: bool = True,
) -> trimesh.Scene:
    """A trimesh.Scene of a result, geometry in the world frame (z up, metres), named and
    ordered:

    ``points``: a PointCloud coloured by surface score (when ``include_points`` and there are
    points); ``box_<i>_<label>``: detection i's beam wireframe with a PBR material of its class
    colour; ``mesh_<i>_<label>``: ``meshes[i]`` (a trimesh.Trimesh in the world frame, e.g. a
    reconstruction; ``meshes`` defaults to ``result.meshes``) for each detection index i given,
    in its own colours when it has any,
    else in its class colour. Each box and mesh carries ``{"label", "score", "box"}`` in its
    metadata (GLB: the mesh's ``extras``). y_up: every node's transform is
    :data:`Z_UP_TO_Y_UP` (for glTF viewers); False: identity.
    """
    scene = trimesh.Scene()
    node = Z_UP_TO_Y_UP if y_up else np.eye(4)
    points = _points(result)
    if include_points and len(points):
        cloud = trimesh.PointCloud(points, colors=_linear(score_colors(result.surface_scores)))
        scene.add_geometry(cloud, geom_name="points", node_name="points", transform=node)
    verts, faces = _beams(result.boxes, line_width)
    for i, det in enumerate(result.detections):
        beam = trimesh.Trimesh(vertices=verts[i], faces=faces, process=False)
        beam.visual = trimesh.visual.TextureVisuals(material=_material(det.class_id))
        beam.metadata.update(_meta(result, i))
        name = f"box_{i:03d}_{det.label}"
        scene.add_geometry(beam, geom_name=name, node_name=name, transform=node)
    if meshes is None:
        meshes = result.meshes
    for i, mesh in sorted((meshes or {}).items()):
        if not 0 <= int(i) < len(result.detections):
            raise ValueError(f"meshes: detection index {i} is out of range (the result has "
                             f"{len(result.detections)} detections)")
        if not isinstance(mesh, trimesh.Trimesh):
            raise ValueError(f"meshes[{i}]: expected a trimesh.Trimesh, got "
                             f"{type(mesh).__name__}")
        det = result.detections[int(i)]
        mesh = mesh.copy()
        if mesh.visual is None or not mesh.visual.defined:
            mesh.visual = trimesh.visual.TextureVisuals(material=_material(det.class_id))
        mesh.metadata.update(_meta(result, int(i)))
        name = f"mesh_{int(i):03d}_{det.label}"
        scene.add_geometry(mesh, geom_name=name, node_name=name, transform=node)
    return scene


def scene_glb_bytes(
    result: DetectionResult,
    include_points: bool = True,
    meshes: Mapping[int, Any] | None = None,
    line_width: float = BOX_LINE_WIDTH,
) -> bytes:
    """:func:`detection_scene` as GLB (binary glTF 2.0) bytes, in memory (for HTTP replies).

    A result with nothing to show still gives a valid GLB (an empty scene).
    """
    return _glb(detection_scene(result, include_points, meshes, line_width))


def save_scene_glb(
    result: DetectionResult,
    path: str | Path,
    include_points: bool = True,
    meshes: Mapping[int, Any] | None = None,
    line_width: float = BOX_LINE_WIDTH,
) -> trimesh.Scene:
    """Write :func:`scene_glb_bytes` to ``path``; returns the scene written."""
    scene = detection_scene(result, include_points, meshes, line_width)
    _parent_made(path).write_bytes(_glb(scene))
    return scene


def _glb(scene: trimesh.Scene) -> bytes:
    if not scene.geometry:  # trimesh refuses to export an empty scene
        return _empty_glb()
    return bytes(scene.export(file_type="glb"))


# --------------------------------------------------------------------------------------------
# PNG


def save_frame_overlays(result: DetectionResult, out_dir: str | Path,
                        max_frames: int | None = None) -> list[Path]:
    """Write ``<frame_id>.png`` in ``out_dir`` for the result's keyframes (up to
    ``max_frames`` of them, evenly spread) with the predicted boxes projected on them
    (:func:`sdk.overlay.frame_overlay`); returns the paths written, in frame order."""
    out = Path(out_dir)
    frames = result.frames
    return [save_png(out / f"{frames[i].frame_id}.png", frame_overlay(result, frames[i]))
            for i in pick_frames(len(frames), max_frames)]


def save_outputs(
    result: DetectionResult,
    out_dir: str | Path,
    *,
    gt_boxes: np.ndarray | None = None,
    gt_labels: np.ndarray | None = None,
    max_frames: int | None = None,
    meshes: Mapping[int, Any] | None = None,
) -> dict[str, Path]:
    """Write everything of :data:`OUTPUT_FILES` in ``out_dir`` (created when missing):
    detections.json, points.ply, scene.glb, overview.png (:func:`sdk.overlay.detection_sheet`,
    with the ground truth when given) and frames/<id>.png. Returns the paths by key."""
    out = Path(out_dir)
    if out.exists() and not out.is_dir():
        raise ValueError(f"{out}: exists and is not a directory")
    out.mkdir(parents=True, exist_ok=True)
    paths = {
        "json": save_json(result, out / OUTPUT_FILES["json"]),
        "points": save_points_ply(result, out / OUTPUT_FILES["points"]),
    }
    save_scene_glb(result, out / OUTPUT_FILES["glb"], meshes=meshes)
    paths["glb"] = out / OUTPUT_FILES["glb"]
    if result.frames:
        sheet = detection_sheet(result, gt_boxes, gt_labels)
        paths["overview"] = save_png(out / OUTPUT_FILES["overview"], sheet)
    frames_dir = out / OUTPUT_FILES["frames"]
    save_frame_overlays(result, frames_dir, max_frames)
    paths["frames"] = frames_dir
    return paths


# --------------------------------------------------------------------------------------------
# Helpers


def _parent_made(path: str | Path) -> Path:
    out = Path(path)
    if out.is_dir():
        raise ValueError(f"{out}: is a directory, expected a file path")
    out.parent.mkdir(parents=True, exist_ok=True)
    return out


def _points(result: DetectionResult) -> np.ndarray:
    """(P, 3) float32 points of a result, checked against its (P,) surface scores."""
    points = np.asarray(result.points, dtype=np.float32).reshape(-1, 3)
    if len(points) != len(np.asarray(result.surface_scores).reshape(-1)):
        raise ValueError(f"result has {len(points)} points but "
                         f"{np.asarray(result.surface_scores).size} surface scores")
    return points


def _rgba(labels: np.ndarray) -> np.ndarray:
    """(N, 4) uint8 sRGB class colours + alpha 255 of (N,) class ids."""
    out = np.full((len(labels), 4), 255, dtype=np.uint8)
    for k, lab in enumerate(labels):
        out[k, :3] = class_color(int(lab))
    return out


def _linear(rgba: np.ndarray) -> np.ndarray:
    """sRGB uint8 colours to the linear uint8 values glTF's colour fields hold."""
    c = rgba[..., :3].astype(np.float64) / 255.0
    lin = np.where(c <= 0.04045, c / 12.92, ((c + 0.055) / 1.055) ** 2.4)
    out = rgba.copy()
    out[..., :3] = np.round(lin * 255.0).astype(np.uint8)
    return out


def _material(class_id: int) -> Any:
    """A matte, double-sided PBR material of a class colour (linear, as glTF wants it)."""
    color = _linear(_rgba(np.array([class_id]))[0])
    return trimesh.visual.material.PBRMaterial(
        name=f"class_{class_id}", baseColorFactor=color, metallicFactor=0.0,
        roughnessFactor=0.9, doubleSided=True)


def _meta(result: DetectionResult, i: int) -> dict[str, Any]:
    det = result.detections[i]
    return {"label": det.label, "score": round(det.score, 5),
            "box": [round(float(v), 5) for v in det.box]}


def _empty_ply(color_props: tuple[str, ...], faces: bool) -> bytes:
    """A valid binary PLY header with no elements."""
    lines = ["ply", "format binary_little_endian 1.0", "element vertex 0",
             "property float x", "property float y", "property float z",
             *(f"property uchar {p}" for p in color_props)]
    if faces:
        lines += ["element face 0", "property list uchar int vertex_indices"]
    return ("\n".join([*lines, "end_header"]) + "\n").encode("ascii")


def _empty_glb() -> bytes:
    """A valid GLB holding one empty scene."""
    doc = json.dumps({"asset": {"version": "2.0", "generator": "scatterdet"},
                      "scene": 0, "scenes": [{"nodes": []}]}).encode("utf-8")
    doc += b" " * (-len(doc) % 4)  # the JSON chunk is padded with spaces to 4 bytes
    total = 12 + 8 + len(doc)
    return (struct.pack("<4sII", b"glTF", 2, total) + struct.pack("<I4s", len(doc), b"JSON")
            + doc)
