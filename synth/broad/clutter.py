"""Clutter: things in a room that are no class of the contract -- boxes, plants, lamps,
rugs, pictures, mirrors, clocks, curtains, radiators, columns, doors' leaves, and small items
on tables and cabinets. They are rendered, occlude and have depth like anything else, but are
never annotated and never get a 2D box.

Each builder returns a :class:`ClutterShape`: a ``ShapeMesh`` labelled ``"clutter"`` (own
frame x forward, y left, z up, tight box centred on z with its bottom at 0, metres; the
first token of ``variant`` names the kind) and, for a lamp, where its bulb is in that frame.
Wall-hung pieces face +x and are at most ``WALL_DEPTH`` deep.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from synth.broad import materials as bm
from synth.broad.parts import ellipsoid, pick, rod, u
from synth.materials import Material
from synth.shapes import MeshBuilder, ShapeMesh, rot_y, rot_z

CLUTTER_LABEL = "clutter"
WALL_DEPTH = 0.018
"""Most that a wall-hung piece stands off its wall, metres (under the furniture's wall gap)."""


@dataclass(frozen=True, eq=False)
class ClutterShape:
    """A clutter mesh and, for a lamp, its bulb: (3,) float64 in the mesh's own frame."""

    shape: ShapeMesh
    bulb: np.ndarray | None = None


def _build(
    b: MeshBuilder,
    variant: str,
    mats: list[Material],
    bulb: tuple[float, float, float] | None = None,
) -> ClutterShape:
    verts, _, _ = b.arrays()
    lo, hi = verts.min(axis=0), verts.max(axis=0)
    shift = np.array([-(lo[0] + hi[0]) / 2, -(lo[1] + hi[1]) / 2, -lo[2]])
    shape = b.build(CLUTTER_LABEL, variant, mats)
    return ClutterShape(shape, None if bulb is None else np.asarray(bulb) + shift)


# --------------------------------------------------------------------------------------------
# On the floor.


def box_stack(rng: np.random.Generator) -> ClutterShape:
    """One to three cardboard or storage boxes stacked, each a little askew, taped."""
    b = MeshBuilder()
    mats = [
        bm.cardboard(rng),
        bm.cardboard(rng),
        bm.solid(np.array([0.75, 0.62, 0.42]) * u(rng, 0.8, 1.1)),
    ]
    w, d = u(rng, 0.3, 0.6), u(rng, 0.25, 0.5)
    z = 0.0
    n = int(rng.integers(1, 4))
    for k in range(n):
        h = u(rng, 0.18, 0.45)
        s = u(rng, 0.75, 1.0) if k else 1.0
        R = rot_z(u(rng, -0.2, 0.2) if k else 0.0)
        b.box(
            (d * s, w * s, h), (u(rng, -0.03, 0.03), u(rng, -0.03, 0.03), z + h / 2), k % 2, rot=R
        )
        b.box((d * s + 0.002, 0.05, 0.003), (0, 0, z + h + 0.0015), 2, rot=R)
        z += h
    return _build(b, f"boxes/{n}", mats)


def plant(rng: np.random.Generator, small: bool = False) -> ClutterShape:
    """A potted plant: a bush of leaf clumps, a tall plant with a stem, or a fan of long
    leaves; ``small`` for one on a table."""
    b = MeshBuilder()
    pot = (
        bm.paint(rng)
        if rng.random() < 0.5
        else (bm.stone(rng) if rng.random() < 0.5 else bm.wicker(rng))
    )
    mats = [
        pot,
        bm.solid(np.array([0.22, 0.16, 0.1])),
        bm.foliage(rng),
        bm.foliage(rng),
        bm.wood(rng),
    ]
    k = 0.35 if small else 1.0
    r, h = u(rng, 0.1, 0.22) * (0.6 if small else 1.0), u(rng, 0.2, 0.45) * (0.5 if small else 1)
    b.cylinder(
        r, h, (0, 0, h / 2), 0, sections=int(rng.choice([8, 12, 16])), top_scale=u(rng, 1.0, 1.3)
    )
    b.cylinder(r * 0.95, 0.01, (0, 0, h - 0.01), 1, sections=12)
    kind = pick(rng, ("bush", "tall", "fan"))
    if kind == "bush":
        for _ in range(int(rng.integers(4, 9))):
            rr = u(rng, 0.12, 0.3) * k
            c = (u(rng, -r, r), u(rng, -r, r), h + rr * u(rng, 0.5, 1.5))
            ellipsoid(
                b,
                (rr, rr, rr * u(rng, 0.7, 1.1)),
                c,
                2 + int(rng.integers(2)),
                rot=rot_z(u(rng, 0, 3)),
            )
    elif kind == "tall":
        th = u(rng, 0.6, 1.5) * k
        rod(b, (0, 0, h), (u(rng, -0.1, 0.1), u(rng, -0.1, 0.1), h + th), 0.02 * k + 0.004, 4)
        for _ in range(int(rng.integers(4, 10))):
            rr = u(rng, 0.1, 0.25) * k
            c = (u(rng, -0.25, 0.25) * k, u(rng, -0.25, 0.25) * k, h + th * u(rng, 0.55, 1.0))
            ellipsoid(b, (rr, rr, rr * 0.8), c, 2 + int(rng.integers(2)))
    else:
        n = int(rng.integers(7, 15))
        for j in range(n):
            a = 2 * np.pi * j / n + u(rng, -0.2, 0.2)
            length = u(rng, 0.4, 1.0) * k
            tilt = u(rng, 0.1, 0.6)
            R = rot_z(a) @ rot_y(tilt)
            c = np.array([0, 0, h]) + R @ np.array([0, 0, length / 2])
            b.box((0.012, u(rng, 0.04, 0.1) * k + 0.01, length), c, 2 + j % 2, rot=R)
    return _build(b, f"{'small_' if small else ''}plant/{kind}", mats)


def floor_lamp(rng: np.random.Generator) -> ClutterShape:
    """A floor lamp: a weighted base, a pole, a drum, cone or globe shade; its bulb just under
    the shade."""
    b = MeshBuilder()
    mats = [bm.metal(rng), bm.textile(rng) if rng.random() < 0.7 else bm.paint(rng, (0, 2))]
    H = u(rng, 1.3, 1.75)
    b.cylinder(u(rng, 0.12, 0.18), 0.03, (0, 0, 0.015), 0, sections=16)
    rod(b, (0, 0, 0.03), (0, 0, H - 0.2), 0.012, 0)
    shade = pick(rng, ("drum", "cone", "globe"))
    if shade == "globe":
        ellipsoid(b, (0.16, 0.16, 0.16), (0, 0, H - 0.16), 1)
        bulb = (0.0, 0.0, H - 0.36)
    else:
        sr = u(rng, 0.15, 0.25)
        b.cylinder(
            sr, 0.25, (0, 0, H - 0.125), 1, sections=18, top_scale=1.0 if shade == "drum" else 0.6
        )
        bulb = (0.0, 0.0, H - 0.3)
    return _build(b, f"floor_lamp/{shade}", mats, bulb)


def pouf(rng: np.random.Generator) -> ClutterShape:
    """A pouf or footstool: an upholstered drum or block, no back."""
    b = MeshBuilder()
    mats = [bm.upholstery(rng)]
    h = u(rng, 0.3, 0.45)
    if rng.random() < 0.5:
        b.cylinder(u(rng, 0.2, 0.3), h, (0, 0, h / 2), 0, sections=20)
        kind = "drum"
    else:
        s = u(rng, 0.4, 0.6)
        b.box((s, s * u(rng, 0.8, 1.2), h), (0, 0, h / 2), 0)
        kind = "block"
    return _build(b, f"pouf/{kind}", mats)


def fan(rng: np.random.Generator) -> ClutterShape:
    """A pedestal fan: base, pole, a round head with its guard."""
    b = MeshBuilder()
    mats = [bm.plastic(rng), bm.metal(rng)]
    H = u(rng, 0.9, 1.3)
    b.cylinder(0.16, 0.04, (0, 0, 0.02), 0, sections=16)
    rod(b, (0, 0, 0.04), (0, 0, H - 0.15), 0.015, 0)
    R = rot_y(np.pi / 2 - u(rng, 0.0, 0.3))
    b.cylinder(0.2, 0.1, (0.03, 0, H - 0.08), 1, rot=R, sections=20)
    b.box((0.14, 0.08, 0.1), (-0.08, 0, H - 0.1), 0)
    return _build(b, "fan", mats)


def column(rng: np.random.Generator, height: float) -> ClutterShape:
    """A structural column from floor to ceiling, square or round, painted or concrete."""
    b = MeshBuilder()
    mats = [bm.paint(rng, (0, 1)) if rng.random() < 0.6 else bm.stone(rng)]
    if rng.random() < 0.5:
        s = u(rng, 0.25, 0.5)
        b.box((s, s, height - 0.002), (0, 0, (height - 0.002) / 2), 0)
        kind = "square"
    else:
        b.cylinder(u(rng, 0.12, 0.25), height - 0.002, (0, 0, (height - 0.002) / 2), 0, sections=20)
        kind = "round"
    return _build(b, f"column/{kind}", mats)


def coat_rack(rng: np.random.Generator) -> ClutterShape:
    """A coat stand: a pole on three feet with hooks, sometimes a coat hanging."""
    b = MeshBuilder()
    mats = [bm.wood(rng) if rng.random() < 0.5 else bm.metal(rng), bm.fabric(rng)]
    H = u(rng, 1.6, 1.85)
    rod(b, (0, 0, 0), (0, 0, H), 0.02, 0)
    for k in range(3):
        a = 2 * np.pi * k / 3
        rod(b, (0, 0, 0.25), (0.25 * np.cos(a), 0.25 * np.sin(a), 0.0), 0.012, 0)
        rod(b, (0, 0, H - 0.1), (0.15 * np.cos(a + 1), 0.15 * np.sin(a + 1), H - 0.02), 0.008, 0)
    if rng.random() < 0.6:
        b.box((0.22, 0.45, 0.8), (0.13, 0, H - 0.55), 1, top_scale=0.6)
    return _build(b, "coat_rack", mats)


FLOOR_CLUTTER: tuple[tuple[Callable[[np.random.Generator], ClutterShape], float], ...] = (
    (box_stack, 0.25),
    (plant, 0.3),
    (floor_lamp, 0.2),
    (pouf, 0.1),
    (fan, 0.05),
    (coat_rack, 0.1),
)
"""Free-standing clutter and its relative frequency."""


def rug(rng: np.random.Generator, area: float) -> ClutterShape:
    """A rug about ``area`` square metres: rectangular or round, 6-12 mm thick, patterned."""
    b = MeshBuilder()
    mats = [bm.textile(rng) if rng.random() < 0.7 else bm.fabric(rng)]
    t = u(rng, 0.006, 0.012)
    if rng.random() < 0.75:
        ratio = u(rng, 1.0, 1.7)
        L = np.sqrt(area * ratio)
        b.box((L, area / L, t), (0, 0, t / 2), 0)
        kind = "rect"
    else:
        b.cylinder(np.sqrt(area / np.pi), t, (0, 0, t / 2), 0, sections=32)
        kind = "round"
    return _build(b, f"rug/{kind}", mats)


# --------------------------------------------------------------------------------------------
# Against and on the walls (facing +x).


def wall_piece(rng: np.random.Generator, office: bool = False) -> ClutterShape:
    """A picture, poster, mirror, clock, whiteboard (offices) or switch plate."""
    b = MeshBuilder()
    kind = pick(
        rng,
        ("picture", "poster", "mirror", "clock", "whiteboard", "switch"),
        (0.4, 0.15, 0.12, 0.1, 0.13 if office else 0.02, 0.1),
    )
    frame = bm.wood(rng) if rng.random() < 0.4 else bm.paint(rng, (0, 1, 4))
    mats = [
        frame,
        bm.art(rng),
        bm.solid(np.array([0.72, 0.78, 0.82]) * u(rng, 0.8, 1.1)),
        bm.solid(np.full(3, u(rng, 0.9, 0.97))),
        bm.metal(rng),
    ]
    t = WALL_DEPTH
    if kind in ("picture", "poster"):
        w, h = u(rng, 0.3, 1.2), u(rng, 0.3, 0.9)
        fw = u(rng, 0.02, 0.06) if kind == "picture" else 0.005
        b.box((t * 0.6, w, h), (t * 0.3, 0, h / 2), 0)
        if kind == "picture" and rng.random() < 0.5:  # a mat around the art
            b.box((t * 0.7, w - 2 * fw, h - 2 * fw), (t * 0.35, 0, h / 2), 3)
            fw *= 2
        b.box((t * 0.8, w - 2 * fw, h - 2 * fw), (t * 0.4, 0, h / 2), 1)
        # a hook gap keeps the piece off the wall; give it its full depth
        b.box((t, 0.01, 0.01), (t / 2, 0, h - 0.02), 0)
    elif kind == "mirror":
        if rng.random() < 0.5:
            r = u(rng, 0.2, 0.45)
            b.cylinder(r, t * 0.6, (t * 0.3, 0, r), 0, rot=rot_y(np.pi / 2), sections=24)
            b.cylinder(r - 0.03, t * 0.4, (t * 0.8, 0, r), 2, rot=rot_y(np.pi / 2), sections=24)
        else:
            w, h = u(rng, 0.4, 0.9), u(rng, 0.6, 1.3)
            b.box((t * 0.6, w, h), (t * 0.3, 0, h / 2), 0)
            b.box((t * 0.4, w - 0.05, h - 0.05), (t * 0.8, 0, h / 2), 2)
    elif kind == "clock":
        r = u(rng, 0.12, 0.2)
        b.cylinder(r, t * 0.7, (t * 0.35, 0, r), 0, rot=rot_y(np.pi / 2), sections=24)
        b.cylinder(r * 0.9, t * 0.2, (t * 0.8, 0, r), 3, rot=rot_y(np.pi / 2), sections=24)
        for a, length in ((u(rng, 0, 6.3), r * 0.5), (u(rng, 0, 6.3), r * 0.8)):
            c = np.array([t * 0.95, np.sin(a) * length / 2, r + np.cos(a) * length / 2])
            b.box((t * 0.1, 0.008, length), c, 4, rot=_rx(a))
    elif kind == "whiteboard":
        w, h = u(rng, 1.2, 2.0), u(rng, 0.9, 1.2)
        b.box((t * 0.6, w, h), (t * 0.3, 0, h / 2), 4)
        b.box((t * 0.4, w - 0.04, h - 0.04), (t * 0.8, 0, h / 2), 3)
        b.box((t, w * 0.5, 0.02), (t / 2, 0, 0.01), 4)  # the pen tray
    else:
        b.box((0.008, 0.08, 0.08), (0.004, 0, 0.04), 3)
    return _build(b, kind, mats)


def _rx(a: float) -> np.ndarray:
    c, s = np.cos(a), np.sin(a)
    return np.array([[1.0, 0.0, 0.0], [0.0, c, -s], [0.0, s, c]])


def curtains(rng: np.random.Generator, width: float, height: float) -> ClutterShape:
    """Two curtain panels in folds hanging from a rod ``width`` wide, ``height`` high,
    drawn back to the sides or half closed; up to 0.12 m deep."""
    b = MeshBuilder()
    mats = [bm.textile(rng) if rng.random() < 0.6 else bm.fabric(rng), bm.metal(rng)]
    b.cylinder(0.012, width, (0.08, 0, height - 0.02), 1, rot=_rx(np.pi / 2), sections=8)
    cover = u(rng, 0.18, 0.45) * width
    folds = max(3, int(cover / 0.09))
    for side in (-1, 1):
        for k in range(folds):
            y = side * (width / 2 - 0.03 - cover * (k + 0.5) / folds)
            x = 0.05 + 0.035 * (k % 2)
            b.box((0.02, cover / folds * 1.3, height - 0.05), (x, y, (height - 0.05) / 2), 0)
    return _build(b, "curtains", mats)


def radiator(rng: np.random.Generator, width: float, height: float) -> ClutterShape:
    """A panel or column radiator ``width`` wide and ``height`` high, 0.08-0.12 m deep, on
    brackets 0.1 m off the floor."""
    b = MeshBuilder()
    mats = [bm.paint(rng, (0, 0, 1)) if rng.random() < 0.8 else bm.metal(rng)]
    d = u(rng, 0.08, 0.12)
    z0 = 0.1
    if rng.random() < 0.5:
        b.box((d * 0.6, width, height - z0), (d * 0.5, 0, z0 + (height - z0) / 2), 0)
        n = int(width / 0.05)
        for k in range(n):
            b.box(
                (d * 0.3, 0.02, height - z0 - 0.04),
                (d * 0.85, -width / 2 + 0.025 + 0.05 * k, z0 + (height - z0) / 2),
                0,
            )
        kind = "panel"
    else:
        n = int(width / 0.07)
        for k in range(n):
            b.box(
                (d, 0.05, height - z0),
                (d / 2, -width / 2 + 0.035 + 0.07 * k, z0 + (height - z0) / 2),
                0,
            )
        kind = "columns"
    for y in (-width / 2 + 0.1, width / 2 - 0.1):
        b.box((d * 0.5, 0.03, z0), (d * 0.5, y, z0 / 2), 0)
    return _build(b, f"radiator/{kind}", mats)


def door_leaf(
    rng: np.random.Generator, width: float, height: float, thickness: float, both_faces: bool = True
) -> ClutterShape:
    """A door leaf ``width`` wide (along y) and ``height`` high, ``thickness`` deep (along x,
    face at +x): flush, two- or four-panelled, with a lever on the +x face (and the other,
    ``both_faces``)."""
    b = MeshBuilder()
    leaf = bm.board(rng)
    mats = [leaf, bm.metal(rng), bm.solid(np.asarray(leaf.color) * 0.85)]
    b.box((thickness, width, height), (thickness / 2, 0, height / 2), 0)
    style = pick(rng, ("flush", "two_panel", "four_panel"))
    rows = {"flush": 0, "two_panel": 2, "four_panel": 2}[style]
    cols = 2 if style == "four_panel" else 1
    for face in (-1, 1) if both_faces else (1,):
        x = thickness / 2 + face * (thickness / 2 + 0.002)
        for i in range(rows):
            for j in range(cols):
                ph = (height - 0.35) / rows - 0.08
                pw = (width - 0.2) / cols - 0.06
                b.box(
                    (0.004, pw, ph),
                    (
                        x,
                        -width / 2 + 0.13 + (pw + 0.06) * (j + 0.5) - 0.03,
                        0.2 + (ph + 0.08) * (i + 0.5),
                    ),
                    2,
                )
        hx = thickness / 2 + face * (thickness / 2 + 0.025)
        b.box((0.05, 0.012, 0.012), (hx, width / 2 - 0.08, 1.0), 1)
        b.box((0.012, 0.12, 0.014), (hx + face * 0.02, width / 2 - 0.12, 1.0), 1)
    return _build(b, f"door/{style}", mats)


def pendant(rng: np.random.Generator, drop: float) -> ClutterShape:
    """A pendant lamp hanging ``drop`` metres (cord and shade) from the ceiling; its bulb
    just under the shade. The mesh's bottom is the shade's lower edge."""
    b = MeshBuilder()
    mats = [bm.metal(rng) if rng.random() < 0.6 else bm.paint(rng), bm.solid(np.full(3, 0.1))]
    shade = pick(rng, ("dome", "drum", "globe", "cone"))
    sh = 0.3
    if shade == "globe":
        ellipsoid(b, (0.15, 0.15, 0.15), (0, 0, 0.15), 0)
    else:
        b.cylinder(
            u(rng, 0.15, 0.3),
            0.25,
            (0, 0, 0.125),
            0,
            sections=18,
            top_scale={"dome": 0.35, "drum": 1.0, "cone": 0.15}[shade],
        )
    rod(b, (0, 0, sh - 0.03), (0, 0, drop), 0.004, 1, sections=6)
    return _build(b, f"pendant/{shade}", mats, (0.0, 0.0, -0.08))


# --------------------------------------------------------------------------------------------
# On tables and cabinets.


def top_item(rng: np.random.Generator) -> ClutterShape:
    """A small thing on a top: books, a vase (with flowers), a bowl, a mug, a bottle, a box,
    a small plant or a table lamp (with its bulb)."""
    kind = pick(
        rng,
        ("books", "vase", "bowl", "mug", "bottle", "box", "plant", "lamp"),
        (0.2, 0.12, 0.1, 0.12, 0.08, 0.12, 0.11, 0.15),
    )
    if kind == "plant":
        return plant(rng, small=True)
    b = MeshBuilder()
    mats = [bm.paint(rng), bm.plastic(rng), bm.paint(rng, (3,)), bm.foliage(rng)]
    bulb = None
    if kind == "books":
        z = 0.0
        for k in range(int(rng.integers(1, 5))):
            t = u(rng, 0.02, 0.05)
            b.box(
                (u(rng, 0.15, 0.24), u(rng, 0.11, 0.17), t),
                (0, 0, z + t / 2),
                k % 3,
                rot=rot_z(u(rng, -0.3, 0.3)),
            )
            z += t
    elif kind == "vase":
        h = u(rng, 0.15, 0.4)
        b.cylinder(u(rng, 0.04, 0.09), h, (0, 0, h / 2), 0, sections=14, top_scale=u(rng, 0.5, 1.4))
        if rng.random() < 0.5:
            for _ in range(int(rng.integers(3, 7))):
                ellipsoid(
                    b,
                    (0.04, 0.04, 0.04),
                    (u(rng, -0.06, 0.06), u(rng, -0.06, 0.06), h + u(rng, 0.03, 0.15)),
                    2 + int(rng.integers(2)),
                )
    elif kind == "bowl":
        r = u(rng, 0.1, 0.18)
        b.cylinder(r * 0.5, 0.07, (0, 0, 0.035), 0, sections=16, top_scale=2.0)
    elif kind == "mug":
        b.cylinder(0.04, 0.1, (0, 0, 0.05), 0, sections=12)
        b.box((0.01, 0.02, 0.06), (0.05, 0, 0.05), 0)
    elif kind == "bottle":
        h = u(rng, 0.2, 0.32)
        b.cylinder(0.035, h * 0.7, (0, 0, h * 0.35), 1, sections=12)
        b.cylinder(0.014, h * 0.3, (0, 0, h * 0.85), 1, sections=8)
    elif kind == "box":
        s = u(rng, 0.1, 0.3)
        h = u(rng, 0.06, 0.2)
        b.box((s, s * u(rng, 0.6, 1.2), h), (0, 0, h / 2), 0)
    else:
        h = u(rng, 0.35, 0.6)
        b.cylinder(u(rng, 0.06, 0.1), 0.03, (0, 0, 0.015), 1, sections=14)
        rod(b, (0, 0, 0.03), (0, 0, h - 0.12), 0.01, 1)
        b.cylinder(
            u(rng, 0.1, 0.16), 0.16, (0, 0, h - 0.08), 0, sections=16, top_scale=u(rng, 0.6, 1.0)
        )
        bulb = (0.0, 0.0, h - 0.2)
    return _build(b, f"top_{kind}", mats, bulb)
