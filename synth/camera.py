"""The camera of a synthetic scan: pinhole intrinsics and a smooth handheld trajectory.

Poses are camera-to-world ``T_wc`` (4, 4) float64 with OpenCV camera axes (x right, y down,
z forward), world z up, metres -- the scene contract's conventions. The trajectory is a loop of
low-frequency sinusoids about a point near the room centre: it walks 0.6 to 1 turn of an
ellipse at 1.2-1.7 m height, looking across the room (or out to the walls) with a slow yaw
sweep, a slight downward pitch and a little roll, as a person scanning a room does.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol

import numpy as np

CAMERA_HEIGHT_RANGE = (1.2, 1.7)
"""Camera centre height above the floor, metres."""
CAMERA_WALL_MARGIN = 0.6
"""Least distance of the camera centre from a wall, metres."""
HFOV_RANGE_DEG = (56.0, 64.0)
"""Horizontal field of view drawn per scene, degrees."""


def make_intrinsics(
    size: tuple[int, int], hfov_deg: float = 60.0, principal_offset: tuple[float, float] = (0, 0)
) -> np.ndarray:
    """Pinhole K of a (width, height) image with square pixels and the given horizontal FOV.

    Returns (3, 3) float64 in pixels; the principal point is the image centre (pixel (u, v)
    covers [u, u+1) x [v, v+1)) shifted by ``principal_offset`` pixels.
    """
    width, height = size
    if width < 8 or height < 8:
        raise ValueError(f"image size must be at least 8x8 pixels, got {width}x{height}")
    if not 10.0 <= hfov_deg <= 150.0:
        raise ValueError(f"horizontal field of view must lie in [10, 150] degrees, got {hfov_deg}")
    f = (width / 2) / np.tan(np.radians(hfov_deg) / 2)
    return np.array(
        [
            [f, 0.0, width / 2 + principal_offset[0]],
            [0.0, f, height / 2 + principal_offset[1]],
            [0.0, 0.0, 1.0],
        ]
    )


def look_rotation(yaw: np.ndarray, pitch: np.ndarray, roll: np.ndarray) -> np.ndarray:
    """Camera-to-world rotations of cameras looking along (yaw, pitch), rolled about the view.

    yaw: (N,) radians about world +z from +x; pitch: (N,) radians, negative looks down;
    roll: (N,) radians about the viewing axis. Returns (N, 3, 3) float64 whose columns are the
    camera's x (right), y (down) and z (forward) axes in the world frame.
    """
    yaw, pitch, roll = (np.asarray(a, dtype=np.float64) for a in (yaw, pitch, roll))
    cy, sy, cp, sp = np.cos(yaw), np.sin(yaw), np.cos(pitch), np.sin(pitch)
    fwd = np.stack([cp * cy, cp * sy, sp], axis=-1)  # (N, 3)
    right0 = np.stack([sy, -cy, np.zeros_like(sy)], axis=-1)  # horizontal, fwd x z_up
    down0 = np.cross(fwd, right0)
    cr, sr = np.cos(roll)[:, None], np.sin(roll)[:, None]
    right = cr * right0 + sr * down0
    down = -sr * right0 + cr * down0
    return np.stack([right, down, fwd], axis=-1)  # (N, 3, 3), columns


class CameraPath(Protocol):
    """A scan path evaluated at progress ``s`` in [0, 1] (what every style's path provides)."""

    def positions(self, s: np.ndarray) -> np.ndarray:
        """Camera centres at progress s (N,): (N, 3) float64, world frame, metres."""
        ...

    def poses(self, s: np.ndarray) -> np.ndarray:
        """Camera-to-world poses at progress s (N,): (N, 4, 4) float64, OpenCV camera axes."""
        ...


@dataclass(frozen=True)
class Trajectory:
    """A smooth handheld scan path, evaluated at progress ``s`` in [0, 1].

    Position: ``center + radii * (cos th, sin th) + wobble`` with ``th = phase + 2 pi turns s``,
    height ``z_mean + z_amp sin(...)``; view yaw follows ``th`` (+ pi when looking across the
    room) plus a slow swing; pitch and roll are small sinusoids. All lengths metres, angles
    radians; sinusoid parameters are (amplitude, cycles over the path, phase).
    """

    center: tuple[float, float]
    radii: tuple[float, float]
    phase: float
    turns: float
    wobble: tuple[tuple[float, float, float], tuple[float, float, float]]
    height: tuple[float, float, float, float]  # mean, amplitude, cycles, phase
    look_across: bool
    yaw_offset: float
    yaw_swing: tuple[float, float, float]
    pitch: tuple[float, float, float, float]  # mean, amplitude, cycles, phase
    roll: tuple[float, float, float, float]

    def positions(self, s: np.ndarray) -> np.ndarray:
        """Camera centres at progress s (N,): (N, 3) float64, world frame, metres."""
        s = np.asarray(s, dtype=np.float64)
        th = self.phase + 2 * np.pi * self.turns * s
        (ax, fx, px), (ay, fy, py) = self.wobble
        x = self.center[0] + self.radii[0] * np.cos(th) + ax * np.sin(2 * np.pi * fx * s + px)
        y = self.center[1] + self.radii[1] * np.sin(th) + ay * np.sin(2 * np.pi * fy * s + py)
        zm, za, zf, zp = self.height
        z = zm + za * np.sin(2 * np.pi * zf * s + zp)
        return np.stack([x, y, z], axis=-1)

    def poses(self, s: np.ndarray) -> np.ndarray:
        """Camera-to-world poses at progress s (N,): (N, 4, 4) float64, OpenCV camera axes."""
        s = np.asarray(s, dtype=np.float64)
        th = self.phase + 2 * np.pi * self.turns * s
        ya, yf, yp = self.yaw_swing
        yaw = th + (np.pi if self.look_across else 0.0) + self.yaw_offset
        yaw = yaw + ya * np.sin(2 * np.pi * yf * s + yp)
        pm, pa, pf, pp = self.pitch
        rm, ra, rf, rp = self.roll
        pitch = pm + pa * np.sin(2 * np.pi * pf * s + pp)
        roll = rm + ra * np.sin(2 * np.pi * rf * s + rp)
        T = np.zeros((len(s), 4, 4))
        T[:, :3, :3] = look_rotation(yaw, pitch, roll)
        T[:, :3, 3] = self.positions(s)
        T[:, 3, 3] = 1.0
        return T


def _sine(rng: np.random.Generator, amp: float,
          cycles: tuple[float, float]) -> tuple[float, float, float]:
    return float(amp), float(rng.uniform(*cycles)), float(rng.uniform(0, 2 * np.pi))


def sample_trajectory(
    rng: np.random.Generator, room_size: tuple[float, float, float]
) -> Trajectory:
    """Draw a scan path that keeps CAMERA_WALL_MARGIN from the walls and CAMERA_HEIGHT_RANGE.

    room_size: (Lx, Ly, H) metres of a room spanning [0, Lx] x [0, Ly] x [0, H].
    """
    Lx, Ly, H = room_size
    m = CAMERA_WALL_MARGIN
    if min(Lx, Ly) < 2 * m + 0.2:
        raise ValueError(f"room {Lx:.2f} x {Ly:.2f} m is too small for a camera path")
    center, radii, wobble = [], [], []
    for L in (Lx, Ly):
        half = L / 2 - m
        amp = float(rng.uniform(0.02, min(0.1, 0.2 * half)))
        r = float(rng.uniform(0.2, 0.7) * (half - amp))
        slack = half - amp - r
        center.append(L / 2 + float(rng.uniform(-0.5, 0.5)) * slack)
        radii.append(r)
        wobble.append(_sine(rng, amp, (1.5, 3.0)))
    z_lo, z_hi = CAMERA_HEIGHT_RANGE
    zm = float(rng.uniform(z_lo + 0.1, z_hi - 0.1))
    za = float(rng.uniform(0.0, min(0.08, zm - z_lo - 0.01, z_hi - zm - 0.01)))
    turns = float(rng.uniform(0.6, 1.0)) * (1 if rng.random() < 0.5 else -1)
    return Trajectory(
        center=(center[0], center[1]),
        radii=(radii[0], radii[1]),
        phase=float(rng.uniform(0, 2 * np.pi)),
        turns=turns,
        wobble=(wobble[0], wobble[1]),
        height=(zm, *_sine(rng, za, (0.5, 2.0))),
        look_across=bool(rng.random() < 0.85),
        yaw_offset=float(rng.uniform(-0.5, 0.5)),
        yaw_swing=_sine(rng, rng.uniform(0.0, 0.35), (0.5, 1.5)),
        pitch=(-float(rng.uniform(0.2, 0.45)), *_sine(rng, rng.uniform(0.0, 0.06), (0.5, 2.0))),
        roll=(float(rng.uniform(-0.03, 0.03)), *_sine(rng, rng.uniform(0.0, 0.02), (0.5, 2.0))),
    )


def frame_progress(frames: int) -> np.ndarray:
    """Progress values s (frames,) float64 of evenly timed frames along the path, in [0, 1]."""
    if frames < 1:
        raise ValueError(f"frames must be at least 1, got {frames}")
    return np.linspace(0.0, 1.0, frames) if frames > 1 else np.zeros(1)
