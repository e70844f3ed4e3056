"""Tests of runtime.nms.rotated_nms_3d: greedy, class-aware NMS by exact 3D IoU, held equal to
the textbook reference and to the blocked NMS it replaced (runtime.reference)."""

import numpy as np
import pytest

from runtime.nms import merge_passes, rotated_nms_3d
from runtime.reference import nms_blocked_reference, nms_reference


def boxes_at(xs, yaw=0.0):
    """Unit cubes centred at (x, 0, 0)."""
    return np.array([[x, 0.0, 0.0, 1.0, 1.0, 1.0, yaw] for x in xs], dtype=np.float64)


def test_nms_suppresses_overlapping_box_of_same_class_and_keeps_the_higher_score():
    # Boxes 0 and 1 overlap with IoU 0.9 / 1.1 = 0.818; box 2 is far away.
    boxes = boxes_at([0.0, 0.1, 5.0])
    keep = rotated_nms_3d(boxes, np.array([0.6, 0.9, 0.5]), np.array([2, 2, 2]), 0.25)
    np.testing.assert_array_equal(keep, [1, 2])
    assert keep.dtype == np.int64


def test_nms_keeps_overlapping_boxes_of_different_classes():
    boxes = boxes_at([0.0, 0.1])
    keep = rotated_nms_3d(boxes, np.array([0.9, 0.8]), np.array([0, 1]), 0.25)
    np.testing.assert_array_equal(keep, [0, 1])


def test_nms_without_labels_suppresses_across_classes():
    boxes = boxes_at([0.0, 0.1])
    keep = rotated_nms_3d(boxes, np.array([0.8, 0.9]), None, 0.25)
    np.testing.assert_array_equal(keep, [1])


def test_nms_keeps_all_disjoint_boxes_in_descending_score():
    boxes = boxes_at([0.0, 2.0, 4.0, 6.0])
    keep = rotated_nms_3d(boxes, np.array([0.1, 0.7, 0.4, 0.9]), np.array([0, 0, 0, 0]), 0.01)
    np.testing.assert_array_equal(keep, [3, 1, 2, 0])


def test_nms_is_greedy_so_a_suppressed_box_does_not_suppress_others():
    # 0 overlaps 1 (IoU 1/3) and 1 overlaps 2 (IoU 1/3), but 0 and 2 only touch: 0 removes 1,
    # so 2 survives.
    boxes = boxes_at([0.0, 0.5, 1.0])
    keep = rotated_nms_3d(boxes, np.array([0.9, 0.8, 0.7]), None, 0.25)
    np.testing.assert_array_equal(keep, [0, 2])


def test_nms_suppresses_only_above_the_threshold():
    # Half-overlapping unit cubes have IoU 1/3.
    boxes = boxes_at([0.0, 0.5])
    scores = np.array([0.9, 0.8])
    np.testing.assert_array_equal(rotated_nms_3d(boxes, scores, None, 0.3), [0])
    np.testing.assert_array_equal(rotated_nms_3d(boxes, scores, None, 0.4), [0, 1])


def test_nms_with_zero_threshold_suppresses_any_overlap_but_not_touching():
    boxes = boxes_at([0.0, 0.99, 1.99])  # 0-1 and 1-2 overlap slightly; 0-2 are disjoint
    keep = rotated_nms_3d(boxes, np.array([0.9, 0.8, 0.7]), None, 0.0)
    np.testing.assert_array_equal(keep, [0, 2])


def test_nms_uses_rotated_iou():
    # A 45-degree cube inside an axis-aligned 2x2x1 box has IoU 1/4: suppressed at 0.2, not 0.3.
    boxes = np.array([[0, 0, 0, 2, 2, 1, 0.0], [0, 0, 0, 1, 1, 1, np.pi / 4]], dtype=np.float64)
    scores = np.array([0.9, 0.8])
    np.testing.assert_array_equal(rotated_nms_3d(boxes, scores, None, 0.2), [0])
    np.testing.assert_array_equal(rotated_nms_3d(boxes, scores, None, 0.3), [0, 1])


def test_nms_breaks_score_ties_by_lower_index():
    boxes = boxes_at([0.0, 0.0])
    np.testing.assert_array_equal(rotated_nms_3d(boxes, np.array([0.5, 0.5]), None, 0.5), [0])


def test_nms_of_no_boxes_is_empty_int64():
    keep = rotated_nms_3d(np.zeros((0, 7)), np.zeros(0), np.zeros(0, dtype=np.int64), 0.25)
    assert keep.shape == (0,)
    assert keep.dtype == np.int64


@pytest.mark.parametrize("with_labels", [True, False])
def test_nms_matches_one_at_a_time_reference_on_random_boxes(with_labels):
    rng = np.random.default_rng(11)
    n = 300
    boxes = np.concatenate(
        [
            rng.uniform(-2.0, 2.0, (n, 2)),
            rng.uniform(0.0, 1.0, (n, 1)),
            rng.uniform(0.3, 1.5, (n, 3)),
            rng.uniform(-np.pi, np.pi, (n, 1)),
        ],
        axis=1,
    )
    scores = rng.uniform(0.0, 1.0, n)
    labels = rng.integers(0, 3, n) if with_labels else np.zeros(n, dtype=np.int64)
    keep = rotated_nms_3d(boxes, scores, labels if with_labels else None, 0.1)
    np.testing.assert_array_equal(keep, nms_reference(boxes, scores, labels, 0.1))


@pytest.mark.parametrize(
    ("scores", "labels", "threshold", "message"),
    [
        (np.array([0.5]), None, 0.25, "scores must have shape"),
        (np.array([0.5, np.nan]), None, 0.25, "finite"),
        (np.array([0.5, 0.4]), np.array([0]), 0.25, "labels must have shape"),
        (np.array([0.5, 0.4]), np.array([0.0, 1.0]), 0.25, "integers"),
        (np.array([0.5, 0.4]), None, 1.5, "iou_threshold"),
        (np.array([0.5, 0.4]), None, float("nan"), "iou_threshold"),
    ],
)
def test_nms_rejects_bad_input_naming_the_problem(scores, labels, threshold, message):
    with pytest.raises(ValueError, match=message):
        rotated_nms_3d(boxes_at([0.0, 3.0]), scores, labels, threshold)


def test_nms_rejects_negative_max_keep():
    with pytest.raises(ValueError, match="max_keep"):
        rotated_nms_3d(boxes_at([0.0]), np.array([0.5]), None, 0.25, max_keep=-1)


def test_nms_rejects_invalid_boxes():
    with pytest.raises(ValueError, match="shape"):
        rotated_nms_3d(np.zeros((2, 6)), np.zeros(2), None, 0.25)


def crowded_proposals(rng, n, objects=12, labels=4):
    """Proposals the way a vote head makes them: a cloud of jittered boxes around each of a
    few objects (so most pairs of a cloud overlap), a random label per proposal, scores with
    ties, and some exact duplicates."""
    centre = np.concatenate([rng.uniform(-3, 3, (objects, 2)), rng.uniform(0, 1, (objects, 1)),
                             rng.uniform(0.3, 2.0, (objects, 3)),
                             rng.uniform(-np.pi, np.pi, (objects, 1))], axis=1)
    owner = rng.integers(0, objects, n)
    boxes = centre[owner].copy()
    boxes[:, :3] += rng.normal(0, 0.1, (n, 3))
    boxes[:, 3:6] *= rng.uniform(0.8, 1.25, (n, 3))
    boxes[:, 6] += rng.normal(0, 0.2, n)
    dup = rng.choice(n, n // 10, replace=False)
    boxes[dup] = boxes[rng.choice(n, n // 10)]
    scores = np.round(rng.uniform(0, 1, n), 2)  # many equal scores
    return boxes, scores, rng.integers(0, labels, n)


@pytest.mark.parametrize("threshold", [0.0, 0.1, 0.25, 0.5, 0.9, 1.0])
@pytest.mark.parametrize("seed", [0, 1, 2])
def test_nms_keeps_what_the_blocked_nms_it_replaced_kept_on_crowded_proposals(seed, threshold):
    rng = np.random.default_rng(seed)
    boxes, scores, labels = crowded_proposals(rng, 700)
    expected = nms_blocked_reference(boxes, scores, labels, threshold)
    np.testing.assert_array_equal(rotated_nms_3d(boxes, scores, labels, threshold), expected)
    for limit in (0, 1, 17, 128, 10_000):
        np.testing.assert_array_equal(
            rotated_nms_3d(boxes, scores, labels, threshold, max_keep=limit), expected[:limit])
    np.testing.assert_array_equal(rotated_nms_3d(boxes, scores, None, threshold),
                                  nms_blocked_reference(boxes, scores, None, threshold))


@pytest.mark.parametrize("threshold", [0.0, 0.25, 0.7])
def test_nms_matches_one_at_a_time_reference_on_crowded_proposals(threshold):
    rng = np.random.default_rng(3)
    boxes, scores, labels = crowded_proposals(rng, 300, objects=5, labels=2)
    np.testing.assert_array_equal(rotated_nms_3d(boxes, scores, labels, threshold),
                                  nms_reference(boxes, scores, labels, threshold))


@pytest.mark.parametrize("threshold", [0.0, 0.5, 1.0])
def test_nms_of_identical_boxes_keeps_the_first_of_each_label(threshold):
    boxes = np.repeat(np.array([[0.3, -0.2, 0.5, 0.6, 1.2, 0.9, 0.4]]), 9, axis=0)
    scores = np.full(9, 0.5)
    labels = np.array([0, 1, 0, 1, 2, 0, 2, 1, 0])
    keep = rotated_nms_3d(boxes, scores, labels, threshold)
    # IoU 1 is not greater than a threshold of 1: nothing is suppressed then
    expected = np.arange(9) if threshold == 1.0 else np.array([0, 1, 4])
    np.testing.assert_array_equal(keep, expected)
    np.testing.assert_array_equal(keep, nms_blocked_reference(boxes, scores, labels, threshold))


def test_nms_of_a_single_box_keeps_it():
    keep = rotated_nms_3d(boxes_at([2.0]), np.array([0.1]), np.array([3]), 0.25)
    np.testing.assert_array_equal(keep, [0])
    np.testing.assert_array_equal(rotated_nms_3d(boxes_at([2.0]), [0.1], None, 0.25, 0), [])


def test_nms_decides_an_iou_on_the_threshold_as_the_exact_iou_does():
    # Unit cubes 0.6 apart have IoU 0.4 / 1.6 = 0.25 up to rounding, and 0.5 apart 1/3:
    # whatever box_iou_3d makes of them decides, as it did before.
    for gap, threshold in ((0.6, 0.25), (0.5, 1 / 3), (0.75, 0.25 / 1.75)):
        boxes = boxes_at([0.0, gap])
        scores = np.array([0.9, 0.8])
        np.testing.assert_array_equal(rotated_nms_3d(boxes, scores, None, threshold),
                                      nms_reference(boxes, scores, None, threshold))


def test_nms_with_more_boxes_than_a_block_suppresses_across_blocks():
    # 400 copies of one box with falling scores and one far away: block 1's first box
    # suppresses every copy in the later blocks.
    boxes = np.concatenate([boxes_at([0.0] * 400), boxes_at([9.0])])
    scores = np.linspace(1.0, 0.1, 401)
    np.testing.assert_array_equal(rotated_nms_3d(boxes, scores, None, 0.5), [0, 400])


def test_merge_passes_averages_each_objects_scores_over_the_passes_and_fuses_its_centre():
    # pass 0 sees objects A (x=0) and B (x=5); pass 1 sees A shifted by 0.2 m and, twice, C
    boxes = np.concatenate([boxes_at([0.0, 5.0]), boxes_at([0.2, 10.0, 10.1])])
    scores = np.array([0.8, 0.6, 0.4, 0.5, 0.3])
    labels = np.zeros(5, np.int64)
    passes = np.array([0, 0, 1, 1, 1])
    heads, merged, merged_scores = merge_passes(boxes, scores, labels, passes, 2, 0.25)
    np.testing.assert_array_equal(heads, [0, 1, 3])  # A, B, C by merged score
    np.testing.assert_allclose(merged_scores, [0.6, 0.3, 0.25])  # C's second box: same pass
    np.testing.assert_allclose(merged[0, :3], [(0.8 * 0.0 + 0.4 * 0.2) / 1.2, 0.0, 0.0])
    np.testing.assert_array_equal(merged[1:], boxes[[1, 3]])  # one member: its own box
    np.testing.assert_array_equal(merged[:, 3:], boxes[heads, 3:])  # size, yaw: the head's


def test_merge_passes_keeps_labels_apart_and_one_pass_is_the_nms_with_its_scores():
    boxes = boxes_at([0.0, 0.1, 3.0])
    scores = np.array([0.9, 0.7, 0.5])
    heads, _, merged_scores = merge_passes(boxes, scores, np.array([0, 1, 0]),
                                           np.zeros(3, np.int64), 1, 0.25)
    np.testing.assert_array_equal(heads, [0, 1, 2])
    np.testing.assert_allclose(merged_scores, scores)
    rng = np.random.default_rng(3)
    crowd = np.column_stack([rng.uniform(0, 3, (60, 3)), rng.uniform(0.3, 1.0, (60, 3)),
                             rng.uniform(-np.pi, np.pi, 60)])
    crowd_scores = rng.uniform(0.1, 1.0, 60)
    crowd_labels = rng.integers(0, 3, 60)
    heads, _, merged_scores = merge_passes(crowd, crowd_scores, crowd_labels,
                                           np.zeros(60, np.int64), 1, 0.25)
    np.testing.assert_array_equal(heads, rotated_nms_3d(crowd, crowd_scores, crowd_labels, 0.25))
    np.testing.assert_allclose(merged_scores, crowd_scores[heads])


def test_merge_passes_of_nothing_and_bad_input():
    heads, merged, merged_scores = merge_passes(np.zeros((0, 7)), [], [], [], 3, 0.25)
    assert heads.shape == (0,) and merged.shape == (0, 7) and merged_scores.shape == (0,)
    boxes = boxes_at([0.0, 1.0])
    for kwargs, message in (({"passes": [0, 2]}, r"passes must be integers in \[0, 2\)"),
                            ({"n_passes": 0}, "n_passes must be an integer >= 1"),
                            ({"scores": [0.5, -0.1]}, "scores must be finite and >= 0"),
                            ({"labels": [0]}, "one value per box"),
                            ({"iou_threshold": 1.0}, r"iou_threshold must lie in \[0, 1\)")):
        args = {"boxes": boxes, "scores": [0.5, 0.4], "labels": [0, 0], "passes": [0, 1],
                "n_passes": 2, "iou_threshold": 0.25, **kwargs}
        with pytest.raises(ValueError, match=message):
            merge_passes(**args)
