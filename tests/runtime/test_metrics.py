"""Tests of runtime.metrics: VOC 11-point AP / recall (VoteNet matching), Chamfer and F-score."""

import json

import numpy as np
import pytest

from runtime.metrics import (
    DetectionReport,
    SceneDetections,
    SceneGroundTruth,
    chamfer_distance,
    evaluate_detections,
    f_score,
)

# AP and recall are short sums of ratios of small integers.
EXACT = {"rtol": 0.0, "atol": 1e-12}
CLASSES = ("chair", "table", "sofa")
CHAIR, TABLE, SOFA = 0, 1, 2


def cubes(xs):
    """(len(xs), 7) unit cubes centred at (x, 0, 0.5), axis-aligned."""
    return np.array([[x, 0.0, 0.5, 1.0, 1.0, 1.0, 0.0] for x in xs], dtype=np.float64).reshape(
        -1, 7
    )


def detections(xs, labels, scores):
    return SceneDetections(
        boxes=cubes(xs),
        labels=np.asarray(labels, dtype=np.int64),
        scores=np.asarray(scores, dtype=np.float64),
    )


def ground_truth(xs, labels):
    return SceneGroundTruth(boxes=cubes(xs), labels=np.asarray(labels, dtype=np.int64))


def test_perfect_detections_give_ap_and_recall_one():
    gt = [ground_truth([0.0, 3.0], [CHAIR, TABLE]), ground_truth([1.0], [CHAIR])]
    pred = [
        detections([0.0, 3.0], [CHAIR, TABLE], [0.9, 0.8]),
        detections([1.0], [CHAIR], [0.7]),
    ]
    report = evaluate_detections(pred, gt, CLASSES)
    for threshold in (0.25, 0.5):
        result = report.at(threshold)
        np.testing.assert_allclose(result.ap[:2], [1.0, 1.0], **EXACT)
        np.testing.assert_allclose(result.recall[:2], [1.0, 1.0], **EXACT)
        np.testing.assert_allclose(result.mean_ap, 1.0, **EXACT)
        np.testing.assert_allclose(result.mean_recall, 1.0, **EXACT)
    assert report.num_ground_truth == (2, 1, 0)
    assert report.num_detections == (2, 1, 0)


def test_duplicate_detection_is_a_false_positive():
    # Two chairs; detections in descending score: on g0 (TP), on g0 again (FP), on g1 (TP).
    # recall 1/2, 1/2, 1; precision 1, 1/2, 2/3. 11-point AP: levels 0..0.5 take precision 1,
    # levels 0.6..1.0 take 2/3: (6 + 5 * 2/3) / 11 = 28/33.
    gt = [ground_truth([0.0, 5.0], [CHAIR, CHAIR])]
    pred = [detections([0.0, 0.0, 5.0], [CHAIR, CHAIR, CHAIR], [0.9, 0.8, 0.7])]
    result = evaluate_detections(pred, gt, CLASSES).at(0.25)
    np.testing.assert_allclose(result.ap[CHAIR], 28.0 / 33.0, **EXACT)
    np.testing.assert_allclose(result.recall[CHAIR], 1.0, **EXACT)


def test_detection_whose_best_ground_truth_is_taken_is_not_rematched_to_the_next_best():
    # g0 at x=0 and g1 at x=1. The second detection (x=0.45) has IoU 0.55/1.45 = 0.379 with g0
    # and 0.45/1.55 = 0.290 with g1: its best box g0 is already taken, so it is a false positive
    # although g1 is free and above 0.25 (VoteNet's eval_det rule).
    gt = [ground_truth([0.0, 1.0], [CHAIR, CHAIR])]
    pred = [detections([0.0, 0.45], [CHAIR, CHAIR], [0.9, 0.8])]
    result = evaluate_detections(pred, gt, CLASSES).at(0.25)
    np.testing.assert_allclose(result.recall[CHAIR], 0.5, **EXACT)
    # recall 1/2, 1/2; precision 1, 1/2: levels 0..0.5 take 1 -> 6/11.
    np.testing.assert_allclose(result.ap[CHAIR], 6.0 / 11.0, **EXACT)


def test_hand_computed_eleven_point_ap_over_two_scenes():
    # Scene 0: chairs g0 (x=0) and g1 (x=10), a table at x=20. Scene 1: chair g2 (x=0).
    # Chair detections in descending score:
    #   0.95 scene 1 on g2               IoU 1    -> TP
    #   0.90 scene 0 at x=5 (no chair)   IoU 0    -> FP
    #   0.80 scene 0 on g0               IoU 1    -> TP
    #   0.70 scene 0 at x=10.5 near g1   IoU 1/3  -> TP at 0.25, FP at 0.5
    #   0.60 scene 1 on g2 again         IoU 1    -> FP (duplicate)
    # A sofa detection on g0 with the top score must not touch the chairs; sofa has no GT.
    gt = [
        ground_truth([0.0, 10.0, 20.0], [CHAIR, CHAIR, TABLE]),
        ground_truth([0.0], [CHAIR]),
    ]
    pred = [
        detections([10.5, 0.0, 5.0, 0.0], [CHAIR, SOFA, CHAIR, CHAIR], [0.70, 0.99, 0.90, 0.80]),
        detections([0.0, 0.0], [CHAIR, CHAIR], [0.60, 0.95]),
    ]
    report = evaluate_detections(pred, gt, CLASSES)

    # IoU 0.25: recall 1/3, 1/3, 2/3, 1, 1; precision 1, 1/2, 2/3, 3/4, 3/5.
    # Levels 0..0.3 -> 1; 0.4..0.6 -> 3/4; 0.7..1.0 -> 3/4. AP = (4 + 7 * 0.75) / 11.
    at_025 = report.at(0.25)
    chair_ap_025 = (4.0 + 7.0 * 0.75) / 11.0
    np.testing.assert_allclose(at_025.ap[CHAIR], chair_ap_025, **EXACT)
    np.testing.assert_allclose(at_025.recall[CHAIR], 1.0, **EXACT)
    # IoU 0.5: recall 1/3, 1/3, 2/3, 2/3, 2/3; precision 1, 1/2, 2/3, 1/2, 2/5.
    # Levels 0..0.3 -> 1; 0.4..0.6 -> 2/3; 0.7..1.0 never reached -> 0. AP = (4 + 2) / 11.
    at_05 = report.at(0.5)
    np.testing.assert_allclose(at_05.ap[CHAIR], 6.0 / 11.0, **EXACT)
    np.testing.assert_allclose(at_05.recall[CHAIR], 2.0 / 3.0, **EXACT)

    # The table has GT and no detections: AP 0, recall 0, and it counts in the means.
    assert at_025.ap[TABLE] == 0.0 and at_025.recall[TABLE] == 0.0
    # The sofa has detections but no GT: no AP, left out of the means.
    assert at_025.ap[SOFA] is None and at_025.recall[SOFA] is None
    np.testing.assert_allclose(at_025.mean_ap, chair_ap_025 / 2.0, **EXACT)
    np.testing.assert_allclose(at_025.mean_recall, 0.5, **EXACT)
    np.testing.assert_allclose(at_05.mean_ap, 3.0 / 11.0, **EXACT)
    np.testing.assert_allclose(at_05.mean_recall, 1.0 / 3.0, **EXACT)
    assert report.num_ground_truth == (3, 1, 0)
    assert report.num_detections == (5, 0, 1)


def test_class_with_no_predictions_has_ap_zero_and_lowers_the_mean():
    gt = [ground_truth([0.0, 3.0], [CHAIR, TABLE])]
    pred = [detections([0.0], [CHAIR], [0.9])]
    result = evaluate_detections(pred, gt, CLASSES).at(0.5)
    assert result.ap[TABLE] == 0.0
    assert result.recall[TABLE] == 0.0
    np.testing.assert_allclose(result.mean_ap, 0.5, **EXACT)


def test_class_with_no_ground_truth_is_left_out_of_the_mean():
    gt = [ground_truth([0.0], [CHAIR])]
    pred = [detections([0.0, 7.0], [CHAIR, SOFA], [0.9, 0.8])]
    report = evaluate_detections(pred, gt, CLASSES)
    result = report.at(0.25)
    assert result.ap[TABLE] is None and result.ap[SOFA] is None
    np.testing.assert_allclose(result.mean_ap, 1.0, **EXACT)
    np.testing.assert_allclose(result.mean_recall, 1.0, **EXACT)


def test_mean_is_none_when_no_class_has_ground_truth():
    pred = [detections([0.0], [CHAIR], [0.9])]
    result = evaluate_detections(pred, [ground_truth([], [])], CLASSES).at(0.25)
    assert result.mean_ap is None and result.mean_recall is None
    assert result.ap == (None, None, None)


def test_detection_never_matches_ground_truth_of_another_class():
    gt = [ground_truth([0.0], [TABLE])]
    pred = [detections([0.0], [CHAIR], [0.9])]
    result = evaluate_detections(pred, gt, CLASSES).at(0.25)
    assert result.ap[CHAIR] is None  # no chair GT
    assert result.ap[TABLE] == 0.0  # the table was not found by a table detection


def test_detection_in_scene_without_ground_truth_of_its_class_is_a_false_positive():
    # Scene 1 has no chair: its higher-scored detection is an FP ranked first.
    gt = [ground_truth([0.0], [CHAIR]), ground_truth([], [])]
    pred = [detections([0.0], [CHAIR], [0.5]), detections([0.0], [CHAIR], [0.9])]
    result = evaluate_detections(pred, gt, CLASSES).at(0.25)
    # recall 0, 1; precision 0, 1/2: every level takes 1/2.
    np.testing.assert_allclose(result.ap[CHAIR], 0.5, **EXACT)
    np.testing.assert_allclose(result.recall[CHAIR], 1.0, **EXACT)


def test_ap_counts_a_recall_of_exactly_three_tenths_at_level_three_tenths():
    # 10 chairs, 3 found with precision 1: levels 0, 0.1, 0.2, 0.3 take 1 -> AP 4/11.
    xs = [3.0 * i for i in range(10)]
    gt = [ground_truth(xs, [CHAIR] * 10)]
    pred = [detections(xs[:3], [CHAIR] * 3, [0.9, 0.8, 0.7])]
    result = evaluate_detections(pred, gt, CLASSES).at(0.5)
    np.testing.assert_allclose(result.ap[CHAIR], 4.0 / 11.0, **EXACT)
    np.testing.assert_allclose(result.recall[CHAIR], 0.3, **EXACT)


def test_evaluation_uses_rotated_iou():
    # A 45-degree unit cube inside a 2x2x1 GT box has IoU 1/4: FP at 0.25, TP at 0.2.
    gt = [SceneGroundTruth(np.array([[0, 0, 0, 2, 2, 1, 0.0]]), np.array([CHAIR]))]
    box = np.array([[0, 0, 0, 1, 1, 1, np.pi / 4]])
    pred = [SceneDetections(box, np.array([CHAIR]), np.array([0.9]))]
    report = evaluate_detections(pred, gt, CLASSES, iou_thresholds=(0.2, 0.25))
    assert report.at(0.2).ap[CHAIR] == 1.0
    assert report.at(0.25).ap[CHAIR] == 0.0


def test_report_to_dict_is_json_ready_with_null_for_classes_without_ground_truth():
    gt = [ground_truth([0.0], [CHAIR])]
    pred = [detections([0.0], [CHAIR], [0.9])]
    data = evaluate_detections(pred, gt, CLASSES).to_dict()
    assert json.loads(json.dumps(data)) == data
    assert data["iou_thresholds"] == [0.25, 0.5]
    assert data["classes"]["chair"] == {
        "num_ground_truth": 1,
        "num_detections": 1,
        "ap@0.25": 1.0,
        "recall@0.25": 1.0,
        "ap@0.5": 1.0,
        "recall@0.5": 1.0,
    }
    assert data["classes"]["table"]["ap@0.5"] is None
    assert data["mean"] == {"ap@0.25": 1.0, "recall@0.25": 1.0, "ap@0.5": 1.0, "recall@0.5": 1.0}


def test_report_to_markdown_has_table_2_layout():
    gt = [ground_truth([0.0, 10.0], [CHAIR, CHAIR])]
    pred = [detections([0.0, 10.5], [CHAIR, CHAIR], [0.9, 0.8])]
    table = evaluate_detections(pred, gt, ("chair", "table")).to_markdown()
    assert table == (
        "| Category | AP@0.25 | R@0.25 | AP@0.5 | R@0.5 |\n"
        "|---|---|---|---|---|\n"
        "| chair | 1.00 | 1.00 | 0.55 | 0.50 |\n"
        "| table | n/a | n/a | n/a | n/a |\n"
        "| mean | 1.00 | 1.00 | 0.55 | 0.50 |\n"
    )


def test_report_at_unknown_threshold_raises():
    report = evaluate_detections([detections([], [], [])], [ground_truth([], [])], CLASSES)
    assert isinstance(report, DetectionReport)
    with pytest.raises(ValueError, match="not evaluated"):
        report.at(0.7)


def test_evaluation_of_no_scenes_has_no_ground_truth():
    report = evaluate_detections([], [], CLASSES)
    assert report.num_ground_truth == (0, 0, 0)
    assert report.at(0.25).mean_ap is None


@pytest.mark.parametrize(
    ("kwargs", "message"),
    [
        ({"ground_truth": []}, "scenes"),
        ({"classes": ()}, "classes must not be empty"),
        ({"classes": ("chair", "chair", "sofa")}, "distinct"),
        ({"classes": ("chair",)}, "label 1"),
        ({"iou_thresholds": (0.25, 1.0)}, r"\[0, 1\)"),
        ({"iou_thresholds": (0.5, 0.5)}, "distinct"),
        ({"iou_thresholds": ()}, "non-empty"),
    ],
)
def test_evaluate_detections_rejects_bad_arguments_naming_the_problem(kwargs, message):
    arguments = {
        "predictions": [detections([0.0], [TABLE], [0.9])],
        "ground_truth": [ground_truth([0.0], [CHAIR])],
        "classes": CLASSES,
    }
    arguments.update(kwargs)
    with pytest.raises(ValueError, match=message):
        evaluate_detections(**arguments)


@pytest.mark.parametrize(
    ("labels", "scores", "message"),
    [
        ([0, 1], [0.5], "scores must have shape"),
        ([0], [0.5], "labels must have shape"),
        ([0.0, 1.0], [0.5, 0.4], "integer"),
        ([0, -1], [0.5, 0.4], "non-negative"),
        ([0, 1], [0.5, np.inf], "finite"),
    ],
)
def test_scene_detections_rejects_inconsistent_arrays(labels, scores, message):
    with pytest.raises(ValueError, match=message):
        SceneDetections(cubes([0.0, 2.0]), np.asarray(labels), np.asarray(scores))


def test_scene_ground_truth_rejects_invalid_boxes():
    with pytest.raises(ValueError, match="ground-truth boxes"):
        SceneGroundTruth(np.zeros((1, 7)), np.array([0]))


def test_scene_records_coerce_arrays_and_are_frozen():
    record = SceneDetections([[0, 0, 0, 1, 1, 1, 0]], [2], [1])
    assert record.boxes.dtype == np.float64
    assert record.labels.dtype == np.int64
    assert record.scores.dtype == np.float64
    with pytest.raises(AttributeError):
        record.scores = np.zeros(1)  # type: ignore[misc]


def test_chamfer_of_identical_point_sets_is_zero_and_f_score_is_100():
    points = np.random.default_rng(0).uniform(-1.0, 1.0, (2048, 3))
    assert chamfer_distance(points, points) == 0.0
    assert f_score(points, points, 0.004) == 100.0


def test_chamfer_of_known_offset_is_twice_its_squared_length():
    # Points 1 m apart shifted by 0.1 m: every nearest neighbour is at squared distance 0.01.
    gt = np.stack(np.meshgrid(*[np.arange(4.0)] * 3, indexing="ij"), axis=-1).reshape(-1, 3)
    pred = gt + np.array([0.1, 0.0, 0.0])
    np.testing.assert_allclose(chamfer_distance(pred, gt), 0.02, rtol=1e-12)
    # The threshold is on the squared distance: 0.01 < 0.02 counts, 0.01 < 0.005 does not.
    assert f_score(pred, gt, 0.02) == 100.0
    assert f_score(pred, gt, 0.005) == 0.0


def test_f_score_threshold_is_compared_with_squared_distance():
    # Offset 0.05 m: distance 0.05 > 0.004 but squared distance 0.0025 < 0.004.
    gt = np.array([[0.0, 0.0, 0.0], [1.0, 0.0, 0.0]])
    assert f_score(gt + [0.0, 0.05, 0.0], gt, 0.004) == 100.0


def test_chamfer_and_f_score_of_asymmetric_sets_match_hand_computation():
    # R = {0, (1,0,0)}, G = {0}: R->G squared distances 0, 1 (mean 1/2); G->R 0 (mean 0).
    pred = np.array([[0.0, 0.0, 0.0], [1.0, 0.0, 0.0]])
    gt = np.array([[0.0, 0.0, 0.0]])
    np.testing.assert_allclose(chamfer_distance(pred, gt), 0.5, **EXACT)
    # d = 0.5: P = 1/2, R = 1, F = 2 * 1/2 / (3/2) = 2/3.
    np.testing.assert_allclose(f_score(pred, gt, 0.5), 200.0 / 3.0, rtol=1e-12)


@pytest.mark.parametrize(
    ("pred", "gt", "message"),
    [
        (np.zeros((0, 3)), np.zeros((1, 3)), "pred must not be empty"),
        (np.zeros((2, 3)), np.zeros((0, 3)), "gt must not be empty"),
        (np.zeros((2, 2)), np.zeros((1, 3)), r"shape \(N, 3\)"),
        (np.array([[0.0, np.nan, 0.0]]), np.zeros((1, 3)), "NaN or inf"),
    ],
)
def test_reconstruction_metrics_reject_bad_point_sets(pred, gt, message):
    with pytest.raises(ValueError, match=message):
        chamfer_distance(pred, gt)
    with pytest.raises(ValueError, match=message):
        f_score(pred, gt, 0.004)


@pytest.mark.parametrize("threshold", [0.0, -1.0, float("nan")])
def test_f_score_rejects_non_positive_threshold(threshold):
    with pytest.raises(ValueError, match="threshold"):
        f_score(np.zeros((1, 3)), np.zeros((1, 3)), threshold)


def test_depth_errors_on_known_values():
    from runtime.metrics import DepthErrors

    errors = DepthErrors()
    pred = np.array([[1.0, 2.0], [3.0, 9.0]])
    gt = np.array([[1.0, 2.5], [0.0, 6.0]])  # one pixel has no measurement
    errors.add(pred, gt)
    s = errors.summary()
    assert s["pixels"] == 3
    np.testing.assert_allclose(s["abs_rel"], (0 + 0.5 / 2.5 + 3 / 6) / 3, rtol=1e-12)
    np.testing.assert_allclose(s["rmse"], np.sqrt((0 + 0.25 + 9) / 3), rtol=1e-12)
    np.testing.assert_allclose(s["mae"], (0 + 0.5 + 3) / 3, rtol=1e-12)
    # ratios 1, 1.25 (not < 1.25) and 1.5: one of three within
    np.testing.assert_allclose(s["delta1"], 1 / 3, rtol=1e-12)
    # depth / predicted: 1, 1.25 and 6 / 9 -> the median 1
    assert s["scale"] == pytest.approx(1.0)


def test_depth_errors_merged_per_scene_equal_one_pooled_pass():
    from runtime.metrics import DepthErrors

    rng = np.random.default_rng(0)
    pairs = [(rng.uniform(0.5, 5.0, (3, 4, 5)), rng.uniform(0.0, 5.0, (3, 4, 5)))
             for _ in range(3)]
    pooled, merged = DepthErrors(), DepthErrors()
    for pred, gt in pairs:
        gt[gt < 1.0] = 0.0  # holes
        pooled.add(pred, gt)
        own = DepthErrors()
        own.add(pred, gt)
        merged.merge(own)
    assert merged.summary() == pytest.approx(pooled.summary(), rel=1e-12)
    ratios = np.concatenate([(g[g > 0] / p[g > 0]) for p, g in pairs])
    assert pooled.summary()["scale"] == pytest.approx(float(np.median(ratios)), rel=1e-6)


def test_depth_errors_refuse_mismatched_shapes_and_report_nothing_when_empty():
    from runtime.metrics import DepthErrors

    errors = DepthErrors()
    assert errors.summary()["abs_rel"] is None
    with pytest.raises(ValueError, match="shape"):
        errors.add(np.zeros((2, 2)), np.zeros((2, 3)))


def test_best_f1_threshold_cuts_below_the_last_true_positive():
    from runtime.metrics import SceneDetections, SceneGroundTruth, best_f1_threshold

    gt = np.array([[0, 0, 0.5, 1, 1, 1, 0], [3, 0, 0.5, 1, 1, 1, 0]], dtype=np.float64)
    far = np.array([10, 10, 0.5, 1, 1, 1, 0], dtype=np.float64)
    # scores 0.9 (TP), 0.8 (FP), 0.7 (TP), 0.2 (FP), 0.1 (FP): best F1 keeps the first three
    boxes = np.stack([gt[0], far, gt[1], far + 1, far + 2])
    pred = SceneDetections(boxes, np.zeros(5, np.int64), np.array([0.9, 0.8, 0.7, 0.2, 0.1]))
    best = best_f1_threshold([pred], [SceneGroundTruth(gt, np.zeros(2, np.int64))])
    assert best["threshold"] == pytest.approx(0.7)
    assert best["precision"] == pytest.approx(2 / 3)
    assert best["recall"] == pytest.approx(1.0)
    assert best["f1"] == pytest.approx(0.8)
    assert best["detections"] == pytest.approx(3.0)


def test_best_f1_threshold_without_any_match_is_zero():
    from runtime.metrics import SceneDetections, SceneGroundTruth, best_f1_threshold

    gt = np.array([[0, 0, 0.5, 1, 1, 1, 0]], dtype=np.float64)
    pred = SceneDetections(gt + [5, 0, 0, 0, 0, 0, 0], np.zeros(1, np.int64), np.array([0.5]))
    best = best_f1_threshold([pred], [SceneGroundTruth(gt, np.zeros(1, np.int64))])
    assert best["threshold"] == 0.0 and best["f1"] == 0.0


def test_evaluate_boxes2d_scores_frames_by_2d_iou():
    from runtime.boxes2d import FrameBoxes
    from runtime.metrics import evaluate_boxes2d

    gt = [(np.array([[0, 0, 10, 10], [20, 20, 30, 30]]), np.array([0, 1])),
          (np.array([[5, 5, 15, 15]]), np.array([0]))]
    perfect = [FrameBoxes(g[0].astype(np.float32), g[1], np.ones(len(g[1]), np.float32))
               for g in gt]
    rep = evaluate_boxes2d(perfect, gt, ["a", "b"], iou_thresholds=(0.5,))
    assert rep.results[0].ap == (1.0, 1.0)
    # a duplicate of frame 0's class-0 box ranks above the second frame's true one: a false
    # positive at precision 1/2 before recall reaches 1; a box in the wrong frame never matches
    dup = [FrameBoxes(np.array([[0, 0, 10, 10], [0, 0, 10, 10]], np.float32), np.array([0, 0]),
                      np.array([0.9, 0.8], np.float32)),
           FrameBoxes(np.array([[5, 5, 15, 15], [20, 20, 30, 30]], np.float32),
                      np.array([0, 1]), np.array([0.7, 0.6], np.float32))]
    rep = evaluate_boxes2d(dup, gt, ["a", "b"], iou_thresholds=(0.5,))
    ap_a, ap_b = rep.results[0].ap
    assert ap_a == pytest.approx((6 * 1.0 + 5 * (2 / 3)) / 11)
    assert ap_b == 0.0  # frame 1 has no class-1 box
    with pytest.raises(ValueError, match="outside"):
        evaluate_boxes2d(perfect, [(gt[0][0], np.array([0, 5])), gt[1]], ["a", "b"])
