"""Parts the broad grammars share: rods between two points, ellipsoids, rings of wall
segments, legs of several profiles, handles, cushions. All lengths metres, in the object's own
frame (x forward, y left, z up), added to a :class:`synth.shapes.MeshBuilder`.
"""

from __future__ import annotations

import functools

import numpy as np
import trimesh

from synth.shapes import MeshBuilder, rot_z


def u(rng: np.random.Generator, lo: float, hi: float) -> float:
    """One uniform draw in [lo, hi) as a float."""
    return float(rng.uniform(lo, hi))


def pick(
    rng: np.random.Generator, options: tuple[str, ...], p: tuple[float, ...] | None = None
) -> str:
    """One of ``options``, with relative weights ``p`` (uniform when None)."""
    probs = None if p is None else np.asarray(p, dtype=np.float64) / np.sum(p)
    return options[int(rng.choice(len(options), p=probs))]


@functools.cache
def _sphere_template() -> tuple[np.ndarray, np.ndarray]:
    m = trimesh.creation.icosphere(subdivisions=1, radius=1.0)
    return np.asarray(m.vertices, dtype=np.float64), np.asarray(m.faces, dtype=np.int64)


def align_z(direction: np.ndarray) -> np.ndarray:
    """(3, 3) rotation taking +z to the unit vector along ``direction`` (3,)."""
    d = np.asarray(direction, dtype=np.float64)
    d = d / np.linalg.norm(d)
    axis = np.cross([0.0, 0.0, 1.0], d)
    s, c = np.linalg.norm(axis), float(d[2])
    if s < 1e-12:
        return np.eye(3) if c > 0 else np.diag([1.0, -1.0, -1.0])
    k = axis / s
    K = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    return np.eye(3) + s * K + (1 - c) * K @ K


def rod(
    b: MeshBuilder, p0, p1, radius: float, mat: int, sections: int = 10, square: bool = False
) -> None:
    """A round (or square) bar of ``radius`` (half-width) from point p0 to p1 (3,)."""
    p0, p1 = np.asarray(p0, dtype=np.float64), np.asarray(p1, dtype=np.float64)
    length = float(np.linalg.norm(p1 - p0))
    R = align_z(p1 - p0)
    if square:
        b.box((2 * radius, 2 * radius, length), (p0 + p1) / 2, mat, rot=R)
    else:
        b.cylinder(radius, length, (p0 + p1) / 2, mat, rot=R, sections=sections)


def ellipsoid(b: MeshBuilder, radii, center, mat: int, rot: np.ndarray | None = None) -> None:
    """An ellipsoid of semi-axes ``radii`` (3,) at ``center`` (an 80-face icosphere)."""
    v, f = _sphere_template()
    v = v * np.asarray(radii, dtype=np.float64)
    if rot is not None:
        v = v @ rot.T
    b.add(v + np.asarray(center, dtype=np.float64), f, mat)


def ring(
    b: MeshBuilder,
    rx: float,
    ry: float,
    thickness: float,
    height: float,
    z0: float,
    mat: int,
    segments: int = 20,
    top_scale: float = 1.0,
) -> None:
    """A hollow elliptic wall: ``segments`` boxes around the ellipse of semi-axes (rx, ry)
    (outer), ``thickness`` thick, from z0 to z0 + height, optionally flaring by ``top_scale``."""
    for k in range(segments):
        a0, a1 = 2 * np.pi * k / segments, 2 * np.pi * (k + 1) / segments
        am = (a0 + a1) / 2
        r_in = np.array([rx - thickness / 2, ry - thickness / 2])
        p0 = r_in * [np.cos(a0), np.sin(a0)]
        p1 = r_in * [np.cos(a1), np.sin(a1)]
        mid = (p0 + p1) / 2
        length = float(np.linalg.norm(p1 - p0)) * 1.08
        tangent = np.arctan2(p1[1] - p0[1], p1[0] - p0[0])
        centre = np.array([mid[0], mid[1], z0 + height / 2])
        if top_scale != 1.0:  # lean the segment outwards
            lean = np.arctan2((top_scale - 1) * np.hypot(*mid), height)
            n = np.array([np.cos(am), np.sin(am)])
            centre[:2] += n * (top_scale - 1) * np.hypot(*mid) / 2
            R = rot_z(tangent) @ _rot_x(lean)
        else:
            R = rot_z(tangent)
        b.box((length, thickness, height), centre, mat, rot=R)


def _rot_x(a: float) -> np.ndarray:
    c, s = np.cos(a), np.sin(a)
    return np.array([[1.0, 0.0, 0.0], [0.0, c, -s], [0.0, s, c]])


def leg(
    b: MeshBuilder,
    rng: np.random.Generator,
    profile: str,
    x: float,
    y: float,
    height: float,
    width: float,
    mat: int,
    splay: tuple[float, float] = (0.0, 0.0),
) -> None:
    """A leg standing on the floor at (x, y) up to ``height``: profile "square", "round",
    "tapered" (narrowing downwards), "turned" (stacked discs and spindles) or "splayed" (a
    round leg whose foot is pushed out by ``splay`` (dx, dy))."""
    if profile == "square":
        b.box((width, width, height), (x, y, height / 2), mat)
    elif profile == "round":
        b.cylinder(width / 2, height, (x, y, height / 2), mat, sections=12)
    elif profile == "tapered":
        b.cylinder(width * 0.3, height, (x, y, height / 2), mat, sections=12, top_scale=1.0 / 0.6)
    elif profile == "turned":
        z = 0.0
        for frac, r in ((0.12, 0.42), (0.1, 0.55), (0.46, 0.32), (0.08, 0.5), (0.24, 0.42)):
            h = frac * height
            b.cylinder(width * r, h, (x, y, z + h / 2), mat, sections=12)
            z += h
    else:  # splayed
        rod(b, (x + splay[0], y + splay[1], 0.0), (x, y, height), width / 2, mat)


def handle(
    b: MeshBuilder,
    kind: str,
    x: float,
    y: float,
    z: float,
    mat: int,
    length: float = 0.12,
    vertical: bool = False,
) -> None:
    """A handle on a front facing +x at (x, y, z) (x = the front's surface): "bar", "knob",
    "cup" (a half pull), "recess" (a dark slot, mat should be dark) or "none"."""
    if kind == "bar":
        size = (0.012, 0.012, length) if vertical else (0.012, length, 0.012)
        b.box(size, (x + 0.022, y, z), mat)
        for s in (-1, 1):
            off = (0, 0, s * length * 0.4) if vertical else (0, s * length * 0.4, 0)
            b.box((0.022, 0.01, 0.01), (x + 0.011, y + off[1], z + off[2]), mat)
    elif kind == "knob":
        b.cylinder(0.014, 0.025, (x + 0.0125, y, z), mat, rot=_rot_y(np.pi / 2), sections=10)
    elif kind == "cup":
        b.box((0.015, length * 0.6, 0.025), (x + 0.0075, y, z), mat)
    elif kind == "recess":
        size = (0.004, 0.012, length) if vertical else (0.004, length, 0.012)
        b.box(size, (x + 0.002, y, z), mat)


def _rot_y(a: float) -> np.ndarray:
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])


def cushion(b: MeshBuilder, size, center, mat: int, puff: float = 0.0) -> None:
    """A seat or back cushion: a box, puffed (> 0) by a flattened ellipsoid on its top."""
    size = np.asarray(size, dtype=np.float64)
    center = np.asarray(center, dtype=np.float64)
    if puff <= 0:
        b.box(size, center, mat)
        return
    core = size.copy()
    core[2] *= 1 - puff
    b.box(core, center - [0, 0, size[2] * puff / 2], mat)
    ellipsoid(
        b,
        (size[0] * 0.48, size[1] * 0.48, size[2] * puff),
        center + [0, 0, size[2] / 2 - size[2] * puff],
        mat,
    )


def pillow(
    b: MeshBuilder,
    rng: np.random.Generator,
    size,
    center,
    mat: int,
    tilt: float = 0.0,
    yaw: float = 0.0,
) -> None:
    """A throw or bed pillow: a flattened ellipsoid over a thin box, tilted about y."""
    R = rot_z(yaw) @ _rot_y(tilt)
    sx, sy, sz = size
    b.box((sx * 0.9, sy * 0.9, sz * 0.5), center, mat, rot=R)
    ellipsoid(b, (sx * 0.5, sy * 0.5, sz * 0.5), center, mat, rot=R)
