"""Broad grammars of tables and monitors.

Conventions as in ``synth.broad.seating``: own frame x forward, y left, z up, metres; the
first token of ``variant`` names the grammar. A table's ``top`` is "rect" when its top covers
its whole footprint and "disc" when a monitor must keep inside the top's inscribed disc.
"""

from __future__ import annotations

import numpy as np

from synth.broad import materials as bm
from synth.broad.parts import leg, pick, rod, u
from synth.shapes import MeshBuilder, ShapeMesh, rot_y, rot_z

# --------------------------------------------------------------------------------------------
# Tables.


def oval_table(rng: np.random.Generator) -> ShapeMesh:
    """An oval or racetrack dining table on two pedestals or four legs."""
    b = MeshBuilder()
    mats = [bm.top(rng), bm.frame(rng)]
    L, W, h = u(rng, 1.4, 2.0), u(rng, 0.8, 1.05), u(rng, 0.72, 0.77)
    tt = u(rng, 0.025, 0.045)
    b.cylinder((L / 2, W / 2), tt, (0, 0, h - tt / 2), 0, sections=36)
    base = pick(rng, ("two_pedestals", "legs"))
    if base == "two_pedestals":
        for sx in (-1, 1):
            x = sx * L * 0.25
            b.cylinder(0.05, h - tt - 0.03, (x, 0, (h - tt) / 2 + 0.015), 1, sections=14)
            b.box((0.08, W * 0.6, 0.03), (x, 0, 0.015), 1)
    else:
        profile = pick(rng, ("round", "tapered", "square", "turned"))
        for sx in (-1, 1):
            for sy in (-1, 1):
                leg(b, rng, profile, sx * L * 0.3, sy * W * 0.28, h - tt, 0.05, 1)
    return b.build("table", f"oval/{base}", mats, top="disc")


def x_base_table(rng: np.random.Generator) -> ShapeMesh:
    """A rectangular table whose ends are X frames (or sawhorses), with a stretcher."""
    b = MeshBuilder()
    mats = [bm.top(rng), bm.frame(rng)]
    L, W, h = u(rng, 1.1, 2.0), u(rng, 0.7, 0.95), u(rng, 0.72, 0.77)
    tt = u(rng, 0.03, 0.06)
    b.box((L, W, tt), (0, 0, h - tt / 2), 0)
    r = u(rng, 0.02, 0.035)
    inset = u(rng, 0.08, 0.2)
    saw = rng.random() < 0.4
    for sx in (-1, 1):
        x = sx * (L / 2 - inset)
        if saw:
            for sy in (-1, 1):
                rod(b, (x, sy * (W / 2 - r), 0), (x, sy * W * 0.2, h - tt), r, 1, square=True)
        else:
            rod(b, (x, -W / 2 + r, 0), (x, W / 2 - r, h - tt), r, 1, square=True)
            rod(b, (x, W / 2 - r, 0), (x, -W / 2 + r, h - tt), r, 1, square=True)
    b.box((L - 2 * inset, 2 * r, 2 * r), (0, 0, (h - tt) * (0.5 if not saw else 0.75)), 1)
    return b.build("table", f"x_base/{'sawhorse' if saw else 'cross'}", mats, top="rect")


def hairpin_table(rng: np.random.Generator) -> ShapeMesh:
    """A table, desk or coffee table on hairpin legs (two thin rods meeting at the foot)."""
    b = MeshBuilder()
    mats = [bm.top(rng), bm.metal(rng)]
    kind = pick(rng, ("dining", "desk", "coffee"))
    L, W, h = {
        "dining": (u(rng, 1.2, 1.8), u(rng, 0.75, 0.95), u(rng, 0.72, 0.76)),
        "desk": (u(rng, 1.0, 1.5), u(rng, 0.55, 0.7), u(rng, 0.72, 0.76)),
        "coffee": (u(rng, 0.8, 1.2), u(rng, 0.45, 0.7), u(rng, 0.38, 0.46)),
    }[kind]
    tt = u(rng, 0.02, 0.045)
    b.box((L, W, tt), (0, 0, h - tt / 2), 0)
    for sx in (-1, 1):
        for sy in (-1, 1):
            x, y = sx * (L / 2 - 0.06), sy * (W / 2 - 0.06)
            foot = (x - sx * 0.02, y, 0.0)
            rod(b, foot, (x, y - sy * 0.1, h - tt), 0.006, 1, sections=6)
            rod(b, foot, (x - sx * 0.1, y, h - tt), 0.006, 1, sections=6)
    return b.build("table", f"hairpin/{kind}", mats, top="rect")


def tulip_table(rng: np.random.Generator) -> ShapeMesh:
    """A round or oval tulip table: a thin top on a flared stem and a wide round foot."""
    b = MeshBuilder()
    mats = [bm.top(rng) if rng.random() < 0.6 else bm.paint(rng, (0,)), bm.paint(rng, (0, 4))]
    D = u(rng, 0.7, 1.2)
    h = u(rng, 0.72, 0.76)
    tt = 0.02
    b.cylinder(D / 2, tt, (0, 0, h - tt / 2), 0, sections=36)
    stem = h - tt
    b.cylinder(0.05, stem * 0.6, (0, 0, 0.04 + stem * 0.3), 1, sections=16)
    b.cylinder(
        0.05, stem * 0.35, (0, 0, stem * 0.6 + 0.04 + stem * 0.15), 1, sections=16, top_scale=2.2
    )
    b.cylinder(D * 0.28, 0.04, (0, 0, 0.02), 1, sections=28, top_scale=0.5)
    return b.build("table", "tulip", mats, top="disc")


def console_table(rng: np.random.Generator) -> ShapeMesh:
    """A console or side table: narrow or small, on four legs, with a lower shelf and
    optionally a drawer."""
    b = MeshBuilder()
    mats = [bm.board(rng), bm.frame(rng), bm.metal(rng)]
    kind = pick(rng, ("console", "side"))
    if kind == "console":
        L, W, h = u(rng, 0.9, 1.5), u(rng, 0.3, 0.42), u(rng, 0.75, 0.85)
    else:
        L = u(rng, 0.4, 0.6)
        L, W, h = L, L * u(rng, 0.8, 1.0), u(rng, 0.45, 0.65)
    tt = u(rng, 0.02, 0.04)
    b.box((W, L, tt), (0, 0, h - tt / 2), 0)
    profile = pick(rng, ("square", "tapered", "round"))
    for sx in (-1, 1):
        for sy in (-1, 1):
            leg(b, rng, profile, sx * (W / 2 - 0.03), sy * (L / 2 - 0.03), h - tt, 0.035, 1)
    shelf = rng.random() < 0.7
    if shelf:
        b.box((W - 0.04, L - 0.04, 0.018), (0, 0, u(rng, 0.1, 0.2)), 0)
    drawer = rng.random() < 0.5
    if drawer:
        dh = 0.1
        b.box((W - 0.06, L - 0.1, dh), (0, 0, h - tt - dh / 2), 0)
        b.box((0.012, L * 0.5, dh - 0.02), (W / 2 - 0.03, 0, h - tt - dh / 2), 0)
        b.cylinder(0.012, 0.02, (W / 2 - 0.014, 0, h - tt - dh / 2), 2, rot=rot_y(np.pi / 2))
    return b.build(
        "table",
        f"console/{kind}/{'shelf' if shelf else 'open'}/{'drawer' if drawer else 'no_drawer'}",
        mats,
        top="rect",
    )


def frame_desk(rng: np.random.Generator) -> ShapeMesh:
    """A desk on a welded metal frame: T or A legs, a cross beam, optional cable tray,
    drawer unit or monitor shelf."""
    b = MeshBuilder()
    mats = [bm.top(rng), bm.metal(rng), bm.board(rng)]
    L, W, h = u(rng, 1.1, 1.8), u(rng, 0.6, 0.8), u(rng, 0.72, 0.77)
    tt = u(rng, 0.02, 0.035)
    b.box((W, L, tt), (0, 0, h - tt / 2), 0)
    legs = pick(rng, ("t_leg", "a_leg", "loop"))
    for sy in (-1, 1):
        y = sy * (L / 2 - 0.08)
        if legs == "t_leg":
            b.box((0.06, 0.06, h - tt - 0.05), (0, y, (h - tt) / 2 + 0.02), 1)
            b.box((W - 0.06, 0.07, 0.04), (0, y, 0.02), 1)
            b.box((W - 0.1, 0.05, 0.03), (0, y, h - tt - 0.015), 1)
        elif legs == "a_leg":
            rod(b, (W / 2 - 0.04, y, 0), (0.05, y, h - tt), 0.02, 1, square=True)
            rod(b, (-W / 2 + 0.04, y, 0), (-0.05, y, h - tt), 0.02, 1, square=True)
            b.box((W - 0.08, 0.04, 0.03), (0, y, h - tt - 0.015), 1)
        else:
            for x in (-W / 2 + 0.05, W / 2 - 0.05):
                b.box((0.04, 0.04, h - tt), (x, y, (h - tt) / 2), 1)
            b.box((W - 0.06, 0.04, 0.04), (0, y, 0.02), 1)
    b.box((0.04, L - 0.2, 0.06), (-W / 2 + 0.1, 0, h - tt - 0.1), 1)
    extra = pick(rng, ("none", "drawers", "riser"))
    if extra == "drawers":
        side = int(rng.choice([-1, 1]))
        b.box((W - 0.1, 0.4, 0.2), (0, side * (L / 2 - 0.35), h - tt - 0.1), 2)
    elif extra == "riser":
        rw = L * u(rng, 0.5, 0.8)
        b.box((0.22, rw, 0.018), (-W / 2 + 0.14, 0, h + 0.1), 2)
        for sy in (-1, 1):
            b.box((0.2, 0.018, 0.1), (-W / 2 + 0.14, sy * (rw / 2 - 0.01), h + 0.045), 2)
    return b.build(
        "table", f"frame_desk/{legs}/{extra}", mats, top="rect" if extra != "riser" else None
    )


TABLES = (oval_table, x_base_table, hairpin_table, tulip_table, console_table, frame_desk)

# --------------------------------------------------------------------------------------------
# Monitors (screen facing +x).


def _screen(
    b: MeshBuilder, sw: float, sh: float, depth: float, bezel: float, z: float, x: float = 0.0
) -> None:
    b.box((depth, sw, sh), (x, 0, z), 0)
    b.box((0.002, sw - 2 * bezel, sh - 2 * bezel), (x + depth / 2 + 0.001, 0, z), 1)


def curved_monitor(rng: np.random.Generator) -> ShapeMesh:
    """A curved ultrawide (21:9) or wide monitor: the screen as facets along an arc, on a
    V or plate foot."""
    b = MeshBuilder()
    mats = [bm.plastic(rng), bm.screen(rng)]
    sw = u(rng, 0.6, 0.85)
    sh = sw * u(rng, 0.38, 0.5)
    radius = u(rng, 0.8, 1.6)
    n = 7
    half = sw / 2 / radius
    z = 0.015 + u(rng, 0.08, 0.15) + sh / 2
    for k in range(n):  # the edges come forward, towards the user at +x
        a = -half + 2 * half * (k + 0.5) / n
        seg = 2 * radius * np.sin(half / n) * 1.02
        centre = np.array([radius * (1 - np.cos(a)), radius * np.sin(a), z])
        R = rot_z(-a)
        b.box((0.02, seg, sh), centre, 0, rot=R)
        b.box((0.002, seg, sh - 0.02), centre + R @ np.array([0.011, 0, 0]), 1, rot=R)
    x_back = -0.04
    b.box((0.03, 0.06, z - 0.015), (x_back, 0, 0.015 + (z - 0.015) / 2), 0)
    foot = pick(rng, ("v_feet", "plate"))
    if foot == "plate":
        b.box((0.2, 0.28, 0.015), (x_back + 0.04, 0, 0.0075), 0)
    else:
        for sy in (-1, 1):
            R = rot_z(sy * u(rng, 0.5, 0.8))
            b.box(
                (0.25, 0.03, 0.015),
                np.array([x_back, 0, 0.0075]) + R @ np.array([0.12, 0, 0]),
                0,
                rot=R,
            )
    return b.build("monitor", f"curved/{foot}", mats)


def all_in_one_monitor(rng: np.random.Generator) -> ShapeMesh:
    """An all-in-one display: a thin panel with a chin, on a slanted blade foot or an arm."""
    b = MeshBuilder()
    mats = [bm.metal(rng) if rng.random() < 0.6 else bm.plastic(rng), bm.screen(rng)]
    sw = u(rng, 0.5, 0.65)
    sh = sw * u(rng, 0.62, 0.7)
    chin = u(rng, 0.0, 0.07)
    z = u(rng, 0.1, 0.16) + (sh + chin) / 2
    b.box((0.012, sw, sh + chin), (0, 0, z), 0)
    b.box((0.002, sw - 0.02, sh - 0.02), (0.007, 0, z + chin / 2), 1)
    lean = u(rng, 0.2, 0.45)
    blade_h = z - 0.0
    R = rot_y(-lean)
    b.box((0.012, 0.14, blade_h), np.array([-0.05, 0, blade_h / 2]), 0, rot=R)
    b.box((0.2, 0.18, 0.008), (-0.04, 0, 0.004), 0)
    return b.build("monitor", f"all_in_one/{'chin' if chin > 0.02 else 'flat'}", mats)


def office_monitor(rng: np.random.Generator) -> ShapeMesh:
    """A 16:9, 16:10 or 4:3 office monitor: thick or thin bezel, a boxy back, on a height
    stand (column and square foot) or a round pole stand; sometimes in portrait."""
    b = MeshBuilder()
    mats = [bm.plastic(rng), bm.screen(rng)]
    aspect = pick(rng, ("16:9", "16:10", "4:3"))
    ratio = {"16:9": 0.5625, "16:10": 0.625, "4:3": 0.75}[aspect]
    sw = u(rng, 0.38, 0.62) if aspect != "4:3" else u(rng, 0.34, 0.42)
    sh = sw * ratio
    portrait = aspect != "4:3" and rng.random() < 0.1
    if portrait:
        sw, sh = sh, sw
    depth = u(rng, 0.02, 0.05)
    bezel = u(rng, 0.008, 0.03)
    z = 0.02 + u(rng, 0.06, 0.16) + sh / 2
    _screen(b, sw, sh, depth, bezel, z)
    back = u(rng, 0.03, 0.08)
    b.box((back, sw * 0.5, sh * 0.5), (-depth / 2 - back / 2, 0, z), 0)
    stand = pick(rng, ("column", "pole"))
    xb = -depth / 2 - back - 0.02
    if stand == "column":
        b.box((0.04, 0.08, z), (xb, 0, z / 2), 0)
        b.box((0.22, 0.22, 0.02), (xb + 0.06, 0, 0.01), 0)
    else:
        b.cylinder(0.015, z, (xb, 0, z / 2), 0, sections=10)
        b.cylinder(0.11, 0.02, (xb + 0.04, 0, 0.01), 0, sections=24)
    return b.build(
        "monitor", f"office/{aspect}/{'portrait' if portrait else 'landscape'}/{stand}", mats
    )


def crt_monitor(rng: np.random.Generator) -> ShapeMesh:
    """An old CRT monitor: a deep tapered housing behind a 4:3 face, on a swivel foot."""
    b = MeshBuilder()
    mats = [
        bm.plastic(rng) if rng.random() < 0.3 else bm.solid(np.full(3, u(rng, 0.75, 0.88))),
        bm.screen(rng),
    ]
    sw = u(rng, 0.34, 0.44)
    sh = sw * 0.9
    depth = sw * u(rng, 0.8, 1.05)
    z = 0.06 + sh / 2
    b.box((0.06, sw, sh), (0, 0, z), 0)
    b.box((depth - 0.06, sw * 0.95, sh * 0.9), (-depth / 2, 0, z - 0.01), 0)
    b.box((0.002, sw - 0.05, sh - 0.05), (0.031, 0, z), 1)
    b.cylinder(sw * 0.3, 0.06, (-depth * 0.3, 0, 0.03), 0, sections=20)
    return b.build("monitor", "crt", mats)


MONITORS = (curved_monitor, all_in_one_monitor, office_monitor, crt_monitor)
