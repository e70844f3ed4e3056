"""The reconstruction metrics (runtime.metrics, FORMAT.md) on hand-built meshes, and the
paper's Table-4 evaluation (sdk.recon_eval) on a hand-built scene."""

from __future__ import annotations

import numpy as np
import pytest
import trimesh

from runtime.meshing import sample_mesh_points
from runtime.metrics import chamfer_distance, f_score
from runtime.scene import CLASSES, Object3D, Scene
from sdk.detector import Detection, DetectionResult
from sdk.recon_eval import evaluate_reconstruction


def test_identical_meshes_give_chamfer_0_and_f_score_100():
    mesh = trimesh.creation.box(extents=(0.6, 0.4, 0.9))
    pts = sample_mesh_points(mesh, 2048, seed=1)
    assert chamfer_distance(pts, pts) == 0.0
    assert f_score(pts, pts, 0.004) == 100.0


def test_a_known_offset_gives_its_known_distance():
    # the cube's corners, and the same corners 0.1 m higher: each corner's nearest neighbour
    # is its own copy (the next corner is 0.9 m away), so both ways the squared distance is
    # 0.01 and CD = 2 * 0.1^2
    cube = trimesh.creation.box(extents=(1.0, 1.0, 1.0))
    gt = np.asarray(cube.vertices)
    moved = cube.copy()
    moved.apply_translation([0.0, 0.0, 0.1])
    pred = np.asarray(moved.vertices)
    np.testing.assert_allclose(chamfer_distance(pred, gt), 2 * 0.1**2, rtol=1e-12)
    assert f_score(pred, gt, 0.0101) == 100.0  # 0.01 < d: every point within
    assert f_score(pred, gt, 0.0099) == 0.0  # 0.01 > d: none


def test_far_offset_is_bounded_by_its_distance():
    mesh = trimesh.creation.box(extents=(0.2, 0.2, 0.2))
    gt = sample_mesh_points(mesh, 2048, seed=0)
    pred = gt + np.array([0.0, 0.0, 1.0])
    cd = chamfer_distance(pred, gt)
    assert 2 * 0.8**2 <= cd <= 2 * 1.0**2
    assert f_score(pred, gt, 0.004) == 0.0


def _result(boxes: np.ndarray, labels: list[int], meshes: dict) -> DetectionResult:
    dets = tuple(Detection(label=CLASSES[c], class_id=c, score=0.9,
                           center=tuple(b[:3]), size=tuple(b[3:6]), yaw=float(b[6]),
                           corners=np.zeros((8, 3))) for b, c in zip(boxes, labels))
    return DetectionResult(detections=dets, points=np.zeros((0, 3), np.float32),
                           surface_scores=np.zeros(0, np.float32), keyframes=(), frames=(),
                           skipped=(), timings={}, model={}, used_2d_boxes=False,
                           meshes=meshes)


@pytest.fixture
def chair_scene(tmp_path):
    box = trimesh.creation.box(extents=(0.5, 0.5, 0.9))
    box.apply_translation([1.0, 2.0, 0.45])
    path = tmp_path / "1.ply"
    box.export(path)
    table = trimesh.creation.box(extents=(1.2, 0.8, 0.7))
    table.apply_translation([3.0, 0.0, 0.35])
    table.export(tmp_path / "2.ply")
    objects = (Object3D(id=1, label="chair", center=(1.0, 2.0, 0.45), size=(0.5, 0.5, 0.9),
                        yaw=0.0),
               Object3D(id=2, label="table", center=(3.0, 0.0, 0.35), size=(1.2, 0.8, 0.7),
                        yaw=0.0))
    scene = Scene(scene_id="hand", frames=(), objects=objects,
                  mesh_paths={1: path, 2: tmp_path / "2.ply"})
    return scene, box, table


def test_evaluation_of_the_exact_mesh_scores_0_and_100(chair_scene):
    scene, chair, _ = chair_scene
    boxes = np.array([[1.0, 2.0, 0.45, 0.5, 0.5, 0.9, 0.0]])
    report = evaluate_reconstruction([_result(boxes, [0], {0: chair.copy()})], [scene],
                                     CLASSES)
    r = report.per_class["chair"]
    assert (r.matched, r.empty) == (1, 0)
    assert r.cd < 1e-12 and r.f_score == 100.0  # 0 up to the PLY file's float32 vertices
    assert report.per_class["table"].matched == 0 and report.per_class["table"].cd is None
    assert "| chair | 0.0000 | 100.00 | 1 (0) | 0.0000 | 100.00 | 0.0100 | 74.33 |" in \
        report.to_markdown()


def test_evaluation_keeps_only_detections_over_iou_025_and_counts_empty_meshes(chair_scene):
    scene, chair, table = chair_scene
    boxes = np.array([[1.0, 2.0, 0.45, 0.5, 0.5, 0.9, 0.0],  # the chair: mesh offset 5 cm
                      [3.0, 0.0, 0.35, 1.2, 0.8, 0.7, 0.0],  # the table: no surface decoded
                      [8.0, 8.0, 0.5, 1.0, 1.0, 1.0, 0.0]])  # nothing there: not scored
    moved = chair.copy()
    moved.apply_translation([0.0, 0.0, 0.05])
    far = trimesh.creation.box(extents=(1.0, 1.0, 1.0))
    report = evaluate_reconstruction([_result(boxes, [0, 1, 2], {0: moved, 2: far})], [scene],
                                     CLASSES)
    c, t = report.per_class["chair"], report.per_class["table"]
    assert c.matched == 1 and 0.0 < c.cd <= 2 * 0.05**2 + 1e-12 and c.f_score == 100.0
    assert (t.matched, t.empty, t.cd, t.f_score) == (1, 1, None, 0.0)
    assert report.overall.matched == 2 and report.overall.f_score == 50.0
    assert report.gt_box["chair"].cd == pytest.approx(c.cd)  # the detected box was exact


def test_evaluation_needs_meshes(chair_scene):
    scene, _, _ = chair_scene
    res = _result(np.zeros((0, 7)), [], None)
    with pytest.raises(ValueError, match="meshes=True"):
        evaluate_reconstruction([res], [scene], CLASSES)
