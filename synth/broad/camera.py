"""The camera of a broad scan: heights 1.0-1.8 m, four kinds of path and three ways to aim,
kept inside a room of any outline.

Paths (``PATH_KINDS``): ``loop`` (part or all of an ellipse), ``figure_eight`` (a Lissajous
curve), ``walk`` (a smooth curve through 3-5 waypoints, possibly round the corner of an L),
``pan`` (standing nearly still and sweeping the view). Aims (``VIEW_KINDS``): ``across``
(towards a point across the room), ``ahead`` (along the walk), ``outward`` (away from the
path's centre, at the walls). Every path keeps ``CAMERA_WALL_MARGIN`` from every wall and is
smooth: the view turns at most ``MAX_TURN_PER_FRAME`` between frames of a 50-frame scan.

Poses follow the contract: camera-to-world ``T_wc`` (4, 4) float64, OpenCV camera axes,
world z up, metres.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from synth.broad.parts import pick, u
from synth.broad.room import BroadRoom, distance_to_walls, points_in_polygon
from synth.camera import CAMERA_WALL_MARGIN, look_rotation

CAMERA_HEIGHT_RANGE = (1.0, 1.8)
"""Camera centre height above the floor, metres."""
PATH_KINDS = ("loop", "figure_eight", "walk", "pan")
VIEW_KINDS = ("across", "ahead", "outward")
HFOV_RANGE_DEG = (50.0, 72.0)
"""Horizontal field of view drawn per scene, degrees."""
MAX_TURN_PER_FRAME = 0.3
"""Largest change of view direction between frames of a 50-frame scan, radians."""
KNOTS = 96
"""Keyframes a path is stored as (Catmull-Rom between them)."""
_DENSE = np.linspace(0.0, 1.0, 400)


@dataclass(frozen=True, eq=False)
class KeyframedPath:
    """A smooth scan path through keyframes at evenly spaced progress s in [0, 1].

    knots: (K, 6) float64 rows ``x, y, z, yaw, pitch, roll`` (metres, radians; yaw
    unwrapped), interpolated by a Catmull-Rom spline; kind: one of PATH_KINDS; view: one of
    VIEW_KINDS.
    """

    knots: np.ndarray
    kind: str
    view: str

    def _eval(self, s: np.ndarray) -> np.ndarray:
        k = self.knots
        n = len(k)
        t = np.clip(np.asarray(s, dtype=np.float64), 0.0, 1.0) * (n - 1)
        i = np.minimum(np.floor(t).astype(np.int64), n - 2)
        f = (t - i)[:, None]
        p0, p1 = k[np.maximum(i - 1, 0)], k[i]
        p2, p3 = k[i + 1], k[np.minimum(i + 2, n - 1)]
        return 0.5 * (
            2 * p1
            + (p2 - p0) * f
            + (2 * p0 - 5 * p1 + 4 * p2 - p3) * f**2
            + (3 * p1 - p0 - 3 * p2 + p3) * f**3
        )

    def positions(self, s: np.ndarray) -> np.ndarray:
        """Camera centres at progress s (N,): (N, 3) float64, world frame, metres."""
        return self._eval(s)[:, :3]

    def poses(self, s: np.ndarray) -> np.ndarray:
        """Camera-to-world poses at progress s (N,): (N, 4, 4) float64, OpenCV camera axes."""
        e = self._eval(s)
        T = np.zeros((len(e), 4, 4))
        T[:, :3, :3] = look_rotation(e[:, 3], e[:, 4], e[:, 5])
        T[:, :3, 3] = e[:, :3]
        T[:, 3, 3] = 1.0
        return T


def _sine(
    rng: np.random.Generator, amp: float, cycles: tuple[float, float]
) -> Callable[[np.ndarray], np.ndarray]:
    f, ph = u(rng, *cycles), u(rng, 0, 2 * np.pi)
    return lambda s: amp * np.sin(2 * np.pi * f * s + ph)


def _home(
    rng: np.random.Generator, broad: BroadRoom, margin: float
) -> tuple[np.ndarray, np.ndarray]:
    """A floor rectangle drawn by area: its centre (2,) and the half extents (2,) left for a
    path that keeps ``margin`` from its sides."""
    r = broad.floor_rects
    area = (r[:, 2] - r[:, 0]) * (r[:, 3] - r[:, 1])
    x0, y0, x1, y1 = r[int(rng.choice(len(r), p=area / area.sum()))]
    half = np.maximum(np.array([x1 - x0, y1 - y0]) / 2 - margin, 0.05)
    return np.array([(x0 + x1) / 2, (y0 + y1) / 2]), half


def _xy_curve(
    rng: np.random.Generator, broad: BroadRoom, kind: str
) -> Callable[[np.ndarray], np.ndarray]:
    m = CAMERA_WALL_MARGIN + 0.05
    if kind == "walk":
        lo = np.array([0.0, 0.0])
        hi = np.array(broad.room.size[:2])
        pts: list[np.ndarray] = []
        while len(pts) < int(rng.integers(3, 6)):
            p = rng.uniform(lo, hi)
            if (
                points_in_polygon(p[None], broad.room.floor_polygon)[0]
                and distance_to_walls(p[None], broad.walls)[0] > m + 0.15
            ):
                pts.append(p)
        path = KeyframedPath(
            np.concatenate([np.asarray(pts), np.zeros((len(pts), 4))], axis=1), "walk", "ahead"
        )
        return lambda s: path._eval(s)[:, :2]
    centre, half = _home(rng, broad, m)
    if kind == "pan":  # stand near one side of the home rectangle, drift a little
        r = min(u(rng, 0.05, 0.3), float(half.min()))
        axis = int(rng.integers(2))
        shift = np.zeros(2)
        shift[axis] = (1 if rng.random() < 0.5 else -1) * max(half[axis] - r, 0.0)
        shift[1 - axis] = u(rng, -1, 1) * max(half[1 - axis] - r, 0.0)
        centre = centre + shift
        wx, wy = _sine(rng, r, (0.3, 1.0)), _sine(rng, r, (0.3, 1.0))
        return lambda s: np.stack([centre[0] + wx(s), centre[1] + wy(s)], axis=1)
    if kind == "loop":
        radii = half * rng.uniform(0.35, 0.95, 2)
        centre = centre + rng.uniform(-1, 1, 2) * (half - radii)
        phase, turns = u(rng, 0, 2 * np.pi), u(rng, 0.5, 1.2) * (1 if rng.random() < 0.5 else -1)
        wob = [_sine(rng, 0.05, (1.5, 3.0)) for _ in range(2)]

        def loop(s: np.ndarray) -> np.ndarray:
            th = phase + 2 * np.pi * turns * s
            return np.stack(
                [
                    centre[0] + radii[0] * np.cos(th) + wob[0](s),
                    centre[1] + radii[1] * np.sin(th) + wob[1](s),
                ],
                axis=1,
            )

        return loop
    fx, fy = ((0.5, 1.0), (1.0, 0.5), (1.0, 2.0), (0.75, 1.5))[int(rng.integers(4))]
    amp = half * rng.uniform(0.4, 0.9, 2)
    px, py = u(rng, 0, 2 * np.pi), u(rng, 0, 2 * np.pi)
    return lambda s: np.stack(
        [
            centre[0] + amp[0] * np.sin(2 * np.pi * fx * s + px),
            centre[1] + amp[1] * np.sin(2 * np.pi * fy * s + py),
        ],
        axis=1,
    )


def _yaw_curve(
    rng: np.random.Generator, broad: BroadRoom, view: str, kind: str, xy: np.ndarray
) -> np.ndarray:
    """View yaw (N,) unwrapped at the dense samples of positions ``xy`` (N, 2)."""
    swing = _sine(rng, u(rng, 0.0, 0.4), (0.4, 1.5))(_DENSE)
    r = broad.floor_rects
    area = (r[:, 2] - r[:, 0]) * (r[:, 3] - r[:, 1])
    centroid = ((r[:, :2] + r[:, 2:]) / 2 * area[:, None]).sum(axis=0) / area.sum()
    if kind == "pan":  # sweep across the room, centred on its middle
        to = centroid - xy.mean(axis=0)
        base = float(np.arctan2(to[1], to[0])) if np.hypot(*to) > 0.5 else u(rng, -np.pi, np.pi)
        sweep = u(rng, 1.2, 2.8) * (1 if rng.random() < 0.5 else -1)
        return base + sweep * (_DENSE - 0.5) + swing * 0.5
    if view == "ahead":
        d = np.gradient(xy, axis=0)
        yaw = np.unwrap(np.arctan2(d[:, 1], d[:, 0]))
        return yaw + u(rng, -0.7, 0.7) + swing
    if view == "outward":
        c = xy.mean(axis=0)
        yaw = np.unwrap(np.arctan2(xy[:, 1] - c[1], xy[:, 0] - c[0]))
        return yaw + u(rng, -0.5, 0.5) + swing
    candidates = np.stack([rng.uniform(r[:, 0], r[:, 2]), rng.uniform(r[:, 1], r[:, 3])], 1)
    candidates = np.concatenate([candidates, centroid[None]])  # (R + 1, 2)
    # look across: at the candidate point farthest from the path on average
    far = np.linalg.norm(candidates[:, None] - xy[None], axis=2).min(axis=1)
    target = candidates[int(np.argmax(far))]
    drift = np.stack([_sine(rng, 0.6, (0.3, 1.0))(_DENSE), _sine(rng, 0.6, (0.3, 1.0))(_DENSE)], 1)
    to = target + drift - xy
    return np.unwrap(np.arctan2(to[:, 1], to[:, 0])) + swing


def _valid(broad: BroadRoom, dense: np.ndarray) -> bool:
    """Whether a path evaluated at the dense samples (N, 6) keeps inside the room, off the
    walls, within the height range, and turns smoothly enough."""
    pos, yaw = dense[:, :3], dense[:, 3]
    if not points_in_polygon(pos[:, :2], broad.room.floor_polygon).all():
        return False
    if distance_to_walls(pos[:, :2], broad.walls).min() < CAMERA_WALL_MARGIN:
        return False
    if pos[:, 2].min() < CAMERA_HEIGHT_RANGE[0] or pos[:, 2].max() > CAMERA_HEIGHT_RANGE[1]:
        return False
    turn = np.abs(np.diff(yaw)).max() * (len(_DENSE) - 1) / 49.0
    return bool(turn <= MAX_TURN_PER_FRAME)


def _path(
    rng: np.random.Generator, broad: BroadRoom, kind: str, view: str, xy: np.ndarray
) -> KeyframedPath:
    """Complete horizontal positions ``xy`` (N, 2) at the dense samples into a path: view
    yaw, height, pitch and roll."""
    yaw = _yaw_curve(rng, broad, view, kind, xy)
    z_lo, z_hi = CAMERA_HEIGHT_RANGE
    zm = u(rng, z_lo + 0.05, z_hi - 0.05)
    za = u(rng, 0.0, min(0.1, zm - z_lo - 0.01, z_hi - zm - 0.01))
    z = zm + _sine(rng, za, (0.5, 2.0))(_DENSE)
    if kind == "walk":  # the bob of steps
        bob = min(0.02, zm - za - z_lo - 0.005, z_hi - zm - za - 0.005)
        z = z + _sine(rng, max(bob, 0.0), (5.0, 10.0))(_DENSE)
    pitch_mean = -u(rng, 0.1, 0.5) * (0.6 + 0.4 * (zm - z_lo) / (z_hi - z_lo))
    pitch = pitch_mean + _sine(rng, u(rng, 0.0, 0.08), (0.5, 2.0))(_DENSE)
    roll = u(rng, -0.04, 0.04) + _sine(rng, u(rng, 0.0, 0.03), (0.5, 2.0))(_DENSE)
    idx = np.linspace(0, len(_DENSE) - 1, KNOTS).round().astype(np.int64)
    knots = np.stack([xy[idx, 0], xy[idx, 1], z[idx], yaw[idx], pitch[idx], roll[idx]], axis=1)
    return KeyframedPath(knots, kind, view)


def sample_broad_path(rng: np.random.Generator, broad: BroadRoom) -> KeyframedPath:
    """Draw a scan path inside ``broad`` (its kind, aim, height and motions); falls back to a
    slow pan at the centre of the largest floor rectangle when twenty draws all fail."""
    for _ in range(20):
        kind = pick(rng, PATH_KINDS, (0.3, 0.2, 0.3, 0.2))
        view = (
            "across"
            if kind == "pan"
            else pick(rng, VIEW_KINDS, (0.6, 0.25, 0.15) if kind != "walk" else (0.65, 0.35, 0.0))
        )
        path = _path(rng, broad, kind, view, _xy_curve(rng, broad, kind)(_DENSE))
        if _valid(broad, path._eval(_DENSE)):
            return path
    r = broad.floor_rects
    x0, y0, x1, y1 = r[int(np.argmax((r[:, 2] - r[:, 0]) * (r[:, 3] - r[:, 1])))]
    xy = np.array([(x0 + x1) / 2, (y0 + y1) / 2]) + 0.05 * np.stack(
        [np.sin(2 * np.pi * _DENSE), np.cos(2 * np.pi * _DENSE)], axis=1
    )
    return _path(rng, broad, "pan", "across", xy)
