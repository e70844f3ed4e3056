"""Detector on a generated scene written in ScanNet's layout, and its refusals of bad caller
frames."""

from __future__ import annotations

import json
import warnings

import cv2
import numpy as np
import pytest

from runtime.bundle import SessionSettings
from runtime.scene import SceneError, SceneWarning
from sdk import Detector


def _pose(yaw: float, x: float = 1.0) -> np.ndarray:
    c, s = np.cos(yaw), np.sin(yaw)
    T = np.eye(4)
    T[:3, :3] = np.stack([[s, -c, 0.0], [0.0, 0.0, -1.0], [c, s, 0.0]], axis=1)
    T[:3, 3] = (x, 1.0, 1.4)
    return T


SCANNET_COLOR = (1296, 968)  # (width, height) of ScanNet SensReader's colour frames
SCANNET_DEPTH = (640, 480)  # and of its depth frames, from a camera of its own intrinsics


def _scannet_scene(root):
    """A generated room written as ScanNet's SensReader exports a scan: 1296x968 JPEG colour,
    640x480 uint16 PNG depth in millimetres, 4x4 ``intrinsic_color.txt`` and
    ``intrinsic_depth.txt`` (each camera its own), a frame whose pose is -inf (as ScanNet has
    them), and boxes2d for the others. The colour is rendered at a quarter of its size and
    enlarged (the network sees 64x48 of it), the depth at half size and enlarged by nearest
    neighbour; the intrinsics are scaled with them.

    Returns the depth frames as written: (4, 480, 640) float32 metres, and their (3, 3) K.
    """
    from synth.generate import generate_scene

    seed, frames = 5, 4
    colour = generate_scene(seed, frames=frames, size=(SCANNET_COLOR[0] // 4,
                                                        SCANNET_COLOR[1] // 4),
                            scene_points=0, shadows=False)
    depth = generate_scene(seed, frames=frames, size=(SCANNET_DEPTH[0] // 2,
                                                       SCANNET_DEPTH[1] // 2),
                           scene_points=0, shadows=False)  # the same room and path
    for sub in ("color", "depth", "pose", "intrinsic", "boxes2d"):
        (root / sub).mkdir(parents=True)
    kc, kd = np.eye(4), np.eye(4)
    kc[:3, :3] = np.diag([4.0, 4.0, 1.0]) @ colour.frames[0].K
    kd[:3, :3] = np.diag([2.0, 2.0, 1.0]) @ depth.frames[0].K
    np.savetxt(root / "intrinsic" / "intrinsic_color.txt", kc)
    np.savetxt(root / "intrinsic" / "intrinsic_depth.txt", kd)
    written = []
    for i, (fc, fd) in enumerate(zip(colour.frames, depth.frames)):
        img = cv2.resize(fc.image, SCANNET_COLOR, interpolation=cv2.INTER_LINEAR)
        cv2.imwrite(str(root / "color" / f"{i}.jpg"), img[:, :, ::-1])
        mm = np.round(fd.depth.repeat(2, axis=0).repeat(2, axis=1) * 1000.0).astype(np.uint16)
        cv2.imwrite(str(root / "depth" / f"{i}.png"), mm)
        written.append(mm / np.float32(1000.0))
        T = -np.full((4, 4), np.inf) if i == 2 else fc.pose
        np.savetxt(root / "pose" / f"{i}.txt", T)
        boxes = [{"label": b.label, "bbox": [4.0 * v for v in b.bbox], "score": 0.9}
                 for b in fc.boxes2d]
        (root / "boxes2d" / f"{i}.json").write_text(json.dumps(boxes))
    poses = np.stack([f.pose for f in colour.frames])
    return np.stack(written).astype(np.float32), kd[:3, :3], poses


def _scattered_from_depth(points, depths, Kc, Kd, poses, grid, tol_px, tol_m):
    """Per point (N, 3) world frame: whether it is the back-projection of one cell of the
    colour camera's feature grid (``grid`` = (columns, rows) over the SCANNET_COLOR image,
    intrinsics Kc), at a depth that the depth frame (F, h, w) metres, intrinsics Kd, measures
    inside that cell. The two cameras share the pose (FORMAT.md): the depth frame is carried
    onto the colour grid by its own K, so such a point projects (with Kc) within ``tol_px``
    colour pixels of a cell's centre, at a camera z between the least and the largest valid
    depth whose pixel centre falls inside the cell seen through Kd (``tol_m`` metres)."""
    cw, ch = SCANNET_COLOR[0] / grid[0], SCANNET_COLOR[1] / grid[1]  # a cell, colour pixels
    h, w = depths.shape[1:]
    ud, vd = np.meshgrid(np.arange(w) + 0.5, np.arange(h) + 0.5)  # depth pixel centres
    # where each depth pixel centre lies in colour pixels (one camera centre and axes)
    uc = (ud - Kd[0, 2]) / Kd[0, 0] * Kc[0, 0] + Kc[0, 2]
    vc = (vd - Kd[1, 2]) / Kd[1, 1] * Kc[1, 1] + Kc[1, 2]
    cell_of = np.floor(uc / cw) + grid[0] * np.floor(vc / ch)
    ok = np.zeros(len(points), dtype=bool)
    for depth, pose in zip(depths, poses):
        cam = (points - pose[:3, 3]) @ pose[:3, :3]  # (N, 3) camera frame
        z = cam[:, 2]
        with np.errstate(divide="ignore", invalid="ignore"):
            uv = (cam @ Kc.T)[:, :2] / z[:, None]  # (N, 2) continuous colour pixel coordinates
            c = np.floor(uv / (cw, ch))  # (N, 2) the cell it falls in
            near = ((z > 0) & (np.abs(uv - (c + 0.5) * (cw, ch)) <= tol_px).all(axis=1)
                    & (c[:, 0] >= 0) & (c[:, 0] < grid[0]) & (c[:, 1] >= 0)
                    & (c[:, 1] < grid[1]))
        for n in np.flatnonzero(near & ~ok):
            values = depth[(cell_of == c[n, 0] + grid[0] * c[n, 1]) & (depth > 0)]
            if values.size:
                ok[n] = values.min() - tol_m <= z[n] <= values.max() + tol_m
    return ok


def test_detector_runs_on_a_scannet_layout_scene(tiny_bundle, tmp_path):
    root = tmp_path / "scene0000_00"
    depths, kd, poses = _scannet_scene(root)
    detector = Detector(tiny_bundle)
    with pytest.warns(SceneWarning, match=r"pose/2\.txt"):
        result = detector.detect(root, score_threshold=0.0)
    assert result.keyframes == (0, 1, 3)
    assert result.used_2d_boxes
    assert any("pose/2.txt" in w for w in result.skipped)
    assert len(result.points) > 0 and np.isfinite(result.points).all()
    with pytest.warns(SceneWarning, match=r"pose/2\.txt"):
        oracle = detector.detect(root, oracle_depth=True, score_threshold=0.0)
    assert oracle.keyframes == (0, 1, 3)
    # Scattered from the measured depth, each point is where a keyframe's depth frame puts it:
    # projected into that frame's colour camera, it falls on the centre of one feature cell,
    # at a depth the depth frame measures inside that cell (seen through its own intrinsics)
    # to 1 mm. A wrong depth unit, intrinsics file, frame size or pose convention moves the
    # points off.
    keep = [0, 1, 3]
    kc = np.loadtxt(root / "intrinsic" / "intrinsic_color.txt")[:3, :3]
    assert len(oracle.points) >= 50
    ok = _scattered_from_depth(oracle.points.astype(np.float64), depths[keep], kc, kd,
                               poses[keep], detector.pipeline.glue.feature_size, tol_px=0.5,
                               tol_m=1e-3)
    assert ok.all(), f"{(~ok).sum()} of {len(ok)} points are not where the depth says"


def _frames(n=3):
    rng = np.random.default_rng(1)
    K = np.array([[277.0, 0, 160], [0, 277.0, 120], [0, 0, 1]])
    return [{"image": rng.integers(0, 255, (240, 320, 3), dtype=np.uint8), "K": K,
             "pose": _pose(0.2 * i)} for i in range(n)]


@pytest.mark.parametrize("field, value, message", [
    ("pose", np.diag([1.0, 1.0, 2.0, 1.0]), r"frame 1\.pose: pose is not rigid"),
    ("K", np.zeros((3, 3)), r"frame 1\.K: focal lengths must be positive"),
    ("K", np.eye(2), r"frame 1\.K: intrinsics must be 3x3 or 4x4"),
    ("boxes2d", [{"label": "chair", "bbox": [0, 0, 400, 10]}], r"frame 1\.boxes2d\[0\]: bbox"),
    ("boxes2d", [{"label": "piano", "bbox": [0, 0, 4, 10]}], r"label 'piano' is not one of"),
    ("image", np.zeros((240, 320), np.float32), r"frame 1\.image: image must be uint8"),
    # found by the service's fuzzing, refused in the SDK too: a K entry that overflows when K
    # is scaled to the network's size, and cameras whose view leaves the voxel grid (a camera
    # far out, a focal length that spreads the rays), once caught only deep in the glue as
    # "points hold NaN or inf" or a voxel coordinate, naming no frame
    ("K", np.diag([1e13, 277.0, 1.0]), r"frame 1\.K: an entry beyond 1e\+12 pixels"),
    ("K", np.diag([1e-9, 277.0, 1.0]), r"frame 1: this camera sees points up to [\d.]+e\+12 m "
                                       r"from the world origin, beyond the [\d.e+]+ m the model"),
    ("pose", _pose(0.0, x=1e6),
     r"frame 1: this camera sees points up to 1e\+06 m .* \(check the pose translation"),
])
def test_detector_refuses_bad_frames_naming_frame_and_field(tiny_bundle, field, value,
                                                            message):
    frames = _frames()
    frames[1][field] = value
    with pytest.raises(SceneError, match=message):
        Detector(tiny_bundle).detect(frames)


def test_detector_skips_nan_pose_and_refuses_when_none_is_left(tiny_bundle):
    frames = _frames(2)
    frames[0]["pose"] = np.full((4, 4), np.nan)
    result = Detector(tiny_bundle).detect(frames)  # the skip is reported in the result
    assert result.keyframes == (1,)
    assert any("frame 0.pose holds NaN or inf" in w for w in result.skipped)
    frames[1]["pose"] = np.full((4, 4), np.inf)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", SceneWarning)
        with pytest.raises(SceneError, match="no valid frame"):
            Detector(tiny_bundle).detect(frames)


def test_default_bundle_follows_the_environment_and_says_what_to_do_without_one(
        tiny_bundle, tmp_path, monkeypatch):
    from runtime.bundle import BundleError
    from sdk.detector import BUNDLE_ENV, default_bundle_path

    monkeypatch.setenv(BUNDLE_ENV, str(tiny_bundle))
    assert default_bundle_path() == tiny_bundle
    assert Detector().model_info["version"] == "test-1"
    monkeypatch.setenv(BUNDLE_ENV, str(tmp_path / "nowhere"))
    with pytest.raises(BundleError, match=f"no default bundle at .*nowhere.*{BUNDLE_ENV}"):
        Detector()


def _arena_on(det: Detector) -> list[bool]:
    return [s.get_session_options().enable_cpu_mem_arena
            for s in det.pipeline.runner.sessions.values()]


def _shrinks(det: Detector) -> list[bool]:
    return [o is not None for o in det.pipeline.runner.run_options.values()]


def _spins(det: Detector) -> list[bool]:
    key = "session.intra_op.allow_spinning"
    return [s.get_session_options().get_session_config_entry(key) == "1"
            for s in det.pipeline.runner.sessions.values()]


@pytest.mark.parametrize("option, exported, sessions_say", [
    ("arena_shrinkage", False, _shrinks),
    ("cpu_mem_arena", True, _arena_on),
    ("intra_op_spinning", SessionSettings().intra_op_spinning, _spins),
])
def test_session_memory_settings_are_per_detector_choices_that_change_no_result(
        tiny_bundle, option, exported, sessions_say):
    plain = Detector(tiny_bundle, threads=1)
    other = Detector(tiny_bundle, threads=1, **{option: not exported})
    assert getattr(plain.session_settings, option) is exported  # the exported default
    assert getattr(other.session_settings, option) is (not exported)
    assert set(sessions_say(plain)) == {exported}
    assert set(sessions_say(other)) == {not exported}
    frames = _frames()
    a = plain.detect(frames, score_threshold=0.0)
    b = other.detect(frames, score_threshold=0.0)
    np.testing.assert_array_equal(a.points, b.points)
    assert [d.score for d in a.detections] == [d.score for d in b.detections]
    with pytest.raises(TypeError, match=f"{option} must be True, False or None"):
        Detector(tiny_bundle, **{option: "yes"})


def test_frames_given_no_2d_boxes_stay_unknown_in_the_network_inputs(tiny_bundle):
    """A frame without boxes2d reaches the pipeline as None (its boxes unknown: no points
    from it and no part in the refinement); one given an empty list as an empty array."""
    frames = _frames(3)
    frames[0]["boxes2d"] = [{"label": "chair", "bbox": [40, 30, 200, 220]}]
    frames[1]["boxes2d"] = []
    net = Detector(tiny_bundle).prepare(frames)
    assert net.used_2d_boxes and net.boxes is not None and net.labels is not None
    assert net.boxes[0].shape == (1, 4) and net.boxes[1].shape == (0, 4)
    assert net.boxes[2] is None and net.labels[2] is None
    result = Detector(tiny_bundle).detect(frames, score_threshold=0.0)  # runs through
    assert result.keyframes == (0, 1, 2) and result.used_2d_boxes


def test_streamed_and_overlapped_detect_gives_the_result_of_every_step_in_turn(tiny_bundle,
                                                                              tiny_scene_dir):
    """``Pipeline.overlap`` (the encoder on frames as they are decoded, the 3D frame and the
    voxels beside the point stage) changes when steps run, not what they compute."""
    on, off = Detector(tiny_bundle, threads=1), Detector(tiny_bundle, threads=1)
    off.pipeline.overlap = False
    for scene in (tiny_scene_dir, _frames()):
        a = on.detect(scene, score_threshold=0.0)
        b = off.detect(scene, score_threshold=0.0)
        np.testing.assert_array_equal(a.points, b.points)
        np.testing.assert_array_equal(a.depth, b.depth)
        assert [(d.class_id, d.score, d.center, d.size, d.yaw) for d in a.detections] == \
            [(d.class_id, d.score, d.center, d.size, d.yaw) for d in b.detections]
        assert "frame_stream" in a.timings and "frame_stream" not in b.timings


def _with_thresholds(bundle, out, **decode):
    """A copy of ``bundle`` whose manifest's "decode" holds ``decode`` (None: key removed)."""
    import json
    import shutil

    shutil.copytree(bundle, out)
    manifest = json.loads((out / "manifest.json").read_text())
    for key, value in decode.items():
        manifest["decode"].pop(key, None)
        if value is not None:
            manifest["decode"][key] = value
    (out / "manifest.json").write_text(json.dumps(manifest))
    return out


def test_detector_default_threshold_follows_the_use_of_2d_boxes(tiny_bundle, tiny_scene_dir,
                                                                 tmp_path):
    # nothing passes 2.0, everything passes 0.0: which default applied shows in the counts
    det = Detector(_with_thresholds(tiny_bundle, tmp_path / "b", default_score_threshold=2.0,
                                    default_score_threshold_no_boxes=0.0))
    assert det.default_score_threshold_no_boxes == 0.0
    whole = det.detect(tiny_scene_dir, use_2d_boxes=False)
    assert len(whole.detections) > 0
    assert len(det.detect(tiny_scene_dir).detections) == 0  # with the boxes: 2.0
    assert len(det.detect(tiny_scene_dir, use_2d_boxes=False, score_threshold=2.0)
               .detections) == 0  # a given threshold wins
    # a manifest without the no-box threshold keeps the one threshold for both modes
    old = Detector(_with_thresholds(tiny_bundle, tmp_path / "c", default_score_threshold=2.0,
                                    default_score_threshold_no_boxes=None))
    assert old.default_score_threshold_no_boxes is None
    assert len(old.detect(tiny_scene_dir, use_2d_boxes=False).detections) == 0
