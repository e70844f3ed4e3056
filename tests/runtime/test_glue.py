"""runtime.glue.select_detections: score, threshold, class-aware NMS and the max_detections cut,
held equal to thresholding, sorting and the blocked NMS it used before (runtime.reference)."""

from __future__ import annotations

import dataclasses

import numpy as np

from runtime.glue import GlueParams, select_detections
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
