"""runtime.glue.select_detections: score, threshold, class-aware NMS and the max_detections cut,
held equal to thresholding, sorting and the blocked NMS it used before (runtime.reference)."""

from __future__ import annotations

import dataclasses

import numpy as np

from runtime.glue import GlueParams, build_proposal_inputs, select_detections
from runtime.reference import nms_blocked_reference

GLUE = GlueParams(image_size=(64, 48), feature_stride=4, point_sampling="scatter",
                  min_spacing=0.08, max_points=400, grid_spacing=0.16, multiview=True,
                  surface_filter=True, knn_k=4, voxel_size=0.08, unet_levels=2,
                  num_proposals=512, vote_radius=0.3, vote_nsample=4, nms_iou=0.25,
                  score_threshold=0.05, max_detections=40)


def proposals(rng, k=512, classes=5):
    """Proposal-head outputs crowding on 8 objects: center, size (K, 3), yaw, objectness (K,),
    class_probs (K, classes)."""
    objects = np.concatenate([rng.uniform(-3, 3, (8, 2)), rng.uniform(0, 1, (8, 1))], axis=1)
    owner = rng.integers(0, 8, k)
    center = (objects[owner] + rng.normal(0, 0.08, (k, 3))).astype(np.float32)
    size = rng.uniform(0.4, 1.2, (k, 3)).astype(np.float32)
    yaw = rng.uniform(-np.pi, np.pi, k).astype(np.float32)
    logits = rng.normal(0, 2, (k, classes))
    probs = (np.exp(logits) / np.exp(logits).sum(1, keepdims=True)).astype(np.float32)
    return center, size, yaw, rng.uniform(0, 1, k).astype(np.float32), probs


def previous_selection(center, size, yaw, objectness, class_probs, params):
    """What select_detections kept before issue 13: the full NMS, then the first
    max_detections."""
    labels = class_probs.argmax(1)
    scores = (objectness * class_probs.max(1)).astype(np.float32)
    boxes = np.concatenate([center, size, yaw[:, None]], axis=1).astype(np.float64)
    keep = np.flatnonzero(scores >= params.score_threshold)
    order = keep[np.argsort(-scores[keep], kind="stable")]
    kept = order[nms_blocked_reference(boxes[order], scores[order], labels[order],
                                       params.nms_iou)]
    return kept[: params.max_detections]


def test_select_detections_keeps_what_it_kept_before_the_early_stop():
    rng = np.random.default_rng(0)
    for max_detections in (1, 40, 10_000):
        params = dataclasses.replace(GLUE, max_detections=max_detections)
        outputs = proposals(rng)
        det = select_detections(*outputs, params)
        expected = previous_selection(*outputs, params)
        np.testing.assert_array_equal(det.proposal, expected)
        assert len(det.boxes) == len(det.labels) == len(det.scores) == len(expected)
        assert np.all(np.diff(det.scores) <= 0)


def test_select_detections_of_proposals_under_the_threshold_is_empty():
    rng = np.random.default_rng(1)
    center, size, yaw, objectness, probs = proposals(rng, 20)
    det = select_detections(center, size, yaw, objectness * 0, probs, GLUE)
    assert det.boxes.shape == (0, 7) and det.proposal.shape == (0,)


def _fuse_reference(boxes, scores, labels, kept, threshold):
    """fuse_centres by the definition: the exact IoU of every pair (runtime.boxes)."""
    from runtime.boxes import box_iou_3d

    iou = box_iou_3d(boxes[kept], boxes)
    scores = np.asarray(scores, dtype=np.float64)
    out = boxes[kept].copy()
    for r, i in enumerate(kept):
        near = (iou[r] > threshold) & (labels == labels[i])
        near[i] = True
        w = scores * near
        out[r, :3] = (w @ boxes[:, :3]) / w.sum()
    return out


def test_fuse_centres_is_the_weighted_mean_of_the_overlapping_boxes_of_a_label():
    from runtime.nms import fuse_centres

    boxes = np.array([[0, 0, 0, 1, 1, 1, 0], [0.4, 0, 0, 1, 1, 1, 0.3],
                      [0.2, 0.2, 0, 1, 1, 1, 0], [5, 5, 0, 1, 1, 1, 0]], dtype=np.float64)
    scores = np.array([0.9, 0.3, 0.8, 0.5])
    labels = np.array([0, 0, 1, 0])  # box 2 overlaps box 0 but is another class
    out = fuse_centres(boxes, scores, labels, [0, 3], 0.01)
    np.testing.assert_allclose(out[0, :3], (0.9 * boxes[0, :3] + 0.3 * boxes[1, :3]) / 1.2)
    np.testing.assert_array_equal(out[0, 3:], boxes[0, 3:])  # size and yaw unchanged
    np.testing.assert_array_equal(out[1], boxes[3])  # alone: unchanged
    # on crowded random proposals: the pre-checked pairs give what all exact IoUs give
    rng = np.random.default_rng(3)
    center, size, yaw, objectness, probs = proposals(rng, 300)
    all_boxes = np.concatenate([center, size, yaw[:, None]], axis=1).astype(np.float64)
    lab, sc = probs.argmax(1), objectness * probs.max(1)
    kept = rng.choice(300, 150, replace=False)
    for t in (0.0, 0.02, 0.3):
        np.testing.assert_allclose(fuse_centres(all_boxes, sc, lab, kept, t),
                                   _fuse_reference(all_boxes, sc, lab, kept, t), atol=1e-12)


def test_fuse_centres_refuses_bad_arguments():
    import pytest

    from runtime.nms import fuse_centres

    boxes = np.zeros((2, 7)) + [0, 0, 0, 1, 1, 1, 0]
    with pytest.raises(ValueError, match="one value per box"):
        fuse_centres(boxes, [1.0], [0, 0], [0], 0.1)
    with pytest.raises(ValueError, match="kept indices"):
        fuse_centres(boxes, [1.0, 1.0], [0, 0], [2], 0.1)
    with pytest.raises(ValueError, match="threshold"):
        fuse_centres(boxes, [1.0, 1.0], [0, 0], [0], 1.0)
    with pytest.raises(ValueError, match="finite and >= 0"):
        fuse_centres(boxes, [1.0, -1.0], [0, 0], [0], 0.1)


def test_select_detections_with_fusion_moves_centres_and_drops_the_duplicates():
    rng = np.random.default_rng(4)
    params = dataclasses.replace(GLUE, fuse_iou=0.02)
    outputs = proposals(rng)
    plain = select_detections(*outputs, GLUE)
    fused = select_detections(*outputs, params)
    # every fused detection is a plain one (same proposal, score, size, yaw), a centre moved
    pos = {int(p): k for k, p in enumerate(plain.proposal)}
    assert set(fused.proposal.tolist()) <= set(pos)
    rows = [pos[int(p)] for p in fused.proposal]
    np.testing.assert_array_equal(fused.scores, plain.scores[rows])
    np.testing.assert_array_equal(fused.boxes[:, 3:], plain.boxes[rows, 3:])
    assert np.abs(fused.boxes[:, :3] - plain.boxes[rows, :3]).max() > 0.01
    assert len(fused.boxes) < len(plain.boxes)  # duplicates that now coincide are gone
    # no two fused detections of a label overlap by more than nms_iou
    from runtime.boxes import box_iou_3d

    iou = box_iou_3d(fused.boxes, fused.boxes)
    same = fused.labels[:, None] == fused.labels[None, :]
    np.fill_diagonal(same, False)
    assert (iou[same] <= params.nms_iou + 1e-9).all()
    # a display threshold only drops detections: it moves none
    high = select_detections(*outputs, params, score_threshold=0.4)
    keep = fused.scores >= 0.4
    np.testing.assert_array_equal(high.proposal, fused.proposal[keep])
    np.testing.assert_array_equal(high.boxes, fused.boxes[keep])


def test_fuse_iou_is_validated_and_defaults_to_off():
    import pytest

    cfg = {f.name: getattr(GLUE, f.name) for f in dataclasses.fields(GLUE)}
    cfg["unet_channels"] = [8, 8]
    del cfg["unet_levels"], cfg["fuse_iou"]
    assert GlueParams.from_config(cfg).fuse_iou == 0.0
    for bad in (1.0, -0.1, True, "0.1"):
        with pytest.raises(ValueError, match="fuse_iou"):
            GlueParams.from_config({**cfg, "fuse_iou": bad})


def test_vote_spread_is_validated_defaults_to_off_and_reaches_the_ball_query():
    import pytest

    cfg = {f.name: getattr(GLUE, f.name) for f in dataclasses.fields(GLUE)}
    cfg["unet_channels"] = [8, 8]
    del cfg["unet_levels"], cfg["vote_spread"]
    assert GlueParams.from_config(cfg).vote_spread is False
    assert GlueParams.from_config({**cfg, "vote_spread": True}).vote_spread is True
    for bad in (1, "yes", None):
        with pytest.raises(ValueError, match="vote_spread"):
            GlueParams.from_config({**cfg, "vote_spread": bad})
    rng = np.random.default_rng(8)
    votes = rng.uniform(-1.0, 1.0, (5000, 3)).astype(np.float32)
    params = dataclasses.replace(GLUE, num_proposals=8, vote_radius=0.5, vote_nsample=8)
    near = build_proposal_inputs(votes, params)
    spread = build_proposal_inputs(votes, dataclasses.replace(params, vote_spread=True))
    np.testing.assert_array_equal(near.center_index, spread.center_index)

    def reach(groups):
        base = votes[near.center_index][:, None]
        return np.linalg.norm(votes[groups] - base, axis=2).max(axis=1)

    assert np.all(reach(spread.group_index) > reach(near.group_index))


def test_no_box_max_points_caps_only_whole_image_scatters_and_passes_are_checked():
    import pytest

    from runtime.glue import build_point_inputs

    cfg = {f.name: getattr(GLUE, f.name) for f in dataclasses.fields(GLUE)}
    cfg["unet_channels"] = [8, 8]
    del cfg["unet_levels"], cfg["no_box_max_points"], cfg["no_box_passes"]
    old = GlueParams.from_config(cfg)  # a bundle from before the keys: one P_max, one draw
    assert old.no_box_max_points == 0 and old.no_box_passes == 1
    for bad in (0, 17, 2.0, True):
        with pytest.raises(ValueError, match=r"no_box_passes must be an integer in \[1, 16\]"):
            GlueParams.from_config({**cfg, "no_box_passes": bad})
    assert GlueParams.from_config({**cfg, "no_box_passes": 4}).no_box_passes == 4
    assert old.point_budget(True) == old.point_budget(False) == GLUE.max_points
    for bad in (-1, 1.5, True, "100"):
        with pytest.raises(ValueError, match="no_box_max_points"):
            GlueParams.from_config({**cfg, "no_box_max_points": bad})
    params = dataclasses.replace(GLUE, max_points=120, no_box_max_points=70, min_spacing=0.02)
    assert params.with_point_budget(90).point_budget(True) == 90
    # three frames of a wall 2 m away, side by side: far more points than either cap
    w, h = params.feature_size
    depth = np.full((3, h, w), 2.0, np.float32)
    K = np.array([[10.0, 0, w / 2], [0, 10.0, h / 2], [0, 0, 1]])
    poses = np.stack([np.eye(4)] * 3)
    poses[:, 0, 3] = [0.0, 4.0, 8.0]
    whole = [np.array([[0.0, 0.0, w, h]], np.float32)] * 3
    rng = np.random.default_rng(0)
    boxed = build_point_inputs(depth, np.stack([K] * 3), poses, whole, params, rng)
    free = build_point_inputs(depth, np.stack([K] * 3), poses, None, params, rng)
    assert len(boxed.points) == 120 and len(free.points) == 70


def test_glue_parameters_outside_their_ranges_are_refused_by_name():
    import pytest

    from runtime.glue import GLUE_RANGES

    cfg = {f.name: getattr(GLUE, f.name) for f in dataclasses.fields(GLUE)}
    cfg["unet_channels"] = [8, 8]
    del cfg["unet_levels"]
    GlueParams.from_config(cfg)
    bad = {"voxel_size": [0.0, -0.04, 101.0], "min_spacing": [0.0], "grid_spacing": [-1.0],
           "vote_radius": [0.0], "num_proposals": [0], "max_points": [0, -5], "knn_k": [0],
           "vote_nsample": [0], "max_detections": [0], "feature_stride": [0],
           "nms_iou": [0.0, 1.5], "score_threshold": [-0.01, 1.01]}
    assert set(bad) == set(GLUE_RANGES) - {"unet_levels"}
    for name, values in bad.items():
        for v in values:
            with pytest.raises(ValueError, match=rf"^{name} must lie in [\[(]"):
                GlueParams.from_config({**cfg, name: v})
    with pytest.raises(ValueError, match=r"unet_levels must lie in \[1, "):
        GlueParams.from_config({**cfg, "unet_channels": []})
    for name, v in (("nms_iou", 1.0), ("score_threshold", 0.0), ("score_threshold", 1.0),
                    ("voxel_size", 100.0), ("num_proposals", 1)):
        assert getattr(GlueParams.from_config({**cfg, name: v}), name) == v
