"""Points scattering: box pixels on an f*r/d grid, r-apart across frames, P <= p_max."""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy.spatial import cKDTree

from runtime.reference import back_project_reference, dedup_reference, frame_mask_reference
from runtime.scatter import (
    ScatteredPoints,
    _back_project,
    dedup_across_frames,
    scatter_frame,
    scatter_points,
    stable_draw,
)

H, W = 30, 40
K = np.array([[50.0, 0.0, 20.0], [0.0, 50.0, 15.0], [0.0, 0.0, 1.0]])


def _look(centre, yaw, pitch=-0.2):
    """Camera-to-world pose (OpenCV camera) at ``centre`` looking at heading ``yaw`` (rad)."""
    f = np.array(
        [math.cos(yaw) * math.cos(pitch), math.sin(yaw) * math.cos(pitch), math.sin(pitch)]
    )
    right = np.cross(f, [0.0, 0.0, 1.0])
    right /= np.linalg.norm(right)
    down = np.cross(f, right)
    T = np.eye(4)
    T[:3, 0], T[:3, 1], T[:3, 2], T[:3, 3] = right, down, f, centre
    return T


def _room_depth(T, K, h, w, lo=(0.0, 0.0, 0.0), hi=(6.0, 6.0, 3.0)):
    """z-depth (h, w) float32 of the inside of an axis-aligned box room, seen from pose T."""
    vs, us = np.mgrid[0:h, 0:w]
    uv1 = np.stack([us + 0.5, vs + 0.5, np.ones((h, w))], axis=-1).reshape(-1, 3)
    rays = uv1 @ np.linalg.inv(K).T @ T[:3, :3].T  # world direction per unit z-depth
    with np.errstate(divide="ignore"):
        t1 = (np.asarray(lo) - T[:3, 3]) / rays
        t2 = (np.asarray(hi) - T[:3, 3]) / rays
    return np.maximum(t1, t2).min(axis=1).reshape(h, w).astype(np.float32)


def _room_scene(n, h=H, w=W, seed=0):
    rng = np.random.default_rng(seed)
    poses, depths = [], []
    for i in range(n):
        c = np.array([3 + 1.5 * math.cos(0.3 * i), 3 + 1.5 * math.sin(0.3 * i), 1.5])
        T = _look(c + rng.normal(0, 0.05, 3), 0.5 * i + rng.normal(0, 0.1))
        poses.append(T)
        depths.append(_room_depth(T, K, h, w))
    return np.stack(depths), np.repeat(K[None], n, axis=0), np.stack(poses)


def _project(points, K, T):
    """World points -> (u, v) continuous pixel coordinates and z-depth in camera T."""
    Tcw = np.linalg.inv(T)
    cam = points.astype(np.float64) @ Tcw[:3, :3].T + Tcw[:3, 3]
    uvw = cam @ K.T
    return uvw[:, :2] / uvw[:, 2:], cam[:, 2]


def test_scatter_frame_back_projects_pixel_centres():
    depths, Ks, poses = _room_scene(1)
    pts, pix = scatter_frame(depths[0], Ks[0], poses[0], None, r=0.04)
    assert pts.dtype == np.float32 and pix.dtype == np.float32
    assert pts.shape[1] == 3 and pix.shape == (pts.shape[0], 2)
    np.testing.assert_array_equal(pix % 1.0, 0.5)  # pixel centres, integer + 0.5
    uv, z = _project(pts, K, poses[0])
    np.testing.assert_allclose(uv, pix, atol=1e-3)
    u, v = pix[:, 0].astype(int), pix[:, 1].astype(int)
    np.testing.assert_allclose(z, depths[0][v, u], rtol=1e-5)


def test_back_projection_is_the_reference_matrix_products_bit_for_bit():
    rng = np.random.default_rng(7)
    depths = rng.uniform(0.3, 6.0, (5, H, W)).astype(np.float32)
    Ks = np.repeat(K[None], 5, axis=0) * rng.uniform(0.8, 1.25, (5, 1, 1))
    Ks[:, 2] = [0.0, 0.0, 1.0]
    poses = np.stack([_look(rng.uniform(1, 5, 3), 0.7 * f, -0.1 * f) for f in range(5)])
    masks = rng.random((5, H, W)) < 0.3
    masks[2] = False  # a frame with no pixel
    pts, pix, frame = _back_project(depths, Ks, poses, masks)
    want = [back_project_reference(depths[f], Ks[f], poses[f], masks[f]) for f in range(5)]
    np.testing.assert_array_equal(pts, np.concatenate([w[0] for w in want]))
    np.testing.assert_array_equal(pix, np.concatenate([w[1] for w in want]))
    np.testing.assert_array_equal(frame, np.repeat(np.arange(5), masks.sum(axis=(1, 2))))
    assert frame.dtype == np.int32


def test_scatter_frame_stride_is_f_r_over_median_depth():
    depth = np.full((H, W), 2.0, dtype=np.float32)  # fx * r / d = 50 * 0.08 / 2 = 2 px
    _, pix = scatter_frame(depth, K, np.eye(4), np.array([[0.0, 0.0, 40.0, 30.0]]), r=0.08)
    us, vs = np.unique(pix[:, 0]), np.unique(pix[:, 1])
    np.testing.assert_array_equal(np.diff(us), 2.0)
    np.testing.assert_array_equal(np.diff(vs), 2.0)
    assert pix.shape[0] == us.size * vs.size == 20 * 15


def test_scatter_frame_fractional_stride_spaces_points_about_r():
    depth = np.full((H, W), 1.5, dtype=np.float32)  # stride 50 * 0.1 / 1.5 = 3.33 px
    pts, pix = scatter_frame(depth, K, np.eye(4), np.array([[0.0, 0.0, 40.0, 30.0]]), r=0.1)
    steps = np.diff(np.unique(pix[:, 0]))
    assert set(steps.tolist()) <= {3.0, 4.0}
    nn, _ = cKDTree(pts).query(pts, k=2)
    np.testing.assert_allclose(np.median(nn[:, 1]), 0.1, rtol=0.25)


def test_scatter_frame_stride_clamped_to_one_pixel():
    depth = np.full((H, W), 5.0, dtype=np.float32)  # fx * r / d = 0.4 px -> 1 px
    _, pix = scatter_frame(depth, K, np.eye(4), np.array([[4.0, 3.0, 14.0, 9.0]]), r=0.04)
    assert pix.shape[0] == 10 * 6
    np.testing.assert_array_equal(np.unique(pix[:, 0]), np.arange(4, 14) + 0.5)
    np.testing.assert_array_equal(np.unique(pix[:, 1]), np.arange(3, 9) + 0.5)


def test_scatter_frame_uses_median_depth_inside_each_box():
    depth = np.full((H, W), 5.0, dtype=np.float32)
    depth[:, 20:] = 1.0  # right half near: stride 50 * 0.08 / 1 = 4 px, left: 1 px
    boxes = np.array([[0.0, 0.0, 20.0, 30.0], [20.0, 0.0, 40.0, 30.0]])
    _, pix = scatter_frame(depth, K, np.eye(4), boxes, r=0.08)
    left = pix[pix[:, 0] < 20]
    right = pix[pix[:, 0] >= 20]
    assert left.shape[0] == 20 * 30
    np.testing.assert_array_equal(np.diff(np.unique(right[:, 0])), 4.0)


def test_scatter_frame_only_back_projects_pixels_inside_boxes():
    depths, Ks, poses = _room_scene(1)
    boxes = np.array([[3.2, 4.7, 11.6, 12.1], [25.0, 10.0, 39.0, 29.5]])
    _, pix = scatter_frame(depths[0], Ks[0], poses[0], boxes, r=0.02)
    inside = np.zeros(pix.shape[0], dtype=bool)
    for x0, y0, x1, y1 in boxes:
        inside |= (pix[:, 0] >= x0) & (pix[:, 0] < x1) & (pix[:, 1] >= y0) & (pix[:, 1] < y1)
    assert pix.shape[0] > 0 and inside.all()


def test_scatter_frame_overlapping_boxes_do_not_repeat_pixels():
    depth = np.full((H, W), 3.0, dtype=np.float32)
    boxes = np.array([[0.0, 0.0, 30.0, 20.0], [10.0, 5.0, 40.0, 30.0], [0.0, 0.0, 30.0, 20.0]])
    _, pix = scatter_frame(depth, K, np.eye(4), boxes, r=0.04)
    assert np.unique(pix, axis=0).shape[0] == pix.shape[0]
    single = scatter_frame(depth, K, np.eye(4), boxes[:1], r=0.04)[1]
    assert pix.shape[0] > single.shape[0]


def test_scatter_frame_skips_invalid_depth():
    depth = np.full((H, W), 3.0, dtype=np.float32)
    depth[:, :10] = 0.0
    depth[0, 20] = np.nan
    _, pix = scatter_frame(depth, K, np.eye(4), None, r=0.01)
    assert pix.shape[0] == 30 * 30 - 1
    assert (pix[:, 0] > 10).all()


def test_scatter_frame_empty_inputs_give_no_points():
    zero = np.zeros((H, W), dtype=np.float32)
    for depth, boxes in [
        (zero, None),
        (np.ones((H, W), np.float32), np.zeros((0, 4))),
        (np.ones((H, W), np.float32), np.array([[45.0, 0.0, 50.0, 10.0]])),  # clipped away
        (np.ones((H, W), np.float32), np.array([[3.0, 3.0, 3.0, 8.0]])),  # zero width
    ]:
        pts, pix = scatter_frame(depth, K, np.eye(4), boxes, r=0.04)
        assert pts.shape == (0, 3) and pix.shape == (0, 2)


def test_scatter_frame_rejects_bad_inputs():
    depth = np.ones((H, W), dtype=np.float32)
    with pytest.raises(ValueError, match="x0 <= x1"):
        scatter_frame(depth, K, np.eye(4), np.array([[5.0, 0.0, 2.0, 3.0]]), r=0.04)
    with pytest.raises(ValueError, match=r"\(M, 4\)"):
        scatter_frame(depth, K, np.eye(4), np.zeros((2, 3)), r=0.04)
    with pytest.raises(ValueError, match="r "):
        scatter_frame(depth, K, np.eye(4), None, r=0.0)
    bad_pose = np.eye(4)
    bad_pose[0, 3] = np.nan
    with pytest.raises(ValueError, match="NaN"):
        scatter_frame(depth, K, bad_pose, None, r=0.04)


def test_scatter_keeps_points_r_apart():
    depths, Ks, poses = _room_scene(12)
    r = 0.05
    out = scatter_points(depths, Ks, poses, None, r=r, p_max=10**6, rng=np.random.default_rng(0))
    assert isinstance(out, ScatteredPoints)
    assert len(out) > 1000 and np.unique(out.frame).size > 5
    for f in np.unique(out.frame):
        mine = out.points[out.frame == f].astype(np.float64)
        others = out.points[out.frame != f].astype(np.float64)
        dist, _ = cKDTree(others).query(mine, k=1)
        assert dist.min() >= r * (1 - 1e-9)


def test_scatter_points_equal_brute_force_reference():
    depths, Ks, poses = _room_scene(20, h=15, w=20)
    Ks = Ks.copy()
    Ks[:, :2] /= 2.0
    ref_pts, ref_frame = dedup_reference(depths, Ks, poses, None, 0.15)
    out = scatter_points(depths, Ks, poses, None, r=0.15, p_max=10**6, rng=np.random.default_rng(0))
    np.testing.assert_array_equal(out.points, ref_pts)
    np.testing.assert_array_equal(out.frame, ref_frame)


def test_scatter_drops_points_seen_by_an_earlier_frame():
    depths, Ks, poses = _room_scene(1)
    twice = scatter_points(
        np.repeat(depths, 2, 0),
        np.repeat(Ks, 2, 0),
        np.repeat(poses, 2, 0),
        None,
        r=0.04,
        p_max=10**6,
        rng=np.random.default_rng(0),
    )
    once = scatter_points(
        depths, Ks, poses, None, r=0.04, p_max=10**6, rng=np.random.default_rng(0)
    )
    assert len(twice) == len(once) > 0
    assert (twice.frame == 0).all()


def test_scatter_points_pixels_and_frames_match_scatter_frame():
    depths, Ks, poses = _room_scene(3)
    boxes = [np.array([[0.0, 0.0, 20.0, 15.0]]), np.zeros((0, 4)), np.array([[5.0, 5, 40, 30]])]
    out = scatter_points(
        depths, Ks, poses, boxes, r=0.04, p_max=10**6, rng=np.random.default_rng(0)
    )
    assert out.frame.dtype == np.int32 and out.points.dtype == np.float32
    assert set(np.unique(out.frame).tolist()) <= {0, 2}
    for f in (0, 2):
        pts, pix = scatter_frame(depths[f], Ks[f], poses[f], boxes[f], r=0.04)
        sel = out.frame == f
        lookup = {tuple(p): tuple(q) for p, q in zip(pix.tolist(), pts.tolist())}
        for p, q in zip(out.pixels[sel].tolist(), out.points[sel].tolist()):
            assert lookup[tuple(p)] == tuple(q)


def test_scatter_respects_p_max_and_is_deterministic_given_rng():
    depths, Ks, poses = _room_scene(6)
    full = scatter_points(
        depths, Ks, poses, None, r=0.04, p_max=10**6, rng=np.random.default_rng(0)
    )
    p_max = len(full) // 3
    a = scatter_points(depths, Ks, poses, None, r=0.04, p_max=p_max, rng=np.random.default_rng(7))
    b = scatter_points(depths, Ks, poses, None, r=0.04, p_max=p_max, rng=np.random.default_rng(7))
    c = scatter_points(depths, Ks, poses, None, r=0.04, p_max=p_max, rng=np.random.default_rng(8))
    assert len(a) == p_max
    np.testing.assert_array_equal(a.points, b.points)
    assert not np.array_equal(a.points, c.points)
    # a subset of the unsampled points, in their original order
    rows = {tuple(p): i for i, p in enumerate(full.points.tolist())}
    picked = [rows[tuple(p)] for p in a.points.tolist()]
    assert np.all(np.diff(picked) > 0)
    np.testing.assert_array_equal(a.frame, full.frame[picked])


def _identities(sp: ScatteredPoints) -> set[tuple[int, float, float]]:
    return {(int(f), float(u), float(v)) for f, (u, v) in zip(sp.frame, sp.pixels)}


def test_a_draw_keeps_its_points_when_the_depth_moves_by_rounding():
    # the export compares ONNX and PyTorch runs whose depth differs by rounding: the dedup
    # then keeps a few points more or fewer, which must not redraw the whole cloud (1e-3 here,
    # where this small scene's dedup starts to move)
    depths, Ks, poses = _room_scene(6)
    full = scatter_points(depths, Ks, poses, None, r=0.04, p_max=10**6,
                          rng=np.random.default_rng(0))
    p_max = len(full) // 3
    wobble = np.random.default_rng(1).uniform(-1e-3, 1e-3, depths.shape).astype(np.float32)
    moved_full = scatter_points(depths * (1 + wobble), Ks, poses, None, r=0.04, p_max=10**6,
                                rng=np.random.default_rng(0))
    changed = len(_identities(full) ^ _identities(moved_full))
    assert changed > 0  # the rounding does move the dedup, or the check proves nothing
    a = scatter_points(depths, Ks, poses, None, r=0.04, p_max=p_max, rng=np.random.default_rng(3))
    b = scatter_points(depths * (1 + wobble), Ks, poses, None, r=0.04, p_max=p_max,
                       rng=np.random.default_rng(3))
    # each candidate that joins or leaves swaps at most one pick
    assert len(_identities(a) - _identities(b)) <= changed
    assert len(_identities(a) & _identities(b)) >= p_max - changed


def test_stable_draw_is_uniform_and_moves_one_pick_per_candidate():
    rng = np.random.default_rng(0)
    n, count = 400, 100
    frame = np.repeat(np.arange(4), n // 4).astype(np.int32)
    pixels = np.stack([np.tile(np.arange(n // 4), 4), np.zeros(n)], 1) + 0.5
    picks = [stable_draw(frame, pixels, count, rng) for _ in range(400)]
    for p in picks[:5]:
        assert len(p) == count and np.all(np.diff(p) > 0)
    hits = np.bincount(np.concatenate(picks), minlength=n) / len(picks)
    assert abs(hits.mean() - count / n) < 1e-9
    assert hits.min() > 0.15 and hits.max() < 0.35  # each point about a quarter of the draws
    # the same seed without candidate 7: the draw loses at most that one point and gains one
    again = np.random.default_rng(5)
    before = stable_draw(frame, pixels, count, np.random.default_rng(5))
    keep = np.delete(np.arange(n), 7)
    after = keep[stable_draw(frame[keep], pixels[keep], count, again)]
    assert len(set(before.tolist()) - set(after.tolist())) <= 1
    np.testing.assert_array_equal(stable_draw(frame, pixels, n, rng), np.arange(n))
    with pytest.raises(ValueError, match="count"):
        stable_draw(frame, pixels, n + 1, rng)


def test_scatter_empty_input_gives_no_points():
    depths, Ks, poses = _room_scene(3)
    rng = np.random.default_rng(0)
    cases = [
        (np.zeros_like(depths), None),
        (depths, [np.zeros((0, 4))] * 3),
        (depths[:0], None),
    ]
    for d, b in cases:
        n = d.shape[0]
        out = scatter_points(d, Ks[:n], poses[:n], b, r=0.04, p_max=100, rng=rng)
        assert out.points.shape == (0, 3) and out.points.dtype == np.float32
        assert out.frame.shape == (0,) and out.frame.dtype == np.int32
        assert out.pixels.shape == (0, 2)


def test_scatter_points_rejects_bad_inputs():
    depths, Ks, poses = _room_scene(2)
    rng = np.random.default_rng(0)
    with pytest.raises(ValueError, match="p_max"):
        scatter_points(depths, Ks, poses, None, r=0.04, p_max=0, rng=rng)
    with pytest.raises(ValueError, match="rng"):
        scatter_points(depths, Ks, poses, None, r=0.04, p_max=10, rng=0)
    with pytest.raises(ValueError, match="boxes"):
        scatter_points(depths, Ks, poses, [np.zeros((0, 4))], r=0.04, p_max=10, rng=rng)
    with pytest.raises(ValueError, match="Ks"):
        scatter_points(depths, Ks[:1], poses, None, r=0.04, p_max=10, rng=rng)
    bad = poses.copy()
    bad[1, 0, 0] = np.inf
    with pytest.raises(ValueError, match=r"poses\[1\]"):
        scatter_points(depths, Ks, bad, None, r=0.04, p_max=10, rng=rng)


def _mask_of(pix: np.ndarray, h: int, w: int) -> np.ndarray:
    m = np.zeros((h, w), bool)
    m[(pix[:, 1] - 0.5).astype(int), (pix[:, 0] - 0.5).astype(int)] = True
    return m


def test_compiled_frame_mask_equals_the_numpy_reference():
    """Random depth with holes and repeated values (even and odd counts of valid pixels, ties
    in the median), boxes overlapping, empty, clipped or outside the image."""
    rng = np.random.default_rng(3)
    h, w = 30, 40
    for trial in range(60):
        depth = rng.choice([0.5, 1.25, 2.0, 3.3], size=(h, w)).astype(np.float32)
        if trial % 2:
            depth = rng.uniform(0.3, 6.0, size=(h, w)).astype(np.float32)
        depth[rng.random((h, w)) < 0.3] = 0.0
        K = np.array([[rng.uniform(20, 90), 0, w / 2], [0, rng.uniform(20, 90), h / 2], [0, 0, 1]])
        x0, y0 = rng.uniform(-5, w, 6), rng.uniform(-5, h, 6)
        boxes = np.stack([x0, y0, x0 + rng.uniform(0, 25, 6), y0 + rng.uniform(0, 20, 6)], 1)
        r = float(rng.choice([0.01, 0.04, 0.1]))
        for b in (boxes, None, np.zeros((0, 4))):
            _, pix = scatter_frame(depth, K, np.eye(4), b, r=r)
            np.testing.assert_array_equal(_mask_of(pix, h, w),
                                          frame_mask_reference(depth, K, b, r))


def _dedup_brute_force(points: np.ndarray, starts: np.ndarray, r: float) -> np.ndarray:
    keep = np.ones(len(points), bool)
    p64 = points.astype(np.float64)
    for f in range(1, len(starts) - 1):
        lo, hi = starts[f], starts[f + 1]
        kept = p64[:lo][keep[:lo]]
        if len(kept) and hi > lo:
            d = np.sqrt(((p64[lo:hi, None] - kept[None]) ** 2).sum(-1))
            keep[lo:hi] = ~(d < r).any(axis=1)
    return keep


def test_dedup_across_frames_equals_brute_force():
    rng = np.random.default_rng(5)
    for trial in range(20):
        n_frames = int(rng.integers(1, 9))
        sizes = rng.integers(0, 300, n_frames)
        centre = rng.uniform(-1e3, 1e3, 3) if trial % 3 == 0 else np.zeros(3)
        pts = (centre + rng.normal(0, 0.3, (int(sizes.sum()), 3))).astype(np.float32)
        starts = np.concatenate([[0], np.cumsum(sizes)])
        r = float(rng.choice([0.02, 0.05, 0.2]))
        got = dedup_across_frames(pts, starts, r)
        np.testing.assert_array_equal(got, _dedup_brute_force(pts, starts, r))
        assert got[: starts[1]].all()  # the first frame's points are all kept


def test_dedup_across_frames_refuses_what_it_cannot_hash():
    pts = np.zeros((4, 3), np.float32)
    with pytest.raises(ValueError, match="starts"):
        dedup_across_frames(pts, np.array([0, 5]), 0.04)
    with pytest.raises(ValueError, match="starts"):
        dedup_across_frames(pts, np.array([0, 3, 2, 4]), 0.04)
    far = np.array([[0, 0, 0], [2e5, 0, 0]], np.float32)
    with pytest.raises(ValueError, match="span"):
        dedup_across_frames(far, np.array([0, 1, 2]), 0.04)
    nan = pts.copy()
    nan[1, 2] = np.nan
    with pytest.raises(ValueError, match="NaN"):
        dedup_across_frames(nan, np.array([0, 2, 4]), 0.04)
    assert dedup_across_frames(np.zeros((0, 3), np.float32), np.array([0]), 0.04).shape == (0,)
