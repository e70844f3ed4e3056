"""The aggregation's occlusion test (runtime/visibility.py) and its place in the glue."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from runtime.glue import GlueParams, point_index_inputs
from runtime.reference import visible_views_reference
from runtime.visibility import visible_views

K = np.array([[20.0, 0.0, 20.0], [0.0, 20.0, 15.0], [0.0, 0.0, 1.0]])


def _two_cameras() -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Two cameras looking along +z, 0.5 m apart in x, a wall 3 m away in both; frame 1 sees
    an occluder 1 m away in its centre."""
    p0, p1 = np.eye(4), np.eye(4)
    p1[0, 3] = 0.5
    depth = np.full((2, 30, 40), 3.0, np.float32)
    depth[1, 10:20, 15:25] = 1.0
    return depth, np.stack([K, K]), np.stack([p0, p1])


def test_an_occluded_point_is_not_seen():
    depth, intr, poses = _two_cameras()
    points = np.array([
        [0.5, 0.0, 3.0],  # on the wall, from frame 0; frame 1 sees the occluder there
        [0.5, 0.0, 2.0],  # in front of the wall: frame 0 sees it, frame 1's occluder hides it
        [0.5, 0.0, 3.5],  # behind the wall for both
        [0.5, 0.0, 3.2],  # behind frame 0's wall by less than the slack (frame 1: occluded)
        [10.0, 0.0, 3.0],  # outside both images
        [0.0, 0.0, -1.0],  # behind both cameras
    ])
    frame = np.array([0, -1, -1, -1, -1, -1])
    got = visible_views(points, frame, depth, intr, poses, 0.1)
    np.testing.assert_array_equal(got, [[1, 0], [1, 0], [0, 0], [1, 0], [0, 0], [0, 0]])
    assert got.dtype == np.float32
    # a tighter slack drops the point 0.2 m behind the wall
    np.testing.assert_array_equal(visible_views(points[3:4], frame[3:4], depth, intr, poses,
                                                0.05), [[0, 0]])


@pytest.mark.parametrize("pairs_per_thread", [None, 1000])
def test_matches_the_per_pair_reference(pairs_per_thread, monkeypatch):
    """In one run, and split over the threads."""
    if pairs_per_thread is not None:
        monkeypatch.setattr("runtime.visibility.PAIRS_PER_THREAD", pairs_per_thread)
    rng = np.random.default_rng(3)
    n_frames = 5
    poses = np.stack([np.eye(4)] * n_frames)
    poses[:, :3, 3] = rng.uniform(-0.5, 0.5, size=(n_frames, 3))
    depth = rng.uniform(1.5, 6.0, size=(n_frames, 30, 40)).astype(np.float32)
    depth[2, 4:9, 5:30] = np.nan  # a sensor's hole hides nothing
    depth[3, 0:5] = 0.0
    points = rng.uniform(-2, 2, size=(3000, 3)) + [0, 0, 4]
    frame = rng.integers(-1, n_frames, size=3000)
    intr = np.stack([K] * n_frames)
    got = visible_views(points, frame, depth, intr, poses, 0.15)
    want = visible_views_reference(points, frame, depth, intr, poses, 0.15)
    np.testing.assert_array_equal(got, want)
    assert 0.2 < got.mean() < 0.9  # neither test is vacuous
    assert (got[np.arange(3000)[frame >= 0], frame[frame >= 0]] == 1).all()


@pytest.mark.parametrize("bad, match", [
    ({"tolerance": 0.0}, "tolerance"),
    ({"tolerance": float("nan")}, "tolerance"),
    ({"frame": np.zeros(2, np.int64)}, "frame has 2 entries"),
    ({"poses": np.stack([np.eye(4)] * 3)}, "poses 3"),
    ({"depth": np.ones((30, 40), np.float32)}, r"\(F, h, w\)"),
])
def test_malformed_arguments_are_refused(bad, match):
    depth, intr, poses = _two_cameras()
    args = {"points": np.zeros((1, 3)), "frame": np.zeros(1, np.int64), "depth": depth,
            "intrinsics": intr, "poses": poses, "tolerance": 0.1, **bad}
    with pytest.raises(ValueError, match=match):
        visible_views(**args)


def _glue(**over) -> GlueParams:
    from train.config import ModelConfig

    return replace(GlueParams.from_config(ModelConfig().to_dict()), **over)


def test_the_glue_passes_the_mask_to_the_point_stage():
    depth, intr, poses = _two_cameras()
    points = np.array([[0.5, 0.0, 3.0], [0.5, 0.0, 2.0]], np.float32)
    frame = np.array([0, -1], np.int32)
    off = point_index_inputs(points, frame, poses, _glue(), depth=depth, intrinsics=intr)
    assert off.view_mask is None
    on = point_index_inputs(points, frame, poses, _glue(visibility=0.1), depth=depth,
                            intrinsics=intr)
    np.testing.assert_array_equal(on.view_mask, [[1, 0], [1, 0]])
    with pytest.raises(ValueError, match="needs the frames' depth"):
        point_index_inputs(points, frame, poses, _glue(visibility=0.1))
    # the no-multi-view ablation's one-view mask wins
    single = point_index_inputs(points, np.array([1, 0], np.int32), poses,
                                _glue(visibility=0.1, multiview=False), depth=depth,
                                intrinsics=intr)
    np.testing.assert_array_equal(single.view_mask, [[0, 1], [1, 0]])


@pytest.mark.parametrize("value", [-0.1, 11.0, True, "0.1"])
def test_glue_refuses_a_malformed_visibility(value):
    from train.config import ModelConfig

    cfg = ModelConfig().to_dict()
    cfg["visibility"] = value
    with pytest.raises(ValueError, match="visibility"):
        GlueParams.from_config(cfg)


def test_a_bundle_with_the_mask_runs_glue_that_keeps_every_view(tiny_bundle, tiny_scene_dir):
    """The tiny bundle's point stage takes the occlusion test's mask; glue with visibility 0
    (the GS ablation's, the benchmark's dense rows) passes a mask of ones there, which is
    every view, and the bundle's own glue passes a mask that hides some pairs."""
    from runtime.bundle import load_bundle
    from runtime.pipeline import OnnxStageRunner, RecordingRunner
    from sdk.detector import Detector

    bundle = load_bundle(tiny_bundle)
    assert bundle.glue.visibility > 0
    assert "view_mask" in bundle.stages["point_features"].input_names
    masks = {}
    for vis in (bundle.glue.visibility, 0.0):
        rec = RecordingRunner(OnnxStageRunner(bundle))
        Detector.from_runner(rec, replace(bundle.glue, visibility=vis), bundle.classes).detect(
            tiny_scene_dir)
        masks[vis] = rec.inputs["point_features"]["view_mask"]
    assert (masks[0.0] == 1).all()
    assert masks[bundle.glue.visibility].min() == 0 and masks[bundle.glue.visibility].max() == 1
