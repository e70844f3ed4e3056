"""Procedural mesh families of the nine classes, built from boxes and cylinders at real sizes.

Every builder takes a ``numpy.random.Generator`` and returns a :class:`ShapeMesh` in the
object's own frame: **x forward** (the side one uses: a chair's seat front, a screen's face,
a bed's foot, a cabinet's doors), **y left**, **z up**, metres. The mesh is recentred so that
its tight axis-aligned box in that frame is centred on the z axis with its bottom at z = 0;
hence the object's oriented box is ``size = extents`` and, once placed at (x, y, z0) with a
yaw, ``center = (x, y, z0 + dz / 2)``.

Families and their variants (the ``variant`` string names the choices made):

- chair: four legs / pedestal (office star base) / sled runners; solid, slatted, ladder or
  rounded back, tilted or upright; with or without arms.
- table: rectangular on legs, trestle, desk with a drawer pedestal, round on a pedestal,
  round on legs, low coffee table (optionally with a lower shelf).
- monitor: a thin screen on a neck with a plate, disc or V-shaped foot, flat or bulged back.
- sofa: straight (0, 1 or 2 arms, 1 to 3 seat cushions) or L-shaped with a chaise; on legs
  or a plinth.
- bed: single to king size, with or without head- and footboard, on legs or a base.
- trashbin: round or square, straight or tapered, open, with a rim, or with a lid and pedal.
- bathtub: built-in with an apron or freestanding on feet, with or without a faucet.
- bookshelf: 1 to 6 shelves, open or closed back, optional divider, optional books.
- cabinet: low, tall or nightstand; doors, drawers or both; plinth, legs or none; optional top.
"""

from __future__ import annotations

import functools
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
import trimesh

from runtime.scene import CLASSES
from synth import materials as mt
from synth.materials import Material


@dataclass(frozen=True, eq=False)
class ShapeMesh:
    """One procedural object in its own frame (x forward, y left, z up; metres).

    vertices: (V, 3) float64, tight box centred on the z axis, bottom at z = 0.
    faces: (F, 3) int64 indices into ``vertices``, outward-facing.
    face_material: (F,) int32 indices into ``materials``.
    top: "rect" or "disc" when the object is a table whose top can carry a monitor (the top
        covers the whole footprint, or its inscribed disc), else None.
    """

    label: str
    variant: str
    vertices: np.ndarray
    faces: np.ndarray
    face_material: np.ndarray
    materials: tuple[Material, ...]
    top: str | None = None

    @property
    def extents(self) -> np.ndarray:
        """(3,) float64 full size (dx, dy, dz) of the tight box, metres."""
        return self.vertices.max(axis=0) - self.vertices.min(axis=0)

    def mesh(self) -> trimesh.Trimesh:
        """The shape as a trimesh in its own frame (not merged, not processed)."""
        return trimesh.Trimesh(self.vertices, self.faces, process=False)


# --------------------------------------------------------------------------------------------
# Primitive assembly.


def rot_x(a: float) -> np.ndarray:
    """(3, 3) rotation by ``a`` radians about +x."""
    c, s = np.cos(a), np.sin(a)
    return np.array([[1.0, 0.0, 0.0], [0.0, c, -s], [0.0, s, c]])


def rot_y(a: float) -> np.ndarray:
    """(3, 3) rotation by ``a`` radians about +y."""
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])


def rot_z(a: float) -> np.ndarray:
    """(3, 3) rotation by ``a`` radians about +z (counter-clockwise seen from above)."""
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


@functools.cache
def _box_template() -> tuple[np.ndarray, np.ndarray]:
    m = trimesh.creation.box(extents=(1.0, 1.0, 1.0))
    return np.asarray(m.vertices, dtype=np.float64), np.asarray(m.faces, dtype=np.int64)


@functools.cache
def _cylinder_template(sections: int) -> tuple[np.ndarray, np.ndarray]:
    m = trimesh.creation.cylinder(radius=1.0, height=1.0, sections=sections)
    return np.asarray(m.vertices, dtype=np.float64), np.asarray(m.faces, dtype=np.int64)


class MeshBuilder:
    """Collects primitives (boxes, cylinders, quads), each with a material slot."""

    def __init__(self) -> None:
        self._verts: list[np.ndarray] = []
        self._faces: list[np.ndarray] = []
        self._mats: list[np.ndarray] = []
        self._count = 0

    def _add(self, verts: np.ndarray, faces: np.ndarray, mat: int) -> None:
        self._verts.append(verts)
        self._faces.append(faces + self._count)
        self._mats.append(np.full(len(faces), mat, dtype=np.int32))
        self._count += len(verts)

    def box(
        self,
        size: tuple[float, float, float] | np.ndarray,
        center: tuple[float, float, float] | np.ndarray,
        mat: int,
        rot: np.ndarray | None = None,
        top_scale: float = 1.0,
    ) -> None:
        """A box of full ``size`` (metres) at ``center``; ``rot`` (3, 3) turns it about its
        centre; ``top_scale`` widens (> 1) or narrows its top face in x and y (a taper)."""
        tv, tf = _box_template()
        v = tv * np.asarray(size, dtype=np.float64)
        if top_scale != 1.0:
            v[v[:, 2] > 0, :2] *= top_scale
        if rot is not None:
            v = v @ rot.T
        self._add(v + np.asarray(center, dtype=np.float64), tf, mat)

    def cylinder(
        self,
        radius: float | tuple[float, float],
        height: float,
        center: tuple[float, float, float] | np.ndarray,
        mat: int,
        rot: np.ndarray | None = None,
        sections: int = 24,
        top_scale: float = 1.0,
    ) -> None:
        """A z-axis cylinder (elliptic when ``radius`` is (rx, ry)) of ``height`` at ``center``,
        optionally turned by ``rot`` about its centre and tapered by ``top_scale``."""
        tv, tf = _cylinder_template(sections)
        rx, ry = (radius, radius) if np.ndim(radius) == 0 else radius  # type: ignore[misc]
        v = tv * np.array([rx, ry, height], dtype=np.float64)
        if top_scale != 1.0:
            v[v[:, 2] > 0, :2] *= top_scale
        if rot is not None:
            v = v @ rot.T
        self._add(v + np.asarray(center, dtype=np.float64), tf, mat)

    def add(self, vertices: np.ndarray, faces: np.ndarray, mat: int) -> None:
        """Any triangle mesh: vertices (V, 3) metres, faces (F, 3) int, outward-facing."""
        self._add(np.asarray(vertices, dtype=np.float64), np.asarray(faces, dtype=np.int64), mat)

    def quad(self, corners: np.ndarray | list, mat: int) -> None:
        """A single-sided quad over ``corners`` (4, 3), counter-clockwise seen from its front."""
        self._add(np.asarray(corners, dtype=np.float64), np.array([[0, 1, 2], [0, 2, 3]]), mat)

    def arrays(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Everything added so far, unmoved: vertices (V, 3) float64, faces (F, 3) int64,
        face materials (F,) int32."""
        return np.concatenate(self._verts), np.concatenate(self._faces), np.concatenate(self._mats)

    def build(
        self, label: str, variant: str, materials: list[Material], top: str | None = None
    ) -> ShapeMesh:
        """Assemble a ShapeMesh, recentred onto its tight box (centred on z, bottom at z = 0)."""
        verts = np.concatenate(self._verts)
        lo, hi = verts.min(axis=0), verts.max(axis=0)
        shift = np.array([-(lo[0] + hi[0]) / 2, -(lo[1] + hi[1]) / 2, -lo[2]])
        return ShapeMesh(
            label=label,
            variant=variant,
            vertices=verts + shift,
            faces=np.concatenate(self._faces),
            face_material=np.concatenate(self._mats),
            materials=tuple(materials),
            top=top,
        )


def _u(rng: np.random.Generator, lo: float, hi: float) -> float:
    return float(rng.uniform(lo, hi))


def _pick(rng: np.random.Generator, options: tuple[str, ...], p: tuple[float, ...] | None = None):
    probs = None if p is None else np.asarray(p, dtype=np.float64) / np.sum(p)
    return options[int(rng.choice(len(options), p=probs))]


# --------------------------------------------------------------------------------------------
# Families.


def make_chair(rng: np.random.Generator) -> ShapeMesh:
    """A chair: seat 0.40-0.56 m wide at 0.42-0.50 m, overall 0.75-1.05 m high."""
    b = MeshBuilder()
    base = _pick(rng, ("four_legs", "pedestal", "sled"), (0.55, 0.3, 0.15))
    back = _pick(rng, ("solid", "slats", "ladder", "rounded"))
    arms = rng.random() < (0.6 if base == "pedestal" else 0.3)
    frame = mt.metal(rng) if base != "four_legs" or rng.random() < 0.3 else mt.wood(rng)
    seat_mat = mt.fabric(rng) if rng.random() < 0.6 else frame
    mats = [frame, seat_mat]
    w, d = _u(rng, 0.40, 0.56), _u(rng, 0.40, 0.54)
    sh, st = _u(rng, 0.42, 0.50), _u(rng, 0.03, 0.08)
    b.box((d, w, st), (0, 0, sh - st / 2), 1)
    under = sh - st  # height of the seat's underside

    if base == "four_legs":
        lt = _u(rng, 0.025, 0.045)
        inset = _u(rng, 0.0, 0.03)
        round_legs = rng.random() < 0.4
        for sx in (-1, 1):
            for sy in (-1, 1):
                c = (sx * (d / 2 - lt / 2 - inset), sy * (w / 2 - lt / 2 - inset), under / 2)
                if round_legs:
                    b.cylinder(lt / 2, under, c, 0, sections=12)
                else:
                    b.box((lt, lt, under), c, 0)
        if rng.random() < 0.4:  # stretchers between the legs
            for sy in (-1, 1):
                b.box(
                    (d - 2 * inset - lt, lt * 0.6, lt * 0.6),
                    (0, sy * (w / 2 - lt / 2 - inset), 0.15),
                    0,
                )
    elif base == "pedestal":
        star = _u(rng, 0.25, 0.32)
        col_r = _u(rng, 0.022, 0.035)
        b.box((0.2, 0.2, 0.05), (0, 0, under - 0.025), 0)
        b.cylinder(col_r, under - 0.05 - 0.06, (0, 0, 0.06 + (under - 0.11) / 2), 0, sections=16)
        n_arms = 5
        a0 = _u(rng, 0, 2 * np.pi / n_arms)
        for k in range(n_arms):
            a = a0 + 2 * np.pi * k / n_arms
            R = rot_z(a)
            b.box((star, 0.04, 0.03), R @ np.array([star / 2, 0, 0.065]), 0, rot=R)
            b.cylinder(0.025, 0.05, R @ np.array([star - 0.02, 0, 0.025]), 0, sections=10)
    else:  # sled
        for sy in (-1, 1):
            y = sy * (w / 2 - 0.02)
            b.box((d + 0.04, 0.025, 0.02), (0, y, 0.01), 0)
            for sx in (-1, 1):
                b.box(
                    (0.025, 0.025, under - 0.02),
                    (sx * (d / 2 - 0.03), y, 0.02 + (under - 0.02) / 2),
                    0,
                )

    bh, bt = _u(rng, 0.30, 0.55), _u(rng, 0.02, 0.05)
    R = rot_y(-_u(rng, 0.0, 0.2)) if rng.random() < 0.7 else np.eye(3)
    pivot = np.array([-d / 2 + bt / 2, 0.0, sh])

    def back_box(size: tuple[float, float, float], local: tuple[float, float, float]) -> None:
        b.box(size, pivot + R @ np.asarray(local), 1 if back in ("solid", "rounded") else 0, rot=R)

    if back == "solid":
        back_box((bt, w * _u(rng, 0.85, 1.0), bh), (0, 0, bh / 2))
    elif back == "rounded":
        b.cylinder(
            (bh / 2, w * _u(rng, 0.42, 0.5)),
            bt,
            pivot + R @ np.array([0, 0, bh / 2]),
            1,
            rot=R @ rot_y(np.pi / 2),
        )
    else:
        for sy in (-1, 1):
            back_box((bt, 0.03, bh), (0, sy * (w / 2 - 0.015), bh / 2))
        if back == "slats":
            back_box((bt, w, 0.06), (0, 0, bh - 0.03))
            n = int(rng.integers(3, 7))
            sw = _u(rng, 0.015, 0.035)
            for y in np.linspace(-(w / 2 - 0.06), w / 2 - 0.06, n):
                back_box((bt * 0.7, sw, bh - 0.06), (0, float(y), (bh - 0.06) / 2))
        else:  # ladder
            n = int(rng.integers(2, 5))
            rh = _u(rng, 0.04, 0.07)
            for z in np.linspace(bh - rh / 2, bh * 0.35, n):
                back_box((bt, w - 0.06, rh), (0, 0, float(z)))

    if arms:
        aw, az = _u(rng, 0.04, 0.08), sh + _u(rng, 0.17, 0.25)
        al = d * _u(rng, 0.7, 0.95)
        for sy in (-1, 1):
            y = sy * (w / 2 + aw / 2)
            b.box((al, aw, 0.03), (-d / 2 + al / 2, y, az), 0)
            b.box((0.03, aw * 0.6, az - sh), (-d / 2 + al - 0.04, y, sh + (az - sh) / 2 - 0.015), 0)
    return b.build("chair", f"{base}/{back}/{'arms' if arms else 'no_arms'}", mats)


def make_table(rng: np.random.Generator) -> ShapeMesh:
    """A table: dining, desk or coffee; rectangular or round; 0.38-0.78 m high."""
    b = MeshBuilder()
    kind = _pick(
        rng,
        ("rect_legs", "rect_trestle", "desk", "round_pedestal", "round_legs", "coffee"),
        (0.25, 0.1, 0.2, 0.15, 0.12, 0.18),
    )
    top = mt.wood(rng) if rng.random() < 0.75 else mt.paint(rng, light=rng.random() < 0.7)
    legs = mt.metal(rng) if rng.random() < 0.45 else top
    mats = [top, legs]
    tt = _u(rng, 0.025, 0.05)
    if kind in ("round_pedestal", "round_legs"):
        D = _u(rng, 0.6, 1.2) if kind == "round_pedestal" else _u(rng, 0.7, 1.3)
        h = _u(rng, 0.70, 0.76)
        b.cylinder(D / 2, tt, (0, 0, h - tt / 2), 0, sections=32)
        if kind == "round_pedestal":
            r = _u(rng, 0.035, 0.07)
            b.cylinder(r, h - tt - 0.03, (0, 0, 0.03 + (h - tt - 0.03) / 2), 1, sections=16)
            if rng.random() < 0.5:
                b.cylinder(D * _u(rng, 0.25, 0.33), 0.03, (0, 0, 0.015), 1, sections=24)
                sub = "disc_base"
            else:
                fl = D * _u(rng, 0.55, 0.7)
                for a in (0.0, np.pi / 2):
                    b.box((fl, 0.06, 0.04), (0, 0, 0.02), 1, rot=rot_z(a))
                sub = "cross_feet"
        else:
            n = int(rng.integers(3, 5))
            rr = D / 2 * _u(rng, 0.55, 0.75)
            lr = _u(rng, 0.018, 0.03)
            a0 = _u(rng, 0, np.pi)
            for k in range(n):
                a = a0 + 2 * np.pi * k / n
                b.cylinder(
                    lr, h - tt, (rr * np.cos(a), rr * np.sin(a), (h - tt) / 2), 1, sections=12
                )
            sub = f"{n}_legs"
        return b.build("table", f"{kind}/{sub}", mats, top="disc")

    if kind == "desk":
        L, W, h = _u(rng, 1.0, 1.8), _u(rng, 0.55, 0.8), _u(rng, 0.72, 0.77)
        b.box((W, L, tt), (0, 0, h - tt / 2), 0)
        pw = _u(rng, 0.38, 0.45)
        side = 1 if rng.random() < 0.5 else -1
        py = side * (L / 2 - pw / 2 - 0.01)
        b.box((W - 0.04, pw, h - tt), (-0.01, py, (h - tt) / 2), 0)
        n = int(rng.integers(2, 5))
        dh = (h - tt - 0.02) / n
        for k in range(n):
            z = 0.01 + dh * (k + 0.5)
            b.box((0.018, pw - 0.01, dh - 0.006), (W / 2 - 0.03 + 0.009, py, z), 1)
            b.box((0.01, pw * 0.35, 0.015), (W / 2 - 0.007, py, z + dh * 0.25), 1)
        ly = -side * (L / 2 - 0.03)
        if rng.random() < 0.5:
            b.box((W - 0.04, 0.03, h - tt), (0, ly, (h - tt) / 2), 0)
            sub = "panel_leg"
        else:
            for sx in (-1, 1):
                b.box((0.04, 0.04, h - tt), (sx * (W / 2 - 0.04), ly, (h - tt) / 2), 1)
            sub = "two_legs"
        if rng.random() < 0.6:
            b.box(
                (0.018, L - pw - 0.08, (h - tt) * 0.5),
                (-W / 2 + 0.03, -side * 0.5 * (pw + 0.02), h - tt - (h - tt) * 0.25),
                0,
            )
            sub += "/modesty_panel"
        return b.build("table", f"desk/{sub}", mats, top="rect")

    if kind == "coffee":
        L, W, h = _u(rng, 0.8, 1.3), _u(rng, 0.45, 0.75), _u(rng, 0.38, 0.5)
    elif kind == "rect_trestle":
        L, W, h = _u(rng, 1.2, 2.0), _u(rng, 0.7, 1.0), _u(rng, 0.72, 0.77)
    else:
        L, W, h = _u(rng, 0.9, 1.8), _u(rng, 0.6, 1.0), _u(rng, 0.70, 0.78)
    b.box((L, W, tt), (0, 0, h - tt / 2), 0)
    if kind == "rect_trestle":
        pt = _u(rng, 0.04, 0.07)
        for sx in (-1, 1):
            x = sx * (L / 2 - _u(rng, 0.12, 0.2))
            b.box((pt, W * 0.7, h - tt - 0.07), (x, 0, 0.07 + (h - tt - 0.07) / 2), 1)
            b.box((0.08, W * 0.85, 0.07), (x, 0, 0.035), 1)
        b.box((L - 0.5, 0.05, 0.08), (0, 0, (h - tt) * 0.45), 1)
        return b.build("table", "rect_trestle", mats, top="rect")

    sub = "legs"
    lt = _u(rng, 0.035, 0.07)
    inset = _u(rng, 0.01, 0.08)
    if kind == "coffee" and rng.random() < 0.3:
        for sx in (-1, 1):
            b.box((0.04, W - 0.02, h - tt), (sx * (L / 2 - 0.03), 0, (h - tt) / 2), 0)
        sub = "slab_sides"
    else:
        round_legs = rng.random() < 0.35
        for sx in (-1, 1):
            for sy in (-1, 1):
                c = (sx * (L / 2 - lt / 2 - inset), sy * (W / 2 - lt / 2 - inset), (h - tt) / 2)
                if round_legs:
                    b.cylinder(lt / 2, h - tt, c, 1, sections=12)
                else:
                    b.box((lt, lt, h - tt), c, 1)
        if kind == "rect_legs" and rng.random() < 0.5:
            ah = _u(rng, 0.06, 0.1)
            for sy in (-1, 1):
                b.box(
                    (L - 2 * inset - 2 * lt, 0.02, ah),
                    (0, sy * (W / 2 - inset - lt / 2), h - tt - ah / 2),
                    0,
                )
            sub += "/apron"
    if kind == "coffee" and rng.random() < 0.5:
        b.box((L - 2 * inset - 0.02, W - 2 * inset - 0.02, 0.02), (0, 0, _u(rng, 0.08, 0.15)), 0)
        sub += "/shelf"
    return b.build("table", f"{kind}/{sub}", mats, top="rect")


def make_monitor(rng: np.random.Generator) -> ShapeMesh:
    """A computer monitor: a 0.42-0.72 m wide thin screen on a stand, 0.33-0.65 m high."""
    b = MeshBuilder()
    frame = mt.plastic(rng)
    mats = [frame, mt.screen(rng)]
    sw = _u(rng, 0.42, 0.72)
    sh = sw * _u(rng, 0.55, 0.66)
    st = _u(rng, 0.012, 0.03)
    bezel = _u(rng, 0.006, 0.025)
    stand = _pick(rng, ("plate", "disc", "v_feet"))
    back = _pick(rng, ("flat", "bulge"), (0.5, 0.5))
    foot_h = 0.015
    nh = _u(rng, 0.05, 0.16)  # gap from the foot to the screen's lower edge
    z_mid = foot_h + nh + sh / 2
    b.box((st, sw, sh), (0, 0, z_mid), 0)
    b.box((0.002, sw - 2 * bezel, sh - 2 * bezel), (st / 2 + 0.001, 0, z_mid), 1)
    x_back = -st / 2
    if back == "bulge":
        bd = _u(rng, 0.02, 0.05)
        b.box((bd, sw * _u(rng, 0.4, 0.7), sh * _u(rng, 0.4, 0.7)), (x_back - bd / 2, 0, z_mid), 0)
        x_back -= bd
    nt, nw = _u(rng, 0.02, 0.035), _u(rng, 0.04, 0.08)
    nx = x_back - nt / 2
    b.box((nt, nw, z_mid - foot_h), (nx, 0, foot_h + (z_mid - foot_h) / 2), 0)
    if stand == "plate":
        fd, fw = _u(rng, 0.14, 0.24), _u(rng, 0.16, 0.3)
        b.box((fd, fw, foot_h), (nx + fd * 0.2, 0, foot_h / 2), 0)
    elif stand == "disc":
        b.cylinder(_u(rng, 0.08, 0.12), foot_h, (nx + 0.02, 0, foot_h / 2), 0, sections=24)
    else:
        fl = _u(rng, 0.16, 0.24)
        for sy in (-1, 1):
            a = sy * _u(rng, 0.4, 0.7)
            R = rot_z(a)
            b.box(
                (fl, 0.03, foot_h),
                np.array([nx, 0, foot_h / 2]) + R @ np.array([fl / 2, 0, 0]),
                0,
                rot=R,
            )
    return b.build("monitor", f"{stand}/{back}", mats)


def make_sofa(rng: np.random.Generator) -> ShapeMesh:
    """A sofa: straight 1.4-2.4 m or L-shaped, 0.8-1.0 m deep, 0.72-0.95 m high."""
    b = MeshBuilder()
    shape = _pick(rng, ("straight", "l_shaped"), (0.65, 0.35))
    body = mt.fabric(rng)
    cushion = body if rng.random() < 0.6 else mt.fabric(rng)
    legs_mat = mt.wood(rng) if rng.random() < 0.5 else mt.metal(rng)
    mats = [body, cushion, legs_mat]
    W = _u(rng, 1.4, 2.4) if shape == "straight" else _u(rng, 1.8, 2.8)
    D, sh, bh = _u(rng, 0.8, 1.0), _u(rng, 0.38, 0.46), _u(rng, 0.72, 0.95)
    ct, bt = _u(rng, 0.1, 0.18), _u(rng, 0.15, 0.25)
    aw, ah = _u(rng, 0.1, 0.25), _u(rng, 0.55, 0.7)
    n_arms = 2 if shape == "l_shaped" else int(rng.choice(3, p=[0.1, 0.15, 0.75]))
    arm_sides = {0: (), 1: (int(rng.choice([-1, 1])),), 2: (-1, 1)}[n_arms]
    on_legs = rng.random() < 0.5
    z0 = _u(rng, 0.06, 0.15) if on_legs else 0.0
    base_top = sh - ct
    b.box((D, W, base_top - z0), (0, 0, z0 + (base_top - z0) / 2), 0)
    b.box((bt, W, bh - z0), (-D / 2 + bt / 2, 0, z0 + (bh - z0) / 2), 0)
    chaise = 0
    ext = 0.0
    if shape == "l_shaped":
        chaise = int(rng.choice([-1, 1]))
        ext = _u(rng, 0.6, 1.0)
        cw = _u(rng, 0.7, 1.0)
        cy = chaise * (W / 2 - aw - cw / 2)
        b.box(
            (ext, cw + aw, base_top - z0),
            (D / 2 + ext / 2, chaise * (W / 2 - (cw + aw) / 2), z0 + (base_top - z0) / 2),
            0,
        )
        b.box((ext - 0.02, cw - 0.02, ct), (D / 2 + ext / 2 - 0.01, cy, base_top + ct / 2), 1)
    for sy in arm_sides:
        length = D + (ext if sy == chaise else 0.0)
        b.box(
            (length, aw, ah - z0),
            (-D / 2 + length / 2, sy * (W / 2 - aw / 2), z0 + (ah - z0) / 2),
            0,
        )
    left = W / 2 - (aw if 1 in arm_sides else 0.0)
    right = -W / 2 + (aw if -1 in arm_sides else 0.0)
    n = int(rng.integers(1, 4))
    cw_ = (left - right) / n
    for k in range(n):
        y = right + cw_ * (k + 0.5)
        b.box((D - bt - 0.02, cw_ - 0.012, ct), (bt / 2 - 0.01, y, base_top + ct / 2), 1)
        if rng.random() < 0.6:
            bct = _u(rng, 0.1, 0.16)
            b.box(
                (bct, cw_ - 0.02, (bh - sh) * 0.8),
                (-D / 2 + bt + bct / 2, y, sh + (bh - sh) * 0.4),
                1,
            )
    if on_legs:
        xs = (-D / 2 + 0.05, D / 2 + ext - 0.05) if ext else (-D / 2 + 0.05, D / 2 - 0.05)
        for x in xs:
            for y in (-W / 2 + 0.05, W / 2 - 0.05):
                b.cylinder(0.025, z0, (x, y, z0 / 2), 2, sections=10)
    return b.build(
        "sofa", f"{shape}/{n_arms}_arms/{n}_cushions/{'legs' if on_legs else 'plinth'}", mats
    )


def make_bed(rng: np.random.Generator) -> ShapeMesh:
    """A bed: single to king (0.9-1.95 m wide), 1.95-2.2 m long, head at -x."""
    b = MeshBuilder()
    size = _pick(rng, ("single", "double", "queen", "king"))
    W = {"single": (0.9, 1.0), "double": (1.35, 1.45), "queen": (1.5, 1.65), "king": (1.8, 1.95)}[
        size
    ]
    W_ = _u(rng, *W)
    L = _u(rng, 1.95, 2.15)
    frame = mt.wood(rng) if rng.random() < 0.6 else mt.fabric(rng)
    mats = [frame, mt.textile(rng), mt.textile(rng), mt.solid((0.92, 0.92, 0.9))]
    fh = _u(rng, 0.15, 0.35)
    on_legs = rng.random() < 0.5
    if on_legs:
        lh = _u(rng, 0.08, 0.15)
        b.box((L, W_, fh - lh), (0, 0, lh + (fh - lh) / 2), 0)
        for sx in (-1, 1):
            for sy in (-1, 1):
                b.box((0.05, 0.05, lh), (sx * (L / 2 - 0.05), sy * (W_ / 2 - 0.05), lh / 2), 0)
    else:
        b.box((L, W_, fh), (0, 0, fh / 2), 0)
    mth = _u(rng, 0.18, 0.3)
    mtop = fh + mth
    b.box((L - 0.04, W_ - 0.04, mth), (0, 0, fh + mth / 2), 3)
    bl = L * _u(rng, 0.55, 0.8)
    b.box((bl, W_ + 0.02, 0.03), (L / 2 - bl / 2, 0, mtop + 0.015), 1)
    if rng.random() < 0.6:
        b.box((0.02, W_ + 0.02, mth * 0.8), (L / 2 + 0.01, 0, mtop - mth * 0.4), 1)
    n_p = 1 if W_ < 1.2 else 2
    pw = (W_ - 0.1) / n_p
    for k in range(n_p):
        y = -W_ / 2 + 0.05 + pw * (k + 0.5)
        b.box(
            (_u(rng, 0.32, 0.45), pw - 0.05, _u(rng, 0.1, 0.15)), (-L / 2 + 0.25, y, mtop + 0.06), 2
        )
    head = rng.random() < 0.75
    foot = rng.random() < 0.3
    if head:
        ht = _u(rng, 0.04, 0.1)
        hh = _u(rng, 0.8, 1.3)
        b.box((ht, W_ + _u(rng, 0.0, 0.1), hh), (-L / 2 - ht / 2, 0, hh / 2), 0)
    if foot:
        ft = _u(rng, 0.04, 0.08)
        fz = max(mtop + 0.05, _u(rng, 0.4, 0.6))
        b.box((ft, W_, fz), (L / 2 + ft / 2 + 0.02, 0, fz / 2), 0)
    variant = (
        f"{size}/{'headboard' if head else 'no_headboard'}/"
        f"{'footboard' if foot else 'no_footboard'}/{'legs' if on_legs else 'base'}"
    )
    return b.build("bed", variant, mats)


def make_trashbin(rng: np.random.Generator) -> ShapeMesh:
    """A waste bin: round (r 0.11-0.2 m) or square (0.2-0.36 m), 0.28-0.7 m high."""
    b = MeshBuilder()
    shape = _pick(rng, ("round", "square"))
    body = mt.plastic(rng) if rng.random() < 0.65 else mt.metal(rng)
    mats = [body, mt.solid((0.05, 0.05, 0.05)), mt.metal(rng)]
    h = _u(rng, 0.28, 0.7)
    taper = _u(rng, 1.05, 1.2) if rng.random() < 0.5 else 1.0
    top = _pick(rng, ("open", "rim", "lid"), (0.4, 0.3, 0.3))
    if shape == "round":
        r = _u(rng, 0.11, 0.2)
        b.cylinder(r, h, (0, 0, h / 2), 0, sections=24, top_scale=taper)
        rt = r * taper
        if top == "lid":
            lh = _u(rng, 0.03, 0.06)
            b.cylinder(
                rt * 1.03, lh, (0, 0, h + lh / 2), 2 if rng.random() < 0.5 else 0, sections=24
            )
        else:
            if top == "rim":
                b.cylinder(rt + 0.01, 0.02, (0, 0, h - 0.01), 0, sections=24)
            b.cylinder(rt * 0.9, 0.002, (0, 0, h + 0.001), 1, sections=24)
        size_xy = 2 * r
    else:
        wx, wy = _u(rng, 0.2, 0.36), _u(rng, 0.2, 0.36)
        b.box((wx, wy, h), (0, 0, h / 2), 0, top_scale=taper)
        if top == "lid":
            lh = _u(rng, 0.03, 0.06)
            b.box((wx * taper + 0.01, wy * taper + 0.01, lh), (0, 0, h + lh / 2), 2)
        else:
            if top == "rim":
                b.box((wx * taper + 0.02, wy * taper + 0.02, 0.02), (0, 0, h - 0.01), 0)
            b.box((wx * taper - 0.02, wy * taper - 0.02, 0.002), (0, 0, h + 0.001), 1)
        size_xy = wx
    if top == "lid" and rng.random() < 0.5:
        b.box((0.05, 0.08, 0.02), (size_xy / 2 + 0.02, 0, 0.02), 2)
        top = "lid_pedal"
    return b.build("trashbin", f"{shape}/{'tapered' if taper > 1 else 'straight'}/{top}", mats)


def make_bathtub(rng: np.random.Generator) -> ShapeMesh:
    """A bathtub: 1.4-1.8 m long (along y), 0.68-0.85 m deep, 0.45-0.62 m high."""
    b = MeshBuilder()
    kind = _pick(rng, ("built_in", "freestanding"))
    tub = mt.porcelain(rng)
    apron = mt.paint(rng) if rng.random() < 0.5 else tub
    mats = [tub, apron, mt.metal(rng)]
    L, D, H = _u(rng, 1.4, 1.8), _u(rng, 0.68, 0.85), _u(rng, 0.45, 0.62)
    wt, btm = _u(rng, 0.06, 0.12), _u(rng, 0.05, 0.1)
    z0 = _u(rng, 0.08, 0.15) if kind == "freestanding" else 0.0
    hz = H - z0
    b.box((D, L, btm), (0, 0, z0 + btm / 2), 0)
    front = 1 if kind == "built_in" else 0
    b.box((wt, L, hz), (D / 2 - wt / 2, 0, z0 + hz / 2), front)
    b.box((wt, L, hz), (-D / 2 + wt / 2, 0, z0 + hz / 2), 0)
    for sy in (-1, 1):
        b.box((D - 2 * wt, wt, hz), (0, sy * (L / 2 - wt / 2), z0 + hz / 2), 0)
    sub = kind
    if kind == "freestanding":
        for sx in (-1, 1):
            for sy in (-1, 1):
                b.cylinder(
                    0.03, z0, (sx * (D / 2 - 0.1), sy * (L / 2 - 0.15), z0 / 2), 2, sections=10
                )
        if rng.random() < 0.5:
            b.box((D + 0.03, L + 0.03, 0.025), (0, 0, H - 0.0125), 0)
            sub += "/lip"
    if rng.random() < 0.7:
        end = int(rng.choice([-1, 1]))
        y = end * (L / 2 - wt / 2)
        b.cylinder(0.015, 0.15, (-D / 2 + wt / 2, y, H + 0.075), 2, sections=10)
        b.box((0.12, 0.025, 0.025), (-D / 2 + wt / 2 + 0.06, y, H + 0.14), 2)
        sub += "/faucet"
    return b.build("bathtub", sub, mats)


def make_bookshelf(rng: np.random.Generator) -> ShapeMesh:
    """A bookshelf: 0.5-1.2 m wide, 0.25-0.42 m deep, 0.75-2.0 m high, books optional."""
    b = MeshBuilder()
    frame = mt.wood(rng) if rng.random() < 0.7 else mt.paint(rng)
    book_mats = [mt.plastic(rng) if rng.random() < 0.3 else mt.fabric(rng) for _ in range(5)]
    mats = [frame, *book_mats]
    W, D, H = _u(rng, 0.5, 1.2), _u(rng, 0.25, 0.42), _u(rng, 0.75, 2.0)
    pt = _u(rng, 0.015, 0.03)
    plinth = _u(rng, 0.0, 0.08)
    for sy in (-1, 1):
        b.box((D, pt, H), (0, sy * (W / 2 - pt / 2), H / 2), 0)
    b.box((D, W - 2 * pt, pt), (0, 0, H - pt / 2), 0)
    if plinth > 0.02:
        b.box((0.02, W - 2 * pt, plinth), (D / 2 - 0.03, 0, plinth / 2), 0)
    b.box((D, W - 2 * pt, pt), (0, 0, plinth + pt / 2), 0)
    closed = rng.random() < 0.8
    back_t = 0.006 if closed else 0.0
    if closed:
        b.box(
            (back_t, W - 2 * pt, H - pt - plinth),
            (-D / 2 + back_t / 2, 0, plinth + (H - plinth) / 2),
            0,
        )
    inner_lo, inner_hi = plinth + pt, H - pt
    n = int(np.clip(round((inner_hi - inner_lo) / _u(rng, 0.28, 0.4)) - 1, 1, 6))
    levels = np.linspace(inner_lo, inner_hi, n + 2)[1:-1]
    for z in levels:
        b.box((D - back_t, W - 2 * pt, pt), (back_t / 2, 0, float(z)), 0)
    divider = W > 0.8 and rng.random() < 0.4
    if divider:
        b.box((D - back_t, pt, inner_hi - inner_lo), (back_t / 2, 0, (inner_lo + inner_hi) / 2), 0)
    bottoms = np.concatenate([[inner_lo], levels + pt / 2])
    tops = np.concatenate([levels - pt / 2, [inner_hi]])
    with_books = rng.random() < 0.75
    if with_books:
        cols = (
            [(-W / 2 + pt, 0.0 - pt / 2), (pt / 2, W / 2 - pt)]
            if divider
            else [(-W / 2 + pt, W / 2 - pt)]
        )
        for z_lo, z_hi in zip(bottoms, tops):
            gap = z_hi - z_lo
            if gap < 0.17:
                continue
            for y_lo, y_hi in cols:
                if rng.random() < 0.25:
                    continue
                y = y_lo + _u(rng, 0.0, 0.05)
                end = y_lo + (y_hi - y_lo) * _u(rng, 0.4, 1.0)
                while True:
                    bw = _u(rng, 0.015, 0.05)
                    if y + bw > min(end, y_hi - 0.002):
                        break
                    bh_ = _u(rng, 0.14, min(gap - 0.015, 0.32))
                    bd = _u(rng, 0.13, D - back_t - 0.02)
                    b.box(
                        (bd, bw - 0.001, bh_),
                        (D / 2 - 0.01 - bd / 2, y + bw / 2, z_lo + bh_ / 2),
                        1 + int(rng.integers(5)),
                    )
                    y += bw
                    if rng.random() < 0.05:
                        y += _u(rng, 0.03, 0.1)
    variant = (
        f"{n}_shelves/{'closed' if closed else 'open'}_back/"
        f"{'divider' if divider else 'single_bay'}/{'books' if with_books else 'empty'}"
    )
    return b.build("bookshelf", variant, mats)


def make_cabinet(rng: np.random.Generator) -> ShapeMesh:
    """A cabinet: low sideboard, tall wardrobe or nightstand, with doors and/or drawers."""
    b = MeshBuilder()
    kind = _pick(rng, ("low", "tall", "nightstand"), (0.5, 0.25, 0.25))
    fronts = _pick(rng, ("doors", "drawers", "mixed"))
    body = mt.wood(rng) if rng.random() < 0.5 else mt.paint(rng, light=rng.random() < 0.7)
    front = body if rng.random() < 0.6 else mt.paint(rng, light=rng.random() < 0.5)
    mats = [body, front, mt.metal(rng), mt.wood(rng)]
    if kind == "low":
        W, D, H = _u(rng, 0.5, 1.6), _u(rng, 0.35, 0.6), _u(rng, 0.5, 1.0)
    elif kind == "tall":
        W, D, H = _u(rng, 0.6, 1.2), _u(rng, 0.45, 0.62), _u(rng, 1.5, 2.0)
    else:
        W, D, H = _u(rng, 0.4, 0.55), _u(rng, 0.35, 0.45), _u(rng, 0.45, 0.65)
    base = _pick(rng, ("plinth", "legs", "none"), (0.45, 0.3, 0.25))
    z0 = _u(rng, 0.05, 0.12) if base != "none" else 0.0
    ft = 0.018
    top_t = 0.0
    if rng.random() < 0.4:
        top_t = _u(rng, 0.02, 0.04)
        b.box((D + 0.02, W + 0.02, top_t), (0.01, 0, H - top_t / 2), 3)
    bh = H - z0 - top_t
    b.box((D - ft, W, bh), (-ft / 2, 0, z0 + bh / 2), 0)
    if base == "plinth":
        b.box((D - ft - 0.05, W - 0.04, z0), (-ft / 2 - 0.02, 0, z0 / 2), 0)
    elif base == "legs":
        for sx in (-1, 1):
            for sy in (-1, 1):
                b.cylinder(
                    0.018, z0, (sx * (D / 2 - 0.05), sy * (W / 2 - 0.04), z0 / 2), 2, sections=10
                )
    x_front = D / 2 - ft / 2
    gap = 0.004

    def door_row(z_lo: float, z_hi: float) -> None:
        nd = 1 if W < 0.6 else (3 if W > 1.3 and rng.random() < 0.5 else 2)
        dw = W / nd
        for k in range(nd):
            y0 = -W / 2 + dw * k
            b.box((ft, dw - gap, z_hi - z_lo - gap), (x_front, y0 + dw / 2, (z_lo + z_hi) / 2), 1)
            hy = y0 + (dw - 0.05 if k % 2 == 0 else 0.05)
            hz = (z_lo + z_hi) / 2 if kind != "tall" else z_lo + 0.45 * (z_hi - z_lo)
            b.box(
                (0.02, 0.015, min(0.15, 0.5 * (z_hi - z_lo))), (x_front + ft / 2 + 0.01, hy, hz), 2
            )

    def drawer_rows(z_lo: float, z_hi: float, n: int) -> None:
        dh = (z_hi - z_lo) / n
        for k in range(n):
            zc = z_lo + dh * (k + 0.5)
            b.box((ft, W - gap, dh - gap), (x_front, 0, zc), 1)
            b.box((0.02, min(0.2, W * 0.3), 0.015), (x_front + ft / 2 + 0.01, 0, zc + dh * 0.2), 2)

    z_lo, z_hi = z0, z0 + bh
    if fronts == "doors":
        door_row(z_lo, z_hi)
        sub = "doors"
    elif fronts == "drawers":
        n = int(rng.integers(2, 6)) if kind != "nightstand" else int(rng.integers(1, 4))
        drawer_rows(z_lo, z_hi, n)
        sub = f"{n}_drawers"
    else:
        split = z_hi - min(0.2, bh * 0.3) if kind != "tall" else z_lo + bh * 0.3
        if kind == "tall":
            drawer_rows(z_lo, split, 2)
            door_row(split, z_hi)
        else:
            drawer_rows(split, z_hi, 1)
            door_row(z_lo, split)
        sub = "doors_drawers"
    return b.build("cabinet", f"{kind}/{sub}/{base}/{'top' if top_t else 'no_top'}", mats)


__all__ = ["CLASSES", "SHAPE_BUILDERS", "MeshBuilder", "ShapeMesh", "make_shape"]

SHAPE_BUILDERS: dict[str, Callable[[np.random.Generator], ShapeMesh]] = {
    "chair": make_chair,
    "table": make_table,
    "monitor": make_monitor,
    "sofa": make_sofa,
    "bed": make_bed,
    "trashbin": make_trashbin,
    "bathtub": make_bathtub,
    "bookshelf": make_bookshelf,
    "cabinet": make_cabinet,
}
"""One builder per class of the contract (``runtime.scene.CLASSES``), in its order."""


def make_shape(label: str, rng: np.random.Generator) -> ShapeMesh:
    """Draw one object of class ``label``; ValueError for a label outside CLASSES."""
    if label not in SHAPE_BUILDERS:
        raise ValueError(f"unknown class {label!r}; expected one of {', '.join(CLASSES)}")
    return SHAPE_BUILDERS[label](rng)
