"""The handheld scan: rigid OpenCV poses, inside the room at hand height, smooth, looking down."""

from __future__ import annotations

import numpy as np
import pytest

from synth.camera import (
    CAMERA_HEIGHT_RANGE,
    CAMERA_WALL_MARGIN,
    frame_progress,
    look_rotation,
    make_intrinsics,
)
from synth.generate import scene_layout


@pytest.fixture(scope="module")
def layouts():
    return [scene_layout(s) for s in range(30)]


def test_intrinsics_have_the_requested_field_of_view_and_centre():
    K = make_intrinsics((320, 240), 60.0)
    assert K.shape == (3, 3) and K.dtype == np.float64
    np.testing.assert_allclose(2 * np.degrees(np.arctan(160 / K[0, 0])), 60.0, atol=1e-9)
    np.testing.assert_allclose(K[0, 0], K[1, 1])
    np.testing.assert_allclose(K[:2, 2], [160.0, 120.0])
    with pytest.raises(ValueError, match="field of view"):
        make_intrinsics((320, 240), 200.0)


def test_look_rotation_uses_opencv_axes():
    R = look_rotation(np.array([0.0]), np.array([0.0]), np.array([0.0]))[0]
    np.testing.assert_allclose(R[:, 2], [1, 0, 0], atol=1e-12)  # forward = world +x
    np.testing.assert_allclose(R[:, 0], [0, -1, 0], atol=1e-12)  # right = world -y
    np.testing.assert_allclose(R[:, 1], [0, 0, -1], atol=1e-12)  # down = world -z
    R = look_rotation(np.array([np.pi / 2]), np.array([-0.3]), np.array([0.0]))[0]
    assert R[2, 2] < 0, "negative pitch looks down"


def test_poses_are_rigid_inside_the_room_at_hand_height(layouts):
    s = frame_progress(50)
    for lay in layouts:
        T = lay.trajectory.poses(s)  # (50, 4, 4)
        R = T[:, :3, :3]
        err = np.abs(np.einsum("nji,njk->nik", R, R) - np.eye(3)).max()
        assert err < 1e-9
        np.testing.assert_allclose(np.linalg.det(R), 1.0, atol=1e-9)
        np.testing.assert_allclose(T[:, 3], np.tile([0, 0, 0, 1.0], (50, 1)))
        Lx, Ly, _ = lay.room.size
        p = T[:, :3, 3]
        m = CAMERA_WALL_MARGIN - 1e-9
        assert (p[:, 0] >= m).all() and (p[:, 0] <= Lx - m).all()
        assert (p[:, 1] >= m).all() and (p[:, 1] <= Ly - m).all()
        lo, hi = CAMERA_HEIGHT_RANGE
        assert (p[:, 2] >= lo).all() and (p[:, 2] <= hi).all()
        fwd = R[:, :, 2]
        assert (fwd[:, 2] < 0).all(), "slight pitch down"
        assert (fwd[:, 2] > -0.6).all(), "but not at the floor"


def test_path_is_smooth_and_sweeps_the_view(layouts):
    s = frame_progress(50)
    for lay in layouts:
        T = lay.trajectory.poses(s)
        step = np.linalg.norm(np.diff(T[:, :3, 3], axis=0), axis=1)
        assert step.max() < 0.35, step.max()
        fwd = T[:, :3, 2]
        turn = np.arccos(np.clip(np.einsum("ij,ij->i", fwd[1:], fwd[:-1]), -1, 1))
        assert turn.max() < 0.3, turn.max()
        yaw = np.unwrap(np.arctan2(fwd[:, 1], fwd[:, 0]))
        assert abs(yaw[-1] - yaw[0]) > np.pi / 2, "looks around the room"


def test_camera_is_never_inside_an_object(layouts):
    s = np.linspace(0, 1, 500)
    for lay in layouts:
        p = lay.trajectory.positions(s)
        for o in lay.objects:
            x, y, z, dx, dy, dz, yaw = o.box
            d = p - np.array([x, y, z])
            c, sn = np.cos(yaw), np.sin(yaw)
            lx, ly = c * d[:, 0] + sn * d[:, 1], -sn * d[:, 0] + c * d[:, 1]
            inside = (np.abs(lx) < dx / 2) & (np.abs(ly) < dy / 2) & (np.abs(d[:, 2]) < dz / 2)
            assert not inside.any()


def test_frame_progress_rejects_zero_frames():
    with pytest.raises(ValueError, match="frames must be at least 1"):
        frame_progress(0)
    np.testing.assert_allclose(frame_progress(1), [0.0])
