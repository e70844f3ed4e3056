"""runtime.pipeline.Pipeline with a stand-in StageRunner: given points replace scattering, the
step hook wraps every timed step, the 3D frame and voxels run beside the point stage, the
refinement runs where the bundle asks for it;
runtime.grid's box and cell centres rebuild grid_points."""

from __future__ import annotations

import contextlib
import dataclasses
import threading

import numpy as np
import pytest

import runtime.pipeline as pipeline_mod
from runtime.glue import GlueParams, refine_detections
from runtime.grid import cell_centres, grid_box, grid_points
from runtime.pipeline import OVERLAPPED_STEPS, Pipeline, RecordingRunner, StageDispatch
from runtime.refine import RefineParams

GLUE = GlueParams(image_size=(64, 48), feature_stride=4, point_sampling="scatter",
                  min_spacing=0.08, max_points=400, grid_spacing=0.16, multiview=True,
                  surface_filter=True, knn_k=4, voxel_size=0.08, unet_levels=2,
                  num_proposals=16, vote_radius=0.3, vote_nsample=4, nms_iou=0.25,
                  score_threshold=0.05, max_detections=10)
K = np.array([[50.0, 0.0, 32.0], [0.0, 50.0, 24.0], [0.0, 0.0, 1.0]])


class FakeStages(StageDispatch):
    """Outputs of the right names and shapes: depth 2 m everywhere, votes at the voxels."""

    def __init__(self) -> None:
        self.calls: list[tuple[str, dict]] = []

    def _run(self, stage, inputs):
        self.calls.append((stage, dict(inputs)))
        if stage == "image_encoder":
            f = inputs["images"].shape[0]
            w, h = GLUE.feature_size
            return {"depth": np.full((f, h, w), 2.0, np.float32),
                    "features": np.zeros((f, 4, h, w), np.float32),
                    "surface_features": np.zeros((f, 2, h, w), np.float32)}
        if stage == "point_features":
            p = len(inputs["points"])
            return {"point_features": np.zeros((p, 5), np.float32),
                    "surface_score": np.full(p, 0.5, np.float32)}
        if stage == "backbone":
            v = len(inputs["voxel_xyz"])
            return {"seed_features": np.zeros((v, 4), np.float32),
                    "vote_xyz": inputs["voxel_xyz"], "vote_features": np.zeros((v, 4), np.float32)}
        k = len(inputs["center_index"])
        probs = np.zeros((k, 3), np.float32)
        probs[:, 0] = 1.0
        return {"center": inputs["vote_xyz"][inputs["center_index"]],
                "size": np.full((k, 3), 0.3, np.float32), "yaw": np.zeros(k, np.float32),
                "objectness": np.full(k, 0.9, np.float32), "class_probs": probs}


def _frames(f=3):
    images = np.zeros((f, 3, 48, 64), np.float32)
    poses = np.repeat(np.eye(4)[None], f, axis=0)
    poses[:, 0, 3] = np.arange(f) * 0.1
    return images, np.repeat(K[None], f, axis=0), poses


def test_pipeline_aggregates_at_given_points_instead_of_scattering():
    stages = FakeStages()
    pipe = Pipeline.with_params(GLUE, 3, stages)
    pts = (np.random.default_rng(0).random((30, 3)) + [0.0, 0.0, 1.5]).astype(np.float32)
    res = pipe.run(*_frames(), points=pts)
    fed = dict(stages.calls)["point_features"]
    np.testing.assert_array_equal(fed["points"], pts)
    assert fed["knn"].shape == (30, GLUE.knn_k)
    np.testing.assert_array_equal(res.points, pts)
    np.testing.assert_array_equal(res.point_frame, np.full(30, -1))
    with pytest.raises(ValueError, match=r"points must have shape \(P, 3\)"):
        pipe.run(*_frames(), points=pts[:, :2])


def test_step_hook_is_entered_around_every_timed_step_in_order():
    entered: list[str] = []

    @contextlib.contextmanager
    def hook(name):
        entered.append(name)
        yield

    res = Pipeline.with_params(GLUE, 3, FakeStages()).run(*_frames(), step_hook=hook)
    assert entered == [k for k in res.timings if k != "total"]
    assert entered[0] == "image_encoder" and entered[-1] == "select_detections"
    assert len(res.points) > 0


def test_grid_box_and_cell_centres_rebuild_grid_points():
    depth = np.full((2, 12, 16), 2.0, np.float32)
    Ks = np.repeat(np.array([[12.0, 0, 8], [0, 12.0, 6], [0, 0, 1]])[None], 2, axis=0)
    poses = np.repeat(np.eye(4)[None], 2, axis=0)
    first, dims = grid_box(depth, Ks, poses, 0.2)
    assert dims.dtype == np.int64 and (dims >= 1).all()
    np.testing.assert_array_equal(cell_centres(first, dims, 0.2),
                                  grid_points(depth, Ks, poses, 0.2))


def test_pipeline_refines_the_world_detections_only_when_the_bundle_asks_and_boxes_are_given():
    images, Ks, poses = _frames(4)
    boxes = [np.array([[18.0, 12.0, 46.0, 36.0]], np.float32)] * 4
    labels = [np.array([0])] * 4
    plain = Pipeline.with_params(GLUE, 3, FakeStages()).run(images, Ks, poses, boxes, labels)
    glue = dataclasses.replace(GLUE, refine=RefineParams(min_views=2))
    refined = Pipeline.with_params(glue, 3, FakeStages()).run(images, Ks, poses, boxes, labels)
    assert "refine_detections" in refined.timings and "refine_detections" not in plain.timings
    want = refine_detections(plain.detections, boxes, labels, Ks, poses, glue)
    np.testing.assert_array_equal(refined.detections.boxes, want.boxes)
    np.testing.assert_array_equal(refined.detections.proposal, want.proposal)
    unboxed = Pipeline.with_params(glue, 3, FakeStages()).run(images, Ks, poses)
    assert "refine_detections" not in unboxed.timings


def test_frame_and_voxels_run_beside_the_point_stage_with_the_same_result(monkeypatch):
    glue = dataclasses.replace(GLUE, point_geometry=True, canonical_yaw=True)
    voxels_built = threading.Event()
    real_voxels = pipeline_mod.build_voxel_inputs

    def voxels(*args, **kwargs):
        out = real_voxels(*args, **kwargs)
        voxels_built.set()
        return out

    class WaitingPointStage(FakeStages):
        """The point stage returns once the voxels exist: only a run that builds them
        meanwhile, in another thread, sees them within the timeout."""

        def __init__(self):
            super().__init__()
            self.saw_voxels: list[bool] = []

        def _run(self, stage, inputs):
            if stage == "point_features":
                self.saw_voxels.append(voxels_built.wait(timeout=10.0))
            return super()._run(stage, inputs)

    monkeypatch.setattr(pipeline_mod, "build_voxel_inputs", voxels)
    stages = WaitingPointStage()
    res = Pipeline.with_params(glue, 3, stages).run(*_frames(4))
    assert stages.saw_voxels == [True]
    assert set(OVERLAPPED_STEPS) | {"overlap_wait"} <= set(res.timings)

    voxels_built.clear()
    seq_stages = FakeStages()  # a step hook runs every step alone, in order
    seq = Pipeline.with_params(glue, 3, seq_stages).run(
        *_frames(4), step_hook=lambda name: contextlib.nullcontext())
    assert "overlap_wait" not in seq.timings and set(OVERLAPPED_STEPS) <= set(seq.timings)
    fed, seq_fed = dict(stages.calls)["backbone"], dict(seq_stages.calls)["backbone"]
    assert fed.keys() == seq_fed.keys()
    for name in fed:
        np.testing.assert_array_equal(fed[name], seq_fed[name])
    np.testing.assert_array_equal(res.detections.boxes, seq.detections.boxes)
    np.testing.assert_array_equal(res.frame_motion, seq.frame_motion)


def test_an_error_in_a_step_beside_the_point_stage_reaches_the_caller(monkeypatch):
    def broken(*args, **kwargs):
        raise ValueError("voxelisation failed")

    monkeypatch.setattr(pipeline_mod, "build_voxel_inputs", broken)
    with pytest.raises(ValueError, match="voxelisation failed"):
        Pipeline.with_params(GLUE, 3, FakeStages()).run(*_frames())


def test_encoded_frames_in_chunks_replace_the_encoder_run_with_the_same_result():
    images, Ks, poses = _frames(5)
    whole_stages = FakeStages()
    whole = Pipeline.with_params(GLUE, 3, whole_stages).run(images, Ks, poses)
    stages = FakeStages()
    pipe = Pipeline.with_params(GLUE, 3, stages)
    encoded = pipe.encode([images[:2], images[2:]])
    assert [len(inputs["images"]) for stage, inputs in stages.calls] == [2, 3]
    assert set(encoded.timings) == {"image_encoder", "frame_stream"}
    res = pipe.run(images, Ks, poses, encoded=encoded)
    assert [stage for stage, _ in stages.calls].count("image_encoder") == 2  # not run again
    np.testing.assert_array_equal(res.detections.boxes, whole.detections.boxes)
    np.testing.assert_array_equal(res.points, whole.points)
    assert res.timings["image_encoder"] == encoded.timings["image_encoder"]
    assert res.timings["total"] >= sum(encoded.timings.values())
    with pytest.raises(ValueError, match="encoded holds 2 frames, images 5"):
        pipe.run(images, Ks, poses, encoded=pipe.encode([images[:2]]))
    with pytest.raises(ValueError, match="no frames"):
        pipe.encode([])


def test_the_recorder_keeps_the_chunks_of_one_runs_frames_joined():
    images, Ks, poses = _frames(5)
    rec = RecordingRunner(FakeStages())
    pipe = Pipeline.with_params(GLUE, 3, rec)
    pipe.run(images, Ks, poses, encoded=pipe.encode([images[:2], images[2:]]))
    np.testing.assert_array_equal(rec.inputs["image_encoder"]["images"], images)
    assert rec.outputs["image_encoder"]["depth"].shape[0] == 5
    pipe.run(images[:3], Ks[:3], poses[:3])  # a new run: recorded afresh
    assert rec.inputs["image_encoder"]["images"].shape[0] == 3


class AlternateStages(FakeStages):
    """FakeStages whose alternate detectors score every proposal 0.4 (no-box) and 0.6
    (predicted-box) instead of 0.9."""

    SCORES = {"proposal_no_box": 0.4, "proposal_predicted": 0.6}

    def _run(self, stage, inputs):
        base = stage.removesuffix("_no_box").removesuffix("_predicted")
        out = super()._run(base, inputs)
        self.calls[-1] = (stage, self.calls[-1][1])
        if stage in self.SCORES:
            out["objectness"] = np.full_like(out["objectness"], self.SCORES[stage])
        return out


def test_the_no_box_detector_runs_on_whole_images_only_and_only_when_there():
    images, Ks, poses = _frames(4)
    boxes = [np.array([[18.0, 12.0, 46.0, 36.0]], np.float32)] * 4
    labels = [np.array([0])] * 4
    for has_it in (True, False):
        stages = AlternateStages()
        pipe = Pipeline.with_params(GLUE, 3, stages, no_box_detector=has_it)
        boxed = pipe.run(images, Ks, poses, boxes, labels)
        assert [s for s, _ in stages.calls][2:] == ["backbone", "proposal"]
        stages.calls.clear()
        whole = pipe.run(images, Ks, poses)
        ran = [s for s, _ in stages.calls][2:]
        assert ran == (["backbone_no_box", "proposal_no_box"] if has_it
                       else ["backbone", "proposal"])
        assert boxed.detections.scores.max() > 0.8
        assert np.all(whole.detections.scores < 0.5) == has_it
        assert pipe.with_glue(dataclasses.replace(GLUE, nms_iou=0.3)).no_box_detector == has_it


def test_the_predicted_box_detector_runs_on_predicted_boxes_only_and_only_when_there():
    images, Ks, poses = _frames(4)
    boxes = [np.array([[18.0, 12.0, 46.0, 36.0]], np.float32)] * 4
    labels = [np.array([0])] * 4
    for has_it in (True, False):
        stages = AlternateStages()
        pipe = Pipeline.with_params(GLUE, 3, stages, no_box_detector=True,
                                    predicted_box_detector=has_it)
        runs = {"given": pipe.run(images, Ks, poses, boxes, labels),
                "predicted": pipe.run(images, Ks, poses, boxes, labels, predicted_boxes=True),
                "whole": pipe.run(images, Ks, poses, predicted_boxes=True)}
        ran = [s for s, _ in stages.calls if s in ("backbone", "proposal")
               or s.startswith(("backbone_", "proposal_"))]
        first = ["backbone", "proposal"]
        assert ran[:4] == first + (["backbone_predicted", "proposal_predicted"] if has_it
                                   else first)
        assert set(ran[4:]) == {"backbone_no_box", "proposal_no_box"}  # whole images: no-box
        assert runs["given"].detections.scores.max() > 0.8
        top = runs["predicted"].detections.scores.max()
        assert (0.5 < top < 0.7) if has_it else top > 0.8
        assert np.all(runs["whole"].detections.scores < 0.5)
        kept = pipe.with_glue(dataclasses.replace(GLUE, nms_iou=0.3))
        assert kept.predicted_box_detector == has_it


def test_whole_images_run_the_3d_stages_once_per_pass_and_merge_what_the_passes_found():
    from runtime.nms import merge_passes

    images, Ks, poses = _frames(4)
    glue = dataclasses.replace(GLUE, min_spacing=0.02, no_box_max_points=60, no_box_passes=3)
    stages = AlternateStages()
    pipe = Pipeline.with_params(glue, 3, stages, no_box_detector=True)
    merged = pipe.run(images, Ks, poses, rng=np.random.default_rng(5), score_threshold=0.1)
    ran = [s for s, _ in stages.calls]
    assert ran.count("point_features") == ran.count("proposal_no_box") == 3
    assert ran.count("image_encoder") == 1
    assert "merge_passes" in merged.timings
    # the same three draws one at a time, from the same generator, merged by hand
    one = Pipeline.with_params(dataclasses.replace(glue, no_box_passes=1), 3, AlternateStages(),
                               no_box_detector=True)
    rng = np.random.default_rng(5)
    runs = [one.run(images, Ks, poses, rng=rng) for _ in range(3)]
    assert not np.array_equal(runs[0].points, runs[1].points)  # three different draws
    np.testing.assert_array_equal(merged.points, runs[0].points)
    boxes = np.concatenate([r.detections.boxes for r in runs])
    scores = np.concatenate([r.detections.scores for r in runs])
    labels = np.concatenate([r.detections.labels for r in runs])
    source = np.concatenate([np.full(len(r.detections.boxes), i) for i, r in enumerate(runs)])
    heads, want, want_scores = merge_passes(boxes, scores, labels, source, 3, glue.nms_iou)
    keep = want_scores >= 0.1
    np.testing.assert_allclose(merged.detections.boxes, want[keep][:glue.max_detections])
    np.testing.assert_allclose(merged.detections.scores,
                               want_scores[keep][:glue.max_detections], rtol=1e-6)
    assert merged.detections.scores.max() <= 0.4 + 1e-6  # no box outscores its passes
    # with 2D boxes there is one pass whatever the glue says
    stages.calls.clear()
    pipe.run(images, Ks, poses, [np.array([[18.0, 12.0, 46.0, 36.0]], np.float32)] * 4,
             [np.array([0])] * 4)
    assert [s for s, _ in stages.calls].count("proposal") == 1


def test_the_plane_sweep_refines_the_scattered_depth_where_the_pipeline_has_one():
    from runtime.mvdepth import MultiViewDepthParams

    params = MultiViewDepthParams(neighbours=2, hypotheses=8)
    plain = Pipeline.with_params(GLUE, 3, FakeStages())
    swept = plain.with_multiview_depth(params)
    images, Ks, poses = _frames()
    images[:] = np.random.default_rng(0).random(images.shape).astype(np.float32)
    boxes = [np.array([[0.0, 0.0, 64.0, 48.0]])] * 3
    res = swept.run(images, Ks, poses, boxes=boxes)
    assert "multiview_depth" in res.timings
    prior = np.full(res.depth.shape, 2.0, np.float32)
    np.testing.assert_array_equal(res.depth, swept.refine_depth(prior, images, Ks, poses))
    base = plain.run(images, Ks, poses, boxes=boxes)
    assert "multiview_depth" not in base.timings
    np.testing.assert_array_equal(base.depth, prior)
    np.testing.assert_array_equal(plain.refine_depth(prior, images, Ks, poses), prior)
    # oracle depth is scattered as given
    oracle = swept.run(images, Ks, poses, boxes=boxes,
                       oracle_depth=np.full(res.depth.shape, 3.0, np.float32))
    assert "multiview_depth" not in oracle.timings
    assert swept.with_multiview_depth(None).multiview_depth is None
    assert swept.with_glue(GLUE).multiview_depth == params

