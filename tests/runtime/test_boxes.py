"""Tests of runtime.boxes: corners and exact IoU of yaw-rotated boxes (FORMAT.md conventions)."""

import math

import numpy as np
import pytest

from runtime.boxes import box_corners, box_iou_3d, box_iou_3d_pairs, box_iou_bev, validate_boxes

# Exact cases are computed in float64 from a handful of products; 1e-12 leaves rounding room.
EXACT = {"rtol": 0.0, "atol": 1e-12}


def unit_box(x=0.0, y=0.0, z=0.0, dx=1.0, dy=1.0, dz=1.0, yaw=0.0):
    return np.array([[x, y, z, dx, dy, dz, yaw]], dtype=np.float64)


def random_boxes(rng, n, spread=1.0):
    centers = rng.uniform(-spread, spread, (n, 3))
    sizes = rng.uniform(0.2, 2.0, (n, 3))
    yaws = rng.uniform(-np.pi, np.pi, (n, 1))
    return np.concatenate([centers, sizes, yaws], axis=1)


def test_box_corners_of_axis_aligned_box_are_center_plus_half_sizes():
    corners = box_corners(np.array([[1.0, 2.0, 3.0, 2.0, 4.0, 6.0, 0.0]]))
    expected = np.array(
        [
            [2, 4, 0],
            [0, 4, 0],
            [0, 0, 0],
            [2, 0, 0],
            [2, 4, 6],
            [0, 4, 6],
            [0, 0, 6],
            [2, 0, 6],
        ],
        dtype=np.float64,
    )
    assert corners.shape == (1, 8, 3)
    assert corners.dtype == np.float64
    np.testing.assert_allclose(corners[0], expected, **EXACT)


def test_box_corners_rotate_local_x_to_world_y_at_quarter_turn():
    # yaw = +pi/2 is counter-clockwise seen from above: local +x becomes world +y.
    corners = box_corners(np.array([[0.0, 0.0, 0.0, 4.0, 2.0, 2.0, math.pi / 2]]))
    # Corner 0 has box-frame signs (+, +, -): local (2, 1, -1) -> world (-1, 2, -1).
    np.testing.assert_allclose(corners[0, 0], [-1.0, 2.0, -1.0], **EXACT)
    np.testing.assert_allclose(corners[0, :, 0].max() - corners[0, :, 0].min(), 2.0, **EXACT)
    np.testing.assert_allclose(corners[0, :, 1].max() - corners[0, :, 1].min(), 4.0, **EXACT)


def test_box_corners_follow_rz_formula_for_random_boxes():
    rng = np.random.default_rng(1)
    boxes = random_boxes(rng, 20)
    corners = box_corners(boxes)
    signs = np.array(
        [[1, 1, -1], [-1, 1, -1], [-1, -1, -1], [1, -1, -1], [1, 1, 1], [-1, 1, 1], [-1, -1, 1]]
        + [[1, -1, 1]],
        dtype=np.float64,
    )
    for box, box_corner in zip(boxes, corners):
        c, s = math.cos(box[6]), math.sin(box[6])
        rz = np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]])
        expected = box[:3] + (rz @ (signs * box[3:6] / 2).T).T
        np.testing.assert_allclose(box_corner, expected, rtol=0, atol=1e-12)


def test_box_corners_of_no_boxes_is_empty():
    assert box_corners(np.zeros((0, 7))).shape == (0, 8, 3)


@pytest.mark.parametrize("iou", [box_iou_3d, box_iou_bev])
@pytest.mark.parametrize("yaw", [0.0, 0.3, math.pi / 4, -2.0, 7.0])
def test_iou_of_identical_boxes_is_one(iou, yaw):
    box = unit_box(x=0.4, y=-1.2, z=0.7, dx=0.5, dy=1.5, dz=0.8, yaw=yaw)
    np.testing.assert_allclose(iou(box, box), [[1.0]], **EXACT)


@pytest.mark.parametrize("iou", [box_iou_3d, box_iou_bev])
def test_iou_of_disjoint_boxes_is_zero(iou):
    a = unit_box(yaw=0.4)
    b = unit_box(x=3.0, y=-2.0, yaw=1.1)
    np.testing.assert_array_equal(iou(a, b), [[0.0]])


@pytest.mark.parametrize("iou", [box_iou_3d, box_iou_bev])
def test_iou_of_boxes_sharing_a_face_is_zero(iou):
    np.testing.assert_allclose(iou(unit_box(), unit_box(x=1.0)), [[0.0]], **EXACT)


@pytest.mark.parametrize("iou", [box_iou_3d, box_iou_bev])
def test_iou_of_axis_aligned_half_overlap_is_one_third(iou):
    # Unit boxes shifted by half their width: intersection 0.5, union 1.5.
    np.testing.assert_allclose(iou(unit_box(), unit_box(x=0.5)), [[1.0 / 3.0]], **EXACT)


def test_iou_of_45_degree_box_inside_axis_aligned_box_is_area_ratio():
    # A unit square turned 45 degrees has half-diagonal 0.707 < 1: it lies inside the 2x2 square.
    outer = unit_box(dx=2.0, dy=2.0, dz=1.0)
    inner = unit_box(dx=1.0, dy=1.0, dz=1.0, yaw=math.pi / 4)
    np.testing.assert_allclose(box_iou_bev(outer, inner), [[1.0 / 4.0]], **EXACT)
    np.testing.assert_allclose(box_iou_3d(outer, inner), [[1.0 / 4.0]], **EXACT)


def test_iou_of_square_and_its_45_degree_turn_is_regular_octagon_ratio():
    # Two concentric side-2 squares, one turned 45 degrees, intersect in a regular octagon of
    # area 2 a^2 (sqrt(2) - 1) = 8 (sqrt(2) - 1).
    square = unit_box(dx=2.0, dy=2.0, dz=1.0)
    turned = unit_box(dx=2.0, dy=2.0, dz=1.0, yaw=math.pi / 4)
    octagon = 8.0 * (math.sqrt(2.0) - 1.0)
    expected = octagon / (8.0 - octagon)
    np.testing.assert_allclose(box_iou_bev(square, turned), [[expected]], **EXACT)
    np.testing.assert_allclose(box_iou_3d(square, turned), [[expected]], **EXACT)


def test_iou_of_45_degree_box_with_vertices_on_the_outer_edges_is_one_half():
    # Side sqrt(2) turned 45 degrees: its vertices lie exactly on the edges of the 2x2 square.
    outer = unit_box(dx=2.0, dy=2.0)
    inner = unit_box(dx=math.sqrt(2.0), dy=math.sqrt(2.0), yaw=math.pi / 4)
    np.testing.assert_allclose(box_iou_bev(outer, inner), [[0.5]], **EXACT)


@pytest.mark.parametrize("iou", [box_iou_3d, box_iou_bev])
def test_iou_of_disjoint_boxes_with_overlapping_bounding_circles_is_zero(iou):
    # Centres 1.05 apart: the circumscribed circles (radius 0.707) overlap, the squares do not.
    np.testing.assert_array_equal(iou(unit_box(), unit_box(x=1.05)), [[0.0]])
    np.testing.assert_array_equal(iou(unit_box(), unit_box(x=1.05, y=0.3, yaw=0.01)), [[0.0]])


@pytest.mark.parametrize("iou", [box_iou_3d, box_iou_bev])
def test_iou_of_boxes_with_nearly_equal_yaw_is_nearly_one(iou):
    a = unit_box(dx=2.0, dy=0.5, yaw=0.3)
    b = unit_box(dx=2.0, dy=0.5, yaw=0.3 + 1e-9)
    np.testing.assert_allclose(iou(a, b), [[1.0]], rtol=0, atol=1e-8)


def test_iou_3d_of_z_only_partial_overlap_is_interval_ratio():
    # Same footprint, z shifted by a quarter of the height: intersection 0.75, union 1.25.
    a = unit_box(yaw=0.7)
    b = unit_box(z=0.25, yaw=0.7)
    np.testing.assert_allclose(box_iou_3d(a, b), [[0.6]], **EXACT)
    np.testing.assert_allclose(box_iou_bev(a, b), [[1.0]], **EXACT)


def test_iou_3d_of_boxes_disjoint_in_z_is_zero_even_with_same_footprint():
    np.testing.assert_array_equal(box_iou_3d(unit_box(), unit_box(z=1.5)), [[0.0]])


@pytest.mark.parametrize("iou", [box_iou_3d, box_iou_bev])
def test_iou_is_unchanged_by_yaw_plus_pi(iou):
    rng = np.random.default_rng(2)
    a, b = random_boxes(rng, 30), random_boxes(rng, 40)
    flipped = a.copy()
    flipped[:, 6] += np.pi
    np.testing.assert_allclose(iou(flipped, b), iou(a, b), rtol=0, atol=1e-12)


def test_iou_of_box_and_its_extents_swapped_at_quarter_turn_is_one():
    # [dx, dy] at yaw and [dy, dx] at yaw + pi/2 describe the same solid.
    a = unit_box(x=0.3, dx=2.0, dy=0.5, dz=1.0, yaw=0.2)
    b = unit_box(x=0.3, dx=0.5, dy=2.0, dz=1.0, yaw=0.2 + math.pi / 2)
    np.testing.assert_allclose(box_iou_3d(a, b), [[1.0]], **EXACT)


def test_iou_is_symmetric_in_its_arguments():
    rng = np.random.default_rng(3)
    a, b = random_boxes(rng, 25), random_boxes(rng, 35)
    np.testing.assert_allclose(box_iou_3d(a, b), box_iou_3d(b, a).T, rtol=0, atol=1e-12)


def test_iou_is_unchanged_by_translation_far_from_origin():
    rng = np.random.default_rng(4)
    a, b = random_boxes(rng, 25), random_boxes(rng, 25)
    shift = np.array([1.0e4, -3.0e4, 50.0, 0.0, 0.0, 0.0, 0.0])
    # Far from the origin the centres themselves carry ~1e-12 m of rounding.
    np.testing.assert_allclose(box_iou_3d(a + shift, b + shift), box_iou_3d(a, b), atol=1e-9)


def test_iou_bev_matches_shapely_polygon_intersection_on_random_rotated_pairs():
    shapely = pytest.importorskip("shapely")  # test-only reference, from the dev extra
    rng = np.random.default_rng(5)
    n = 500
    a, b = random_boxes(rng, n), random_boxes(rng, n)
    footprint_a, footprint_b = box_corners(a)[:, :4, :2], box_corners(b)[:, :4, :2]
    reference = np.empty(n)
    for i in range(n):
        pa, pb = shapely.Polygon(footprint_a[i]), shapely.Polygon(footprint_b[i])
        reference[i] = pa.intersection(pb).area / pa.union(pb).area
    assert (reference > 0).sum() > n // 4, "the random pairs should mostly overlap"
    ours = np.diagonal(box_iou_bev(a, b))
    np.testing.assert_allclose(ours, reference, rtol=0, atol=1e-9)


def test_iou_3d_matches_shapely_area_times_z_overlap_on_random_rotated_pairs():
    shapely = pytest.importorskip("shapely")
    rng = np.random.default_rng(6)
    n = 200
    a, b = random_boxes(rng, n), random_boxes(rng, n)
    footprint_a, footprint_b = box_corners(a)[:, :4, :2], box_corners(b)[:, :4, :2]
    reference = np.empty(n)
    for i in range(n):
        area = shapely.Polygon(footprint_a[i]).intersection(shapely.Polygon(footprint_b[i])).area
        top = min(a[i, 2] + a[i, 5] / 2, b[i, 2] + b[i, 5] / 2)
        bottom = max(a[i, 2] - a[i, 5] / 2, b[i, 2] - b[i, 5] / 2)
        inter = area * max(0.0, top - bottom)
        reference[i] = inter / (np.prod(a[i, 3:6]) + np.prod(b[i, 3:6]) - inter)
    np.testing.assert_allclose(np.diagonal(box_iou_3d(a, b)), reference, rtol=0, atol=1e-9)


def test_iou_matrix_of_many_boxes_equals_pairwise_calls():
    # Exercises the blocked and candidate-filtered path against one-pair calls.
    rng = np.random.default_rng(7)
    a, b = random_boxes(rng, 300, spread=3.0), random_boxes(rng, 400, spread=3.0)
    full = box_iou_3d(a, b)
    picks = rng.integers(0, [300, 400], size=(50, 2))
    single = [box_iou_3d(a[i : i + 1], b[j : j + 1])[0, 0] for i, j in picks]
    np.testing.assert_allclose(full[picks[:, 0], picks[:, 1]], single, rtol=0, atol=1e-12)


@pytest.mark.parametrize("iou", [box_iou_3d, box_iou_bev])
@pytest.mark.parametrize(("n", "m"), [(0, 0), (0, 3), (4, 0)])
def test_iou_of_empty_inputs_is_empty_matrix(iou, n, m):
    result = iou(np.zeros((n, 7)) + [0, 0, 0, 1, 1, 1, 0], np.zeros((m, 7)) + [0, 0, 0, 1, 1, 1, 0])
    assert result.shape == (n, m)
    assert result.dtype == np.float64


def test_validate_boxes_returns_float64_contiguous_copy_of_integer_input():
    result = validate_boxes([[0, 0, 0, 1, 2, 3, 0]])
    assert result.dtype == np.float64
    assert result.flags.c_contiguous
    np.testing.assert_array_equal(result, [[0, 0, 0, 1, 2, 3, 0]])


@pytest.mark.parametrize(
    ("boxes", "message"),
    [
        (np.zeros((3, 6)), "shape"),
        (np.zeros(7), "shape"),
        (np.zeros((2, 3, 7)), "shape"),
        (np.array([[0, 0, 0, 1, 1, 1, np.nan]]), "NaN or inf"),
        (np.array([[np.inf, 0, 0, 1, 1, 1, 0]]), "NaN or inf"),
        (np.array([[0, 0, 0, 1, 0, 1, 0]]), "positive sizes"),
        (np.array([[0, 0, 0, 1, 1, 1, 0], [0, 0, 0, 1, 1, -2, 0]]), "row 1"),
        ([["a"] * 7], "numeric"),
    ],
)
def test_validate_boxes_rejects_bad_input_naming_the_problem(boxes, message):
    with pytest.raises(ValueError, match=message):
        validate_boxes(boxes)


@pytest.mark.parametrize("function", [box_corners, lambda b: box_iou_3d(b, b)])
def test_box_functions_reject_non_positive_sizes(function):
    with pytest.raises(ValueError, match="positive sizes"):
        function(np.array([[0, 0, 0, 1, 1, 0, 0]], dtype=np.float64))


def adversarial_pairs(rng, n=400):
    """Pairs the slice integration must get right: identical boxes, shifts along a box's own
    axis (parallel, partly collinear edges), quarter turns with swapped extents, axis-aligned
    and 45-degree turns, yaws a hair apart, containment and boxes that only touch."""
    base = random_boxes(rng, n)
    cases = [(base, base.copy())]
    shifted = base.copy()
    shifted[:, 0] += 0.3 * np.cos(base[:, 6])
    shifted[:, 1] += 0.3 * np.sin(base[:, 6])
    cases.append((base, shifted))
    quarter = base.copy()
    quarter[:, 6] += np.pi / 2
    quarter[:, [3, 4]] = base[:, [4, 3]]
    cases.append((base, quarter))
    aligned = base.copy()
    aligned[:, 6] = np.pi / 2 * rng.integers(-4, 5, n)
    cases.append((aligned, random_boxes(rng, n) * [1, 1, 1, 1, 1, 1, 0]))
    cases.append((base, base + [0, 0, 0, 0, 0, 0, np.pi / 4]))
    cases.append((base, base + [0, 0, 0, 0, 0, 0, 1e-13]))
    inside = base.copy()
    inside[:, 3:6] *= 0.5
    cases.append((base, inside))
    touching = base * [0, 0, 0, 1, 1, 1, 0]
    neighbour = touching.copy()
    neighbour[:, 0] = touching[:, 3]  # shares the face x = dx / 2
    cases.append((touching, neighbour))
    return cases


def test_iou_of_pairs_is_the_diagonal_of_the_matrix_on_random_boxes():
    rng = np.random.default_rng(8)
    a, b = random_boxes(rng, 600), random_boxes(rng, 600)
    expected = np.diagonal(box_iou_3d(a, b))
    assert (expected > 0).sum() > 150, "the random pairs should often overlap"
    np.testing.assert_allclose(box_iou_3d_pairs(a, b), expected, **EXACT)
    np.testing.assert_allclose(box_iou_3d_pairs(a, b, clip=True), expected, **EXACT)


def test_iou_of_pairs_by_slices_agrees_with_the_clip_on_adversarial_pairs():
    rng = np.random.default_rng(9)
    for a, b in adversarial_pairs(rng):
        np.testing.assert_allclose(box_iou_3d_pairs(a, b), box_iou_3d_pairs(a, b, clip=True),
                                   **EXACT)
        np.testing.assert_allclose(box_iou_3d_pairs(a, b), box_iou_3d_pairs(b, a), **EXACT)


def test_iou_of_pairs_of_exact_cases():
    a = np.concatenate([unit_box(), unit_box(), unit_box(), unit_box(dx=2.0, dy=2.0)])
    b = np.concatenate([unit_box(), unit_box(x=0.5), unit_box(x=1.0),
                        unit_box(dx=1.0, dy=1.0, yaw=math.pi / 4)])
    np.testing.assert_allclose(box_iou_3d_pairs(a, b), [1.0, 1 / 3, 0.0, 0.25], **EXACT)


def test_iou_of_no_pairs_is_empty_and_mismatched_pairs_are_refused():
    assert box_iou_3d_pairs(np.zeros((0, 7)), np.zeros((0, 7))).shape == (0,)
    with pytest.raises(ValueError, match="as many boxes"):
        box_iou_3d_pairs(unit_box(), np.concatenate([unit_box(), unit_box()]))
