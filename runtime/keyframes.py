"""Keyframe selection (paper Sec. 4.2): prefer frames with 2D boxes and enough ego-motion.

The paper only states the preference ("a strategy that prefers frames with 2D detection and
adequate ego-motion"); the rule below is ours and is documented in :func:`select_keyframes`.
It is deterministic (no rng) and torch-free, shared by training and the deployed runtime.
"""

from __future__ import annotations

import math

import numpy as np

from runtime.scene import pose_checks, pose_rigid

__all__ = ["select_keyframes", "validate_pose_array"]


def validate_pose_array(poses: object, name: str = "poses") -> tuple[np.ndarray, np.ndarray]:
    """Check a stack of camera-to-world poses; return them as float64 and their validity.

    poses: (N, 4, 4) camera-to-world ``T_wc`` (world frame z up, metres).
    Returns ``(poses (N, 4, 4) float64, valid (N,) bool)``. A pose holding NaN or inf is
    invalid (``valid`` False, the frame must be skipped, as ``shared/FORMAT.md`` says); a finite
    pose that is not rigid (``|R^T R - I| >= 1e-3``, ``det R <= 0`` or a bottom row other than
    ``0 0 0 1``) raises ValueError naming the first such frame.
    """
    arr = np.asarray(poses, dtype=np.float64)
    if arr.ndim != 3 or arr.shape[1:] != (4, 4):
        raise ValueError(f"{name} must have shape (N, 4, 4), got {arr.shape}")
    valid, err, det, bottom = pose_checks(arr)
    bad = valid & ~pose_rigid(err, det, bottom)
    if bad.any():
        j = int(np.flatnonzero(bad)[0])
        raise ValueError(
            f"{name}[{j}] is not a rigid camera-to-world pose: "
            f"|R^T R - I| = {err[j]:.2e}, det R = {det[j]:.3f}, "
            f"bottom row = {arr[j, 3].tolist()}"
        )
    return arr, valid


def _check_threshold(value: float, name: str) -> float:
    v = float(value)
    if not math.isfinite(v) or v < 0:
        raise ValueError(f"{name} must be a finite number >= 0, got {value!r}")
    return v


def _moving_frames(
    centres: np.ndarray, views: np.ndarray, frames: np.ndarray, min_t: float, cos_r: float
) -> np.ndarray:
    """Greedy pass in time order over ``frames``: keep one when it moved enough.

    centres, views: (N, 3) float64 camera centres (m) and unit viewing directions, world frame.
    frames: (n,) int64 ascending frame indices to consider. Returns the kept subset, ascending.
    The first frame is always kept; a later one is kept when its centre is at least ``min_t``
    metres from the last kept frame's centre, or its viewing direction is at least the
    rotation threshold (cosine ``cos_r``) away from the last kept frame's.
    """
    if frames.size == 0:
        return frames
    c = centres[frames].tolist()
    v = views[frames].tolist()
    keep = [0]
    lc, lv = c[0], v[0]
    min_t2 = min_t * min_t
    for j in range(1, len(c)):
        cj, vj = c[j], v[j]
        dt2 = (cj[0] - lc[0]) ** 2 + (cj[1] - lc[1]) ** 2 + (cj[2] - lc[2]) ** 2
        cos = vj[0] * lv[0] + vj[1] * lv[1] + vj[2] * lv[2]
        if dt2 >= min_t2 or cos <= cos_r:
            keep.append(j)
            lc, lv = cj, vj
    return frames[np.asarray(keep, dtype=np.int64)]


def _spread(frames: np.ndarray, m: int) -> np.ndarray:
    """``m`` of the ascending ``frames`` spread evenly over their order (first and last kept).

    Positions ``floor(linspace(0, n - 1, m) + 0.5)``; distinct whenever ``m <= n``.
    """
    n = frames.size
    if m >= n:
        return frames
    if m == 1:
        return frames[:1]
    pos = np.floor(np.linspace(0.0, n - 1.0, m) + 0.5).astype(np.int64)
    return frames[pos]


def select_keyframes(
    poses: np.ndarray,
    has_boxes: np.ndarray,
    max_frames: int,
    min_translation: float = 0.1,
    min_rotation_deg: float = 10.0,
) -> np.ndarray:
    """Choose at most ``max_frames`` keyframes, preferring frames with 2D boxes and ego-motion.

    Args:
        poses: (N, 4, 4) float64 camera-to-world ``T_wc``, world frame (z up), metres, in time
            order. A pose with NaN or inf marks its frame invalid: it is never chosen.
        has_boxes: (N,) bool, True where the frame has at least one 2D detection.
        max_frames: the most frames to return, >= 1.
        min_translation: metres the camera centre must move, relative to the last kept frame,
            to count as ego-motion.
        min_rotation_deg: degrees the viewing direction (camera +z axis in the world) must turn,
            relative to the last kept frame, to count as ego-motion.

    Returns:
        (F,) int64 sorted frame indices, ``F = min(max_frames, number of valid frames)``.

    The rule (deterministic):

    1. Among the valid frames, split those with boxes from those without.
    2. Within each group, a greedy pass in time order marks the *moving* frames: the group's
       first frame, then every frame whose camera centre moved at least ``min_translation``
       or whose viewing direction turned at least ``min_rotation_deg`` since the last marked
       frame of that group.
    3. Four tiers in order of preference: moving frames with boxes, the other frames with
       boxes, moving frames without boxes, the other frames without boxes. Tiers are taken
       whole while they fit; the tier where the budget runs out contributes the remaining
       count spread evenly in time over that tier (first and last of the tier included).

    So with more moving box frames than ``max_frames`` the result is ``max_frames`` of them
    spread evenly in time; with fewer, it is filled up with the remaining frames, box frames
    first, again evenly spread. Frames without boxes still add views to the multi-view
    features, and are all there is when no 2D boxes are given (whole-image scattering).
    """
    arr, valid = validate_pose_array(poses)
    n = arr.shape[0]
    boxes = np.asarray(has_boxes)
    if boxes.shape != (n,) or boxes.dtype != np.bool_:
        raise ValueError(
            f"has_boxes must be a ({n},) bool array matching poses, "
            f"got shape {boxes.shape} dtype {boxes.dtype}"
        )
    if isinstance(max_frames, bool) or not isinstance(max_frames, (int, np.integer)):
        raise ValueError(f"max_frames must be an int >= 1, got {max_frames!r}")
    if max_frames < 1:
        raise ValueError(f"max_frames must be an int >= 1, got {max_frames}")
    min_t = _check_threshold(min_translation, "min_translation")
    min_r = _check_threshold(min_rotation_deg, "min_rotation_deg")
    # angle >= min_r  <=>  cos(angle) <= cos(min_r); a zero threshold accepts every frame.
    cos_r = math.cos(math.radians(min(min_r, 180.0))) if min_r > 0 else 2.0

    centres = np.where(valid[:, None], arr[:, :3, 3], 0.0)  # (N, 3)
    views = np.where(valid[:, None], arr[:, :3, 2], 0.0)  # (N, 3) camera +z in the world
    views = views / np.maximum(np.linalg.norm(views, axis=1, keepdims=True), 1e-12)

    tiers = []
    for group in (valid & boxes, valid & ~boxes):
        frames = np.flatnonzero(group).astype(np.int64)
        moving = _moving_frames(centres, views, frames, min_t, cos_r)
        tiers.append(moving)
        tiers.append(np.setdiff1d(frames, moving, assume_unique=True))

    chosen = []
    budget = int(max_frames)
    for tier in tiers:
        if budget == 0:
            break
        take = _spread(tier, budget)
        chosen.append(take)
        budget -= take.size
    if not chosen:
        return np.zeros(0, dtype=np.int64)
    return np.sort(np.concatenate(chosen)).astype(np.int64)
