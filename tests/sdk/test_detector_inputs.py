"""Detector on a scene in real ScanNet layout, and its refusals of bad caller frames."""

from __future__ import annotations

import warnings

import cv2
import numpy as np
import pytest

from runtime.bundle import SessionSettings
from runtime.scene import SceneError, SceneWarning
from sdk import Detector


def _pose(yaw: float) -> np.ndarray:
    c, s = np.cos(yaw), np.sin(yaw)
    T = np.eye(4)
    T[:3, :3] = np.stack([[s, -c, 0.0], [0.0, 0.0, -1.0], [c, s, 0.0]], axis=1)
    T[:3, 3] = (1.0, 1.0, 1.4)
    return T


def _scannet_scene(root):
    """ScanNet SensReader layout: 1296x968 colour, 640x480 depth, 4x4 intrinsics for both,
    a frame with a -inf pose, and boxes2d for the valid frames."""
    rng = np.random.default_rng(0)
    for sub in ("color", "depth", "pose", "intrinsic", "boxes2d"):
        (root / sub).mkdir(parents=True)
    kc = np.array([[1170.19, 0, 647.75, 0], [0, 1170.19, 483.75, 0], [0, 0, 1, 0], [0, 0, 0, 1]])
    kd = np.array([[577.59, 0, 318.91, 0], [0, 578.73, 242.68, 0], [0, 0, 1, 0], [0, 0, 0, 1]])
    np.savetxt(root / "intrinsic" / "intrinsic_color.txt", kc)
    np.savetxt(root / "intrinsic" / "intrinsic_depth.txt", kd)
    for i in range(4):
        img = cv2.GaussianBlur(rng.integers(0, 255, (968, 1296, 3), dtype=np.uint8), (0, 0), 9)
        cv2.imwrite(str(root / "color" / f"{i}.jpg"), img)
        cv2.imwrite(str(root / "depth" / f"{i}.png"),
                    rng.integers(1500, 3000, (480, 640)).astype(np.uint16))
        T = _pose(0.15 * i)
        if i == 2:
            T[:] = -np.inf
        np.savetxt(root / "pose" / f"{i}.txt", T)
        (root / "boxes2d" / f"{i}.json").write_text(
            '[{"label": "chair", "bbox": [300, 200, 900, 800], "score": 0.9}]')
    return root


def test_detector_runs_on_a_scannet_layout_scene(tiny_bundle, tmp_path):
    root = _scannet_scene(tmp_path / "scene0000_00")
    detector = Detector(tiny_bundle)
    with pytest.warns(SceneWarning, match=r"pose/2\.txt"):
        result = detector.detect(root, score_threshold=0.0)
    assert result.keyframes == (0, 1, 3)
    assert result.used_2d_boxes
    assert any("pose/2.txt" in w for w in result.skipped)
    assert len(result.points) > 0
    oracle = detector.detect(root, oracle_depth=True, score_threshold=0.0)
    assert len(oracle.points) > 0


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
