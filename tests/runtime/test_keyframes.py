"""Keyframe selection: valid poses only, box frames and ego-motion preferred, even spread."""

from __future__ import annotations

import math

import numpy as np
import pytest

from runtime.keyframes import select_keyframes, validate_pose_array


def _pose(centre, yaw_deg=0.0):
    """Camera-to-world pose at ``centre`` looking horizontally at heading ``yaw_deg``."""
    y = math.radians(yaw_deg)
    forward = np.array([math.cos(y), math.sin(y), 0.0])
    right = np.cross(forward, [0.0, 0.0, 1.0])
    down = np.cross(forward, right)
    T = np.eye(4)
    T[:3, 0], T[:3, 1], T[:3, 2], T[:3, 3] = right, down, forward, centre
    return T


def _walk(n, step=0.2):
    """n poses moving ``step`` metres along x per frame."""
    return np.stack([_pose([i * step, 0.0, 1.5]) for i in range(n)])


def test_keyframes_never_choose_invalid_poses():
    poses = _walk(10)
    poses[2, 0, 0] = np.nan
    poses[5, 1, 3] = np.inf
    poses[7] = np.nan
    out = select_keyframes(poses, np.ones(10, dtype=bool), max_frames=50)
    assert out.dtype == np.int64
    np.testing.assert_array_equal(out, [0, 1, 3, 4, 6, 8, 9])


def test_keyframes_all_invalid_gives_empty():
    poses = np.full((4, 4, 4), np.nan)
    out = select_keyframes(poses, np.ones(4, dtype=bool), max_frames=3)
    assert out.shape == (0,) and out.dtype == np.int64


def test_keyframes_empty_input_gives_empty():
    out = select_keyframes(np.zeros((0, 4, 4)), np.zeros(0, dtype=bool), max_frames=5)
    assert out.shape == (0,) and out.dtype == np.int64


def test_keyframes_prefer_frames_with_boxes():
    poses = _walk(40)
    has_boxes = np.arange(40) % 2 == 0
    out = select_keyframes(poses, has_boxes, max_frames=10)
    assert out.size == 10
    assert has_boxes[out].all()


def test_keyframes_spread_evenly_over_candidates():
    poses = _walk(100)
    out = select_keyframes(poses, np.ones(100, dtype=bool), max_frames=10)
    expected = np.floor(np.linspace(0, 99, 10) + 0.5).astype(np.int64)
    np.testing.assert_array_equal(out, expected)
    assert out[0] == 0 and out[-1] == 99


def test_keyframes_skip_static_frames_when_enough_moving_ones():
    # frames 0..9 stand still, 10..19 move 0.2 m each: the moving candidates are 0 and 10..19
    centres = [[0.0, 0.0, 1.5]] * 10 + [[0.2 * (i + 1), 0.0, 1.5] for i in range(10)]
    poses = np.stack([_pose(c) for c in centres])
    out = select_keyframes(poses, np.ones(20, dtype=bool), max_frames=11)
    np.testing.assert_array_equal(out, [0] + list(range(10, 20)))


def test_keyframes_small_motion_accumulates_against_last_kept_frame():
    # 0.04 m per frame with a 0.1 m threshold: keep every third frame (0.12 m)
    poses = _walk(10, step=0.04)
    out = select_keyframes(poses, np.ones(10, dtype=bool), max_frames=4, min_rotation_deg=90)
    np.testing.assert_array_equal(out, [0, 3, 6, 9])


def test_keyframes_rotation_counts_as_motion():
    # standing still, turning 6 degrees per frame: a frame is kept every 12 degrees (>= 10)
    poses = np.stack([_pose([1.0, 2.0, 1.5], 6.0 * i) for i in range(9)])
    out = select_keyframes(poses, np.ones(9, dtype=bool), max_frames=5)
    np.testing.assert_array_equal(out, [0, 2, 4, 6, 8])


def test_keyframes_fill_up_with_box_frames_before_others():
    # 12 static frames: only frame 0 of each group moves; fill with box frames first
    poses = np.stack([_pose([0.0, 0.0, 1.5])] * 12)
    has_boxes = np.zeros(12, dtype=bool)
    has_boxes[[1, 4, 7, 10]] = True
    out = select_keyframes(poses, has_boxes, max_frames=5)
    # tiers: moving box frames [1]; other box frames [4, 7, 10]; moving others [0]
    np.testing.assert_array_equal(out, [0, 1, 4, 7, 10])


def test_keyframes_fill_spreads_the_partial_tier_evenly():
    poses = np.stack([_pose([0.0, 0.0, 1.5])] * 21)
    has_boxes = np.zeros(21, dtype=bool)
    out = select_keyframes(poses, has_boxes, max_frames=3)
    # moving no-box frames: [0]; the rest (1..20) gives 2 spread frames: first and last
    np.testing.assert_array_equal(out, [0, 1, 20])


def test_keyframes_return_min_of_max_frames_and_valid_frames():
    rng = np.random.default_rng(3)
    poses = _walk(30)
    poses[rng.choice(30, 5, replace=False), 0, 0] = np.nan
    has_boxes = rng.random(30) < 0.3
    for m in (1, 7, 25, 40):
        out = select_keyframes(poses, has_boxes, max_frames=m)
        assert out.size == min(m, 25)
        assert np.all(np.diff(out) > 0)
        assert np.isfinite(poses[out]).all()


def test_keyframes_are_deterministic():
    rng = np.random.default_rng(0)
    poses = np.stack([_pose(rng.normal(size=3), rng.uniform(0, 360)) for _ in range(50)])
    has_boxes = rng.random(50) < 0.5
    a = select_keyframes(poses, has_boxes, max_frames=12)
    b = select_keyframes(poses.copy(), has_boxes.copy(), max_frames=12)
    np.testing.assert_array_equal(a, b)


def test_keyframes_reject_non_rigid_pose():
    poses = _walk(3)
    poses[1, :3, :3] *= 2.0
    with pytest.raises(ValueError, match=r"poses\[1\]"):
        select_keyframes(poses, np.ones(3, dtype=bool), max_frames=2)


def test_keyframes_reject_bad_arguments():
    poses = _walk(3)
    with pytest.raises(ValueError, match="has_boxes"):
        select_keyframes(poses, np.ones(4, dtype=bool), max_frames=2)
    with pytest.raises(ValueError, match="has_boxes"):
        select_keyframes(poses, np.ones(3), max_frames=2)
    with pytest.raises(ValueError, match="max_frames"):
        select_keyframes(poses, np.ones(3, dtype=bool), max_frames=0)
    with pytest.raises(ValueError, match="min_translation"):
        select_keyframes(poses, np.ones(3, dtype=bool), max_frames=2, min_translation=-1)
    with pytest.raises(ValueError, match=r"\(N, 4, 4\)"):
        select_keyframes(np.zeros((3, 3, 3)), np.ones(3, dtype=bool), max_frames=2)


def test_validate_pose_array_marks_non_finite_invalid():
    poses = _walk(3)
    poses[2, 2, 2] = np.nan
    arr, valid = validate_pose_array(poses)
    assert arr.dtype == np.float64
    np.testing.assert_array_equal(valid, [True, True, False])
