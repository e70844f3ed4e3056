"""sdk.io and sdk.overlay: a DetectionResult written as JSON, PLY, GLB and PNG, and read back.

The fixture bundle is a tiny random model exported once per session (torch builds it; what is
tested is torch-free), run on a tiny generated scene.
"""

from __future__ import annotations

import dataclasses
import json

import cv2
import numpy as np
import pytest
import trimesh

from runtime.boxes import box_corners
from sdk.detector import Detection, DetectionResult, Detector, load_scene
from sdk.io import (
    BOX_LINE_WIDTH,
    Z_UP_TO_Y_UP,
    boxes_mesh,
    detection_scene,
    save_boxes_ply,
    save_frame_overlays,
    save_json,
    save_outputs,
    save_points_ply,
    save_scene_glb,
    scene_glb_bytes,
    score_colors,
)
from sdk.overlay import detection_sheet, frame_overlay
from sdk.visualize import class_color, save_png

SCENE_SIZE = (160, 120)  # (width, height) of the generated frames


@pytest.fixture(scope="module")
def scene_dir(tiny_scene_dir):
    return tiny_scene_dir


@pytest.fixture(scope="module")
def result(tiny_bundle, scene_dir) -> DetectionResult:
    res = Detector(tiny_bundle).detect(scene_dir, score_threshold=0.0)
    assert res.detections and len(res.points), "the fixture must detect something"
    return res


def _empty(result: DetectionResult) -> DetectionResult:
    return dataclasses.replace(result, detections=(), points=np.zeros((0, 3), np.float32),
                               surface_scores=np.zeros(0, np.float32))


def _in_front_of(result: DetectionResult, label: int = 0) -> DetectionResult:
    """The result with one detection: a 0.6 m cube 2 m in front of its first keyframe."""
    f = result.frames[0]
    center = f.pose[:3, :3] @ np.array([0.0, 0.0, 2.0]) + f.pose[:3, 3]
    box = np.array([*center, 0.6, 0.6, 0.6, 0.3])
    det = Detection(label="chair", class_id=label, score=0.9,
                    center=(float(center[0]), float(center[1]), float(center[2])),
                    size=(0.6, 0.6, 0.6), yaw=0.3, corners=box_corners(box[None])[0])
    return dataclasses.replace(result, detections=(det,))


# ---------------------------------------------------------------------------------- JSON


def test_save_json_round_trips_to_dict(result, tmp_path):
    path = save_json(result, tmp_path / "a" / "detections.json")
    assert json.loads(path.read_text()) == result.to_dict()
    assert "points" not in json.loads(path.read_text())


def test_save_json_with_points_holds_every_point(result, tmp_path):
    data = json.loads(save_json(result, tmp_path / "d.json", include_points=True).read_text())
    assert data == result.to_dict(include_points=True)
    np.testing.assert_allclose(np.array(data["points"]), result.points, atol=1e-4)
    assert len(data["surface_scores"]) == len(result.points)


def test_save_json_refuses_non_finite_numbers(result, tmp_path):
    bad = dataclasses.replace(result, timings={"total": float("nan")})
    with pytest.raises(ValueError, match="non-finite"):
        save_json(bad, tmp_path / "bad.json")


# ---------------------------------------------------------------------------------- PLY


def test_score_colors_follow_viridis_from_purple_to_yellow():
    colors = score_colors(np.array([0.0, 1.0, -3.0, 7.0], np.float32))
    assert colors.dtype == np.uint8 and colors.shape == (4, 4)
    np.testing.assert_array_equal(colors[0], [68, 1, 84, 255])  # viridis(0)
    np.testing.assert_array_equal(colors[1], [253, 231, 37, 255])  # viridis(1)
    np.testing.assert_array_equal(colors[2], colors[0])  # clipped to [0, 1]
    np.testing.assert_array_equal(colors[3], colors[1])
    assert score_colors(np.zeros(0)).shape == (0, 4)


def test_points_ply_loads_back_with_score_colours(result, tmp_path):
    path = save_points_ply(result, tmp_path / "points.ply")
    cloud = trimesh.load(path)
    assert isinstance(cloud, trimesh.PointCloud)
    assert len(cloud.vertices) == len(result.points)
    np.testing.assert_allclose(cloud.vertices, result.points, atol=1e-6)
    np.testing.assert_array_equal(cloud.colors, score_colors(result.surface_scores))


def test_boxes_mesh_is_closed_beams_inside_each_box(result):
    mesh = boxes_mesh(result)
    n = len(result.detections)
    assert mesh.vertices.shape == (96 * n, 3) and mesh.faces.shape == (144 * n, 3)
    assert mesh.is_winding_consistent and mesh.volume > 0  # outward-wound closed beams
    half_w = BOX_LINE_WIDTH / 2
    for i, det in enumerate(result.detections):
        v = mesh.vertices[96 * i:96 * (i + 1)] - np.array(det.center)  # box frame: un-yaw
        c, s = np.cos(-det.yaw), np.sin(-det.yaw)
        local = np.stack([c * v[:, 0] - s * v[:, 1], s * v[:, 0] + c * v[:, 1], v[:, 2]], 1)
        np.testing.assert_allclose(np.abs(local).max(0), np.array(det.size) / 2 + half_w,
                                   atol=1e-9)
        faces = mesh.visual.face_colors[144 * i:144 * (i + 1)]
        np.testing.assert_array_equal(faces[:, :3], np.tile(class_color(det.class_id), (144, 1)))


def test_boxes_ply_loads_back_with_class_colours(result, tmp_path):
    path = save_boxes_ply(result, tmp_path / "boxes.ply")
    mesh = trimesh.load(path, process=False)
    assert isinstance(mesh, trimesh.Trimesh)
    assert len(mesh.vertices) == 96 * len(result.detections)
    np.testing.assert_array_equal(mesh.visual.face_colors, boxes_mesh(result).visual.face_colors)


def test_boxes_mesh_refuses_non_positive_width(result):
    with pytest.raises(ValueError, match="width"):
        boxes_mesh(result, line_width=0.0)


# ---------------------------------------------------------------------------------- GLB


def _linear_class_color(class_id: int) -> np.ndarray:
    """(3,) the class colour as linear values in [0, 1] (glTF's colour space)."""
    srgb = np.array(class_color(class_id)) / 255.0
    return np.where(srgb <= 0.04045, srgb / 12.92, ((srgb + 0.055) / 1.055) ** 2.4)


def _load_glb(data: bytes) -> trimesh.Scene:
    return trimesh.load(trimesh.util.wrap_as_stream(data), file_type="glb")


def test_scene_glb_holds_the_points_and_one_mesh_per_box(result, tmp_path):
    path = tmp_path / "scene.glb"
    save_scene_glb(result, path)
    back = trimesh.load(path)
    n = len(result.detections)
    assert isinstance(back, trimesh.Scene) and len(back.geometry) == 1 + n
    points = back.geometry["points"]
    assert isinstance(points, trimesh.PointCloud) and len(points.vertices) == len(result.points)
    np.testing.assert_allclose(points.vertices, result.points, atol=1e-6)  # world frame
    beams = boxes_mesh(result)
    for i, det in enumerate(result.detections):
        name = f"box_{i:03d}_{det.label}"
        geom = back.geometry[name]
        np.testing.assert_allclose(geom.vertices, beams.vertices[96 * i:96 * (i + 1)], atol=1e-5)
        assert geom.metadata["label"] == det.label
        np.testing.assert_allclose(geom.metadata["box"], det.box, atol=1e-4)
        np.testing.assert_allclose(geom.visual.material.baseColorFactor[:3] / 255.0,
                                   _linear_class_color(det.class_id), atol=1 / 255)
        transform, _ = back.graph[name]
        np.testing.assert_allclose(transform, Z_UP_TO_Y_UP, atol=1e-9)  # shown y-up


def test_scene_glb_bytes_match_the_file_in_memory(result, tmp_path):
    data = scene_glb_bytes(result)
    assert data[:4] == b"glTF"
    save_scene_glb(result, tmp_path / "scene.glb")
    assert len(_load_glb(data).geometry) == len(trimesh.load(tmp_path / "scene.glb").geometry)
    no_points = _load_glb(scene_glb_bytes(result, include_points=False))
    assert "points" not in no_points.geometry
    assert len(no_points.geometry) == len(result.detections)


def test_scene_glb_includes_meshes_per_detection(result):
    sphere = trimesh.creation.icosphere(subdivisions=1, radius=0.2)
    sphere.apply_translation(result.detections[0].center)
    back = _load_glb(scene_glb_bytes(result, meshes={0: sphere}))
    assert len(back.geometry) == 2 + len(result.detections)
    geom = back.geometry[f"mesh_000_{result.detections[0].label}"]
    assert len(geom.faces) == len(sphere.faces)
    np.testing.assert_allclose(geom.bounds, sphere.bounds, atol=1e-5)
    np.testing.assert_allclose(geom.visual.material.baseColorFactor[:3] / 255.0,
                               _linear_class_color(result.detections[0].class_id), atol=1 / 255)
    assert geom.metadata["label"] == result.detections[0].label
    # a mesh with colours of its own keeps them
    sphere.visual.vertex_colors = np.tile([10, 200, 30, 255], (len(sphere.vertices), 1))
    own = _load_glb(scene_glb_bytes(result, meshes={0: sphere}))
    kept = own.geometry[f"mesh_000_{result.detections[0].label}"]
    np.testing.assert_array_equal(kept.visual.vertex_colors[:, :3],
                                  np.tile([10, 200, 30], (len(sphere.vertices), 1)))


def test_scene_refuses_a_mesh_of_an_unknown_detection(result):
    with pytest.raises(ValueError, match="out of range"):
        detection_scene(result, meshes={len(result.detections): trimesh.creation.box()})
    with pytest.raises(ValueError, match="trimesh.Trimesh"):
        detection_scene(result, meshes={0: np.zeros((3, 3))})


def test_empty_result_still_writes_valid_files(result, tmp_path):
    empty = _empty(result)
    back = _load_glb(scene_glb_bytes(empty))
    assert isinstance(back, trimesh.Scene) and len(back.geometry) == 0
    for path in (save_points_ply(empty, tmp_path / "p.ply"),
                 save_boxes_ply(empty, tmp_path / "b.ply")):
        assert path.read_bytes().startswith(b"ply\n")
        assert b"element vertex 0\n" in path.read_bytes()
        assert path.read_bytes().endswith(b"end_header\n")
        assert len(getattr(trimesh.load(path), "vertices", [])) == 0
    assert json.loads(save_json(empty, tmp_path / "e.json").read_text())["detections"] == []


# ---------------------------------------------------------------------------------- PNG


def test_frame_overlays_decode_at_the_image_size(result, tmp_path):
    paths = save_frame_overlays(result, tmp_path / "frames")
    assert [p.name for p in paths] == [f"{f.frame_id}.png" for f in result.frames]
    for p in paths:
        img = cv2.imread(str(p))
        assert img is not None and img.shape == (SCENE_SIZE[1], SCENE_SIZE[0], 3)
    few = save_frame_overlays(result, tmp_path / "few", max_frames=2)
    assert [p.name for p in few] == [f"{result.frames[i].frame_id}.png" for i in (0, -1)]


def test_frame_overlay_draws_a_box_in_view_in_its_class_colour(result):
    one = _in_front_of(result, label=3)
    frame = one.frames[0]
    img = frame_overlay(dataclasses.replace(one, used_2d_boxes=False), frame)
    changed = np.any(img != frame.color(), axis=2)
    assert changed.sum() > 100
    hits = np.all(img == np.array(class_color(3), np.uint8), axis=2)
    assert hits.sum() > 20  # solid line pixels of the sofa colour
    wide = frame_overlay(one, frame, width=320)
    assert wide.shape == (240, 320, 3)


def test_detection_sheet_decodes_and_draws_ground_truth(result, scene_dir, tmp_path):
    gt_boxes, gt_labels = load_scene(scene_dir).gt_boxes()
    assert len(gt_boxes)
    with_gt = detection_sheet(result, gt_boxes, gt_labels)
    without = detection_sheet(result)
    assert with_gt.shape == without.shape and with_gt.dtype == np.uint8
    assert np.any(with_gt != without)
    img = cv2.imread(str(save_png(tmp_path / "overview.png", with_gt)))
    assert img is not None and img.shape == with_gt.shape
    with pytest.raises(ValueError, match="together"):
        detection_sheet(result, gt_boxes, None)


def test_save_outputs_writes_every_file(result, tmp_path):
    paths = save_outputs(result, tmp_path / "out", max_frames=3)
    assert set(paths) == {"json", "points", "glb", "overview", "frames"}
    assert all(p.exists() for p in paths.values())
    assert len(list(paths["frames"].glob("*.png"))) == 3
    (tmp_path / "file").write_text("x")
    with pytest.raises(ValueError, match="not a directory"):
        save_outputs(result, tmp_path / "file")
