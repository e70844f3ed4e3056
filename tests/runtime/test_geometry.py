"""Point geometry glue: normals and viewing directions, the canonical yaw, the backbone frame."""

from __future__ import annotations

import numpy as np
import pytest

from runtime.boxes import box_corners, move_boxes, rotation_z
from runtime.geometry import (
    CANONICAL_YAW_STEP,
    CENTROID_CELL,
    canonical_yaw,
    centroid_offsets,
    frame_yaw,
    least_eigenvectors,
    point_geometry,
    rotate_geometry,
)
from runtime.glue import GlueParams, RawDetections, backbone_frame, detections_to_world
from runtime.reference import centroid_offsets_reference
from runtime.sampling import knn_graph


def _params(**kw) -> GlueParams:
    base = dict(image_size=(64, 48), feature_stride=4, point_sampling="scatter",
                min_spacing=0.04, max_points=4000, grid_spacing=0.16, multiview=True,
                surface_filter=True, knn_k=8, voxel_size=0.04, unet_levels=3,
                num_proposals=16, vote_radius=0.3, vote_nsample=8, nms_iou=0.25,
                score_threshold=0.05, max_detections=16, point_geometry=True,
                canonical_yaw=True)
    base.update(kw)
    return GlueParams(**base)


def _room(rng: np.random.Generator, yaw: float) -> tuple[np.ndarray, np.ndarray]:
    """Points on two walls and a floor of a room turned by ``yaw``, seen from one camera."""
    u = rng.uniform(0, 3, 600)
    h = rng.uniform(0, 2.5, 600)
    walls = np.concatenate([np.stack([u[:300], np.zeros(300), h[:300]], 1),
                            np.stack([np.zeros(300), u[300:], h[300:]], 1)])
    floor = np.stack([rng.uniform(0, 3, 400), rng.uniform(0, 3, 400), np.zeros(400)], 1)
    pts = np.concatenate([walls, floor]) @ rotation_z(yaw)[:3, :3].T
    pose = np.eye(4)
    pose[:3, 3] = rotation_z(yaw)[:3, :3] @ np.array([2.0, 2.0, 1.5])
    return pts.astype(np.float32), pose[None]


def _six(m: np.ndarray) -> np.ndarray:
    return np.stack([m[:, 0, 0], m[:, 1, 1], m[:, 2, 2], m[:, 0, 1], m[:, 0, 2], m[:, 1, 2]], 1)


def test_least_eigenvectors_match_eigh_also_where_they_are_ill_conditioned():
    rng = np.random.default_rng(3)
    spread = rng.normal(size=(500, 16, 3)) * rng.uniform(0.001, 1.0, (500, 1, 3))
    rot = np.linalg.qr(rng.normal(size=(500, 3, 3)))[0]
    pts = spread @ rot
    mats = [np.einsum("pki,pkj->pij", pts, pts)]
    line = rng.normal(size=(50, 16, 1)) * rng.normal(size=(50, 1, 3))  # two zero eigenvalues
    mats.append(np.einsum("pki,pkj->pij", line, line))
    mats.append(np.tile(np.eye(3) * 2.0, (5, 1, 1)))  # isotropic: three equal eigenvalues
    mats.append(np.zeros((3, 3, 3)))
    mats.append(np.tile(np.diag([1.0, 1.0, 0.2]), (4, 1, 1)))  # the two largest equal
    m = np.concatenate(mats)
    want = np.linalg.eigh(m)[1][:, :, 0]
    got = least_eigenvectors(_six(m))
    sign = np.where((want * got).sum(1) < 0, -1.0, 1.0)
    np.testing.assert_allclose(got * sign[:, None], want, atol=1e-9)
    np.testing.assert_allclose(np.linalg.norm(got, axis=1), 1.0, atol=1e-12)
    lam = np.linalg.eigvalsh(m)[:, 0]
    residual = np.einsum("pij,pj->pi", m, got) - lam[:, None] * got
    assert np.abs(residual).max() < 1e-9 * max(1.0, np.abs(m).max())


def test_normals_of_a_plane_face_the_camera():
    rng = np.random.default_rng(0)
    pts = np.stack([rng.uniform(0, 1, 200), rng.uniform(0, 1, 200), np.zeros(200)], 1)
    pose = np.eye(4)
    pose[:3, 3] = [0.5, 0.5, 2.0]
    g = point_geometry(pts, np.zeros(200, np.int32), pose[None], knn_graph(pts, 8))
    np.testing.assert_allclose(g[:, :3], np.tile([0, 0, 1], (200, 1)), atol=1e-5)
    np.testing.assert_allclose(np.linalg.norm(g[:, 3:], axis=1), 1.0, atol=1e-5)
    assert (g[:, 5] > 0).all()  # the camera is above


def test_geometry_turns_with_the_world():
    rng = np.random.default_rng(1)
    pts, pose = _room(rng, 0.0)
    frame = np.zeros(len(pts), np.int32)
    g0 = point_geometry(pts, frame, pose, knn_graph(pts, 8))
    R = rotation_z(0.7)
    g1 = point_geometry(pts @ R[:3, :3].T, frame, R @ pose, knn_graph(pts, 8))
    np.testing.assert_allclose(g1, rotate_geometry(g0, R[:3, :3]), atol=1e-4)


def test_geometry_of_no_points_and_of_duplicates():
    assert point_geometry(np.zeros((0, 3)), np.zeros(0), np.eye(4)[None],
                          np.zeros((0, 8), np.int64)).shape == (0, 6)
    pts = np.zeros((5, 3))
    g = point_geometry(pts, np.zeros(5, np.int32), np.eye(4)[None] + 0, knn_graph(pts, 4))
    np.testing.assert_array_equal(g[:, :3], 0.0)  # no plane: no normal


@pytest.mark.parametrize("yaw", [0.0, 0.3, -0.6, 1.2, 2.9, -3.0])
def test_canonical_yaw_follows_the_room_modulo_a_quarter_turn(yaw):
    rng = np.random.default_rng(2)
    pts, pose = _room(rng, yaw)
    g = point_geometry(pts, np.zeros(len(pts), np.int32), pose, knn_graph(pts, 8))
    got = canonical_yaw(g)
    assert -np.pi / 4 < got <= np.pi / 4
    d = np.remainder(got - yaw + np.pi / 4, np.pi / 2) - np.pi / 4
    assert abs(d) < 0.02, (yaw, got)


def test_canonical_yaw_without_vertical_surfaces_is_zero():
    g = np.zeros((10, 6), np.float32)
    g[:, 2] = 1.0
    assert canonical_yaw(g) == 0.0
    assert canonical_yaw(np.zeros((0, 6))) == 0.0


def test_the_same_room_turned_gives_the_same_backbone_points():
    rng = np.random.default_rng(3)
    pts, pose = _room(rng, 0.2)
    frame = np.zeros(len(pts), np.int32)
    knn = knn_graph(pts, 8)
    a = backbone_frame(pts, point_geometry(pts, frame, pose, knn), _params())
    R = rotation_z(np.radians(63.0))  # whole degrees: the frame yaw's grid turns with it
    pts2 = (pts @ R[:3, :3].T).astype(np.float32)
    b = backbone_frame(pts2, point_geometry(pts2, frame, R @ pose, knn), _params())
    # equal up to a quarter turn: compare the sets of points turned by the nearest k pi/2
    best = min(np.abs(a.points @ rotation_z(k * np.pi / 2)[:3, :3].T - b.points).max()
               for k in range(4))
    assert best < 1e-3


def test_detections_come_back_to_the_world():
    rng = np.random.default_rng(4)
    pts, pose = _room(rng, 0.4)
    g = point_geometry(pts, np.zeros(len(pts), np.int32), pose, knn_graph(pts, 8))
    fr = backbone_frame(pts, g, _params())
    world = np.array([[1.0, 2.0, 0.5, 1.0, 0.5, 1.0, 0.3]])
    local = move_boxes(world, fr.motion)
    det = RawDetections(boxes=local, labels=np.zeros(1, np.int64), scores=np.ones(1, np.float32),
                        class_probs=np.ones((1, 1), np.float32), proposal=np.zeros(1, np.int64))
    back = detections_to_world(det, fr).boxes
    np.testing.assert_allclose(box_corners(back), box_corners(world), atol=1e-9)


def test_no_canonical_frame_leaves_the_world_alone():
    pts = np.random.default_rng(5).uniform(0, 1, (20, 3)).astype(np.float32)
    fr = backbone_frame(pts, None, _params(canonical_yaw=False, point_geometry=False))
    np.testing.assert_array_equal(fr.motion, np.eye(4))
    np.testing.assert_array_equal(fr.points, pts)


def test_canonical_yaw_needs_the_geometry():
    cfg = {f: getattr(_params(), f) for f in _params().__dataclass_fields__}
    cfg.update(unet_channels=(8, 8, 8), point_geometry=False)
    cfg.pop("unet_levels")
    with pytest.raises(ValueError, match="canonical_yaw needs point_geometry"):
        GlueParams.from_config(cfg)


def test_move_boxes_carries_corners_under_a_mirror():
    boxes = np.array([[1.0, 0.5, 0.3, 0.8, 0.4, 0.6, 0.9], [-2.0, 1.0, 0.2, 1.0, 1.0, 0.4, 4.0]])
    M = rotation_z(0.8)
    M[:, 1] *= -1.0  # mirror y, then turn
    M[:3, 3] = [0.2, -0.4, 0.0]
    moved = box_corners(move_boxes(boxes, M))
    want = box_corners(boxes) @ M[:3, :3].T + M[:3, 3]
    for a, b in zip(moved, want):  # same corner sets (the order may differ under a mirror)
        d = np.linalg.norm(a[:, None] - b[None], axis=2)
        assert d.min(axis=1).max() < 1e-9


def _centroid_brute(points, radii, cell=CENTROID_CELL):
    p = np.asarray(points, np.float64)
    idx = np.floor((p - p.min(axis=0)) / cell).astype(np.int64)
    out = []
    for r in radii:
        k = max(1, int(round(r / cell)))
        rows = []
        for i in range(len(p)):
            inside = np.all(np.abs(idx - idx[i]) <= k, axis=1)
            rows.append((p[inside].mean(axis=0) - p[i]) / r)
        out.append(np.array(rows))
    return np.concatenate(out, axis=1)


def test_centroid_offsets_equal_the_brute_force_cube_means():
    rng = np.random.default_rng(9)
    pts = np.concatenate([rng.uniform(0, 3, (300, 3)), rng.normal(1.0, 0.1, (100, 3))])
    got = centroid_offsets(pts, (0.25, 0.6))
    assert got.shape == (400, 6) and got.dtype == np.float32
    np.testing.assert_allclose(got, _centroid_brute(pts, (0.25, 0.6)), atol=2e-5)


def test_compiled_centroid_offsets_equal_the_numpy_formulation_bit_for_bit():
    rng = np.random.default_rng(11)
    for trial in range(12):
        n = int(rng.integers(1, 2500))
        pts = rng.normal(0, float(rng.uniform(0.2, 3.0)), (n, 3)) + rng.uniform(-50, 50, 3)
        pts = pts.astype(np.float32)
        radii = tuple(float(r) for r in rng.uniform(0.04, 1.5, int(rng.integers(1, 4))))
        np.testing.assert_array_equal(centroid_offsets(pts, radii),
                                      centroid_offsets_reference(pts, radii))


def test_centroid_offsets_point_to_the_mass_and_handle_edge_cases():
    # a dense blob and one point 0.3 m to its +x side: that point's offset points back (-x)
    blob = np.random.default_rng(10).normal(0.0, 0.05, (200, 3))
    pts = np.concatenate([blob, [[0.3, 0.0, 0.0]]])
    off = centroid_offsets(pts, (0.5,))
    assert off[-1, 0] < -0.4 and abs(off[-1, 1]) < 0.1
    # a lone point is its own centroid; no points or no radii give empty channels
    np.testing.assert_array_equal(centroid_offsets(np.zeros((1, 3)), (0.5,)), np.zeros((1, 3)))
    assert centroid_offsets(np.zeros((0, 3)), (0.5,)).shape == (0, 3)
    assert centroid_offsets(pts, ()).shape == (201, 0)


def test_backbone_frame_appends_centroids_after_the_geometry():
    rng = np.random.default_rng(11)
    pts, pose = _room(rng, 0.3)
    g = point_geometry(pts, np.zeros(len(pts), np.int32), pose, knn_graph(pts, 8))
    plain = backbone_frame(pts, g, _params())
    fr = backbone_frame(pts, g, _params(centroid_radii=(0.3, 0.8)))
    assert plain.centroids is None
    np.testing.assert_array_equal(fr.points, plain.points)
    np.testing.assert_allclose(fr.centroids, centroid_offsets(fr.points, (0.3, 0.8)))
    feats = rng.normal(size=(len(pts), 4)).astype(np.float32)
    x = fr.features(feats)
    assert x.shape == (len(pts), 4 + 6 + 6)
    np.testing.assert_array_equal(x[:, :4], feats)
    np.testing.assert_array_equal(x[:, 4:10], fr.geometry)
    np.testing.assert_array_equal(x[:, 10:], fr.centroids)
    # without a canonical frame (nor geometry) the offsets are computed in the world
    world = backbone_frame(pts, None, _params(canonical_yaw=False, point_geometry=False,
                                              centroid_radii=(0.3,)))
    np.testing.assert_allclose(world.features(feats)[:, 4:], centroid_offsets(pts, (0.3,)))


def test_centroid_radii_are_validated():
    cfg = {f: getattr(_params(), f) for f in _params().__dataclass_fields__}
    cfg.update(unet_channels=(8, 8, 8))
    cfg.pop("unet_levels")
    cfg.pop("centroid_radii")
    assert GlueParams.from_config(cfg).centroid_radii == ()
    assert GlueParams.from_config({**cfg, "centroid_radii": [0.25, 1]}).centroid_radii == (
        0.25, 1.0)
    for bad in ([0.0], [-1.0], [True], "0.5", [0.5, "x"], 0.5):
        with pytest.raises(ValueError, match="centroid_radii"):
            GlueParams.from_config({**cfg, "centroid_radii": bad})


def test_frame_yaw_is_the_canonical_yaw_on_its_grid():
    rng = np.random.default_rng(6)
    for yaw in (0.0, 0.3, -0.6, 1.2):
        pts, pose = _room(rng, yaw)
        g = point_geometry(pts, np.zeros(len(pts), np.int32), pose, knn_graph(pts, 8))
        got = frame_yaw(g)
        steps = got / CANONICAL_YAW_STEP
        assert abs(steps - round(steps)) < 1e-9
        assert abs(got - canonical_yaw(g)) <= CANONICAL_YAW_STEP / 2 + 1e-9
        assert -np.pi / 4 < got <= np.pi / 4


def test_frame_yaw_ignores_a_tiny_change_of_the_normals():
    # the backends' normals differ by ~1e-7 and a few swapped neighbours; the canonical yaw
    # moves by thousandths of a degree, the frame must not move at all
    rng = np.random.default_rng(7)
    pts, pose = _room(rng, 0.25)
    g = point_geometry(pts, np.zeros(len(pts), np.int32), pose, knn_graph(pts, 8))
    g2 = g.copy()
    g2[:, :3] += rng.normal(0, 1e-6, (len(g), 3))
    jump = rng.normal(0, 1, (3, 3))
    g2[:3, :3] = jump / np.linalg.norm(jump, axis=1, keepdims=True)  # a few normals jump
    assert canonical_yaw(g2) != canonical_yaw(g)
    assert frame_yaw(g2) == frame_yaw(g)
    a = backbone_frame(pts, g, _params())
    b = backbone_frame(pts, g2, _params())
    np.testing.assert_array_equal(a.motion, b.motion)
    np.testing.assert_array_equal(a.points, b.points)


def test_frame_yaw_folds_both_ends_of_its_range_onto_one_frame():
    def wall(angle):
        g = np.zeros((4, 6))
        g[:, 0], g[:, 1] = np.cos(angle), np.sin(angle)
        return g

    assert frame_yaw(wall(np.pi / 4 - 1e-4)) == frame_yaw(wall(-np.pi / 4 + 1e-4))
    assert frame_yaw(wall(np.pi / 4 - 1e-4)) == pytest.approx(np.pi / 4)


def test_neighbour_scatter_equals_the_gathered_scatter_matrices():
    from runtime.geometry import neighbour_scatter, scatter_matrices
    from runtime.sampling import knn_graph

    pts = np.random.default_rng(4).random((700, 3)) * np.array([5.0, 4.0, 2.5])
    knn = knn_graph(pts, 16)

    def gathered(p):
        nbr = p[knn]
        return scatter_matrices(nbr - nbr.mean(axis=1, keepdims=True))

    np.testing.assert_allclose(neighbour_scatter(pts, knn), gathered(pts), rtol=1e-12,
                               atol=1e-15)
    p32 = pts.astype(np.float32).astype(np.float64)  # the pipeline's points: exact sums
    np.testing.assert_array_equal(neighbour_scatter(p32, knn), gathered(p32))
