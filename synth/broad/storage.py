"""Broad grammars of storage furniture: bookshelves (with their books) and cabinets.

Conventions as in ``synth.broad.seating``: own frame x forward (the open side, the doors),
y left, z up, metres; the first token of ``variant`` names the grammar.
"""

from __future__ import annotations

import numpy as np

from synth.broad import materials as bm
from synth.broad.parts import ellipsoid, handle, leg, pick, rod, u
from synth.shapes import MeshBuilder, ShapeMesh, rot_x

# --------------------------------------------------------------------------------------------
# Shelf contents.

BOOK_SLOTS = 8
"""Material slots given to books (and shelf decor) after a bookshelf's own materials."""


def book_materials(rng: np.random.Generator) -> list:
    """Eight book covers: a mix of strong, muted, dark and pale colours."""
    out = []
    for _ in range(BOOK_SLOTS):
        r = rng.random()
        if r < 0.3:
            out.append(bm.paint(rng, (3,)))
        elif r < 0.55:
            out.append(bm.paint(rng, (4, 5)))
        elif r < 0.75:
            out.append(bm.fabric(rng))
        else:
            out.append(bm.paint(rng, (0, 2)))
    return out


def fill_shelf(
    b: MeshBuilder,
    rng: np.random.Generator,
    y_lo: float,
    y_hi: float,
    z: float,
    gap: float,
    x_back: float,
    x_front: float,
    first: int,
) -> None:
    """Stand books on one shelf between y_lo and y_hi (its floor at z, ``gap`` clear above,
    depth from x_back to x_front): runs of upright books, some leaning, flat stacks and the odd
    box or vase; material slots ``first .. first + BOOK_SLOTS - 1``."""
    if gap < 0.12 or y_hi - y_lo < 0.1:
        return
    depth = x_front - x_back
    y = y_lo + u(rng, 0.0, 0.08)
    while y < y_hi - 0.03:
        r = rng.random()
        if r < 0.12:  # a flat stack
            sw = u(rng, 0.14, 0.24)
            if y + sw > y_hi:
                break
            zz = z
            for _ in range(int(rng.integers(2, 6))):
                t = u(rng, 0.02, 0.05)
                if zz + t > z + gap - 0.01:
                    break
                bd = u(rng, 0.6, 0.95) * depth
                b.box(
                    (bd, sw * u(rng, 0.85, 1.0), t),
                    (x_front - bd / 2 - 0.01, y + sw / 2, zz + t / 2),
                    first + int(rng.integers(BOOK_SLOTS)),
                )
                zz += t
            y += sw + u(rng, 0.01, 0.05)
        elif r < 0.18:  # decor: a box or a vase
            dw = u(rng, 0.08, 0.18)
            if y + dw > y_hi:
                break
            dh = min(u(rng, 0.08, 0.25), gap - 0.02)
            m = first + int(rng.integers(BOOK_SLOTS))
            if rng.random() < 0.5:
                b.box(
                    (min(dw, depth - 0.02), dw, dh),
                    (x_front - dw / 2 - 0.02, y + dw / 2, z + dh / 2),
                    m,
                )
            else:
                b.cylinder(
                    dw / 2 * 0.8,
                    dh,
                    (x_front - dw / 2 - 0.02, y + dw / 2, z + dh / 2),
                    m,
                    sections=12,
                    top_scale=u(rng, 0.6, 1.3),
                )
            y += dw + u(rng, 0.02, 0.08)
        elif r < 0.24:
            y += u(rng, 0.04, 0.15)  # a gap
        else:  # a run of upright books
            for _ in range(int(rng.integers(3, 14))):
                bw = u(rng, 0.015, 0.055)
                if y + bw > y_hi - 0.005:
                    break
                bh = min(u(rng, 0.15, 0.33), gap - 0.01)
                bd = min(u(rng, 0.13, 0.26), depth - 0.01)
                b.box(
                    (bd, bw - 0.001, bh),
                    (x_front - bd / 2 - u(rng, 0.0, 0.02), y + bw / 2, z + bh / 2),
                    first + int(rng.integers(BOOK_SLOTS)),
                )
                y += bw
            if rng.random() < 0.25 and y + 0.12 < y_hi:  # one book leaning on the run
                bh = min(u(rng, 0.16, 0.26), gap - 0.02)
                tilt = u(rng, 0.2, 0.4)
                bd = min(0.18, depth - 0.02)
                yc = y + np.sin(tilt) * bh / 2 + 0.012
                b.box(
                    (bd, 0.025, bh),
                    (x_front - bd / 2 - 0.01, yc, z + np.cos(tilt) * bh / 2 + 0.004),
                    first + int(rng.integers(BOOK_SLOTS)),
                    rot=rot_x(tilt),
                )
                y = yc + np.sin(tilt) * bh / 2 + 0.03


# --------------------------------------------------------------------------------------------
# Bookshelves.


def cube_shelf(rng: np.random.Generator) -> ShapeMesh:
    """A cube storage unit: a grid of 1-5 x 1-5 open cubbies, some with fabric bins, the rest
    with books or decor."""
    b = MeshBuilder()
    mats = [bm.board(rng), bm.fabric(rng), *book_materials(rng)]
    cols, rows = int(rng.integers(1, 5)), int(rng.integers(2, 6))
    c = u(rng, 0.3, 0.38)
    t = u(rng, 0.015, 0.03)
    D = u(rng, 0.3, 0.4)
    W, H = cols * c + (cols + 1) * t, rows * c + (rows + 1) * t
    for j in range(cols + 1):
        b.box((D, t, H), (0, -W / 2 + t / 2 + j * (c + t), H / 2), 0)
    for i in range(rows + 1):
        b.box((D, W - 2 * t, t), (0, 0, t / 2 + i * (c + t)), 0)
    if rng.random() < 0.7:
        b.box((0.005, W - 2 * t, H - 2 * t), (-D / 2 + 0.0025, 0, H / 2), 0)
    for i in range(rows):
        for j in range(cols):
            y0 = -W / 2 + t + j * (c + t)
            z0 = t + i * (c + t)
            r = rng.random()
            if r < 0.3:
                b.box((D - 0.03, c - 0.02, c - 0.03), (0.0, y0 + c / 2, z0 + (c - 0.03) / 2), 1)
                b.box((0.006, 0.08, 0.025), (D / 2 - 0.012, y0 + c / 2, z0 + c * 0.7), 0)
            elif r < 0.8:
                fill_shelf(b, rng, y0, y0 + c, z0, c, -D / 2 + 0.01, D / 2, 2)
    return b.build("bookshelf", f"cube/{cols}x{rows}", mats)


def ladder_shelf(rng: np.random.Generator) -> ShapeMesh:
    """A leaning ladder shelf: two rails tilted back, shelves deepening towards the floor."""
    b = MeshBuilder()
    mats = [
        bm.wood(rng) if rng.random() < 0.6 else bm.metal(rng),
        bm.board(rng),
        *book_materials(rng),
    ]
    W, H = u(rng, 0.5, 0.9), u(rng, 1.5, 1.95)
    Db = u(rng, 0.35, 0.45)
    n = int(rng.integers(3, 6))
    rt = u(rng, 0.025, 0.04)
    for sy in (-1, 1):
        rod(
            b,
            (Db / 2, sy * (W / 2 - rt), 0.0),
            (-Db / 2 + 0.05, sy * (W / 2 - rt), H),
            rt,
            0,
            square=True,
        )
    for k in range(n):
        z = 0.1 + (H - 0.25) * k / max(n - 1, 1)
        x_rail = Db / 2 - (Db - 0.05) * z / H
        depth = max(0.12, x_rail - (-Db / 2 + 0.03))
        b.box((depth, W - 4 * rt, 0.02), (x_rail - depth / 2, 0, z), 1)
        gap = (H - 0.25) / max(n - 1, 1) - 0.03
        if rng.random() < 0.6:
            fill_shelf(
                b,
                rng,
                -W / 2 + 2 * rt,
                W / 2 - 2 * rt,
                z + 0.01,
                min(gap, 0.3),
                x_rail - depth,
                x_rail,
                2,
            )
    return b.build("bookshelf", f"ladder/{n}_shelves", mats)


def rack_shelf(rng: np.random.Generator) -> ShapeMesh:
    """Open metal shelving: four corner posts, thin shelves, no sides or back."""
    b = MeshBuilder()
    mats = [
        bm.metal(rng),
        bm.board(rng) if rng.random() < 0.5 else bm.metal(rng),
        *book_materials(rng),
    ]
    W, D, H = u(rng, 0.6, 1.2), u(rng, 0.3, 0.45), u(rng, 1.2, 2.0)
    n = int(rng.integers(3, 7))
    p = u(rng, 0.015, 0.025)
    for sx in (-1, 1):
        for sy in (-1, 1):
            b.box((p, p, H), (sx * (D / 2 - p / 2), sy * (W / 2 - p / 2), H / 2), 0)
    levels = np.linspace(0.08, H - 0.02, n)
    for z in levels:
        b.box((D, W, 0.02), (0, 0, float(z) - 0.01), 1)
    for z0, z1 in zip(levels[:-1], levels[1:]):
        if rng.random() < 0.7:
            fill_shelf(
                b,
                rng,
                -W / 2 + p,
                W / 2 - p,
                float(z0),
                float(z1 - z0) - 0.03,
                -D / 2 + 0.01,
                D / 2,
                2,
            )
    return b.build("bookshelf", f"rack/{n}_shelves", mats)


def bookcase_with_doors(rng: np.random.Generator) -> ShapeMesh:
    """A bookcase: open shelves above a cupboard with two doors (or drawers), a cornice."""
    b = MeshBuilder()
    body = bm.board(rng)
    mats = [
        body,
        body if rng.random() < 0.6 else bm.paint(rng),
        bm.metal(rng),
        *book_materials(rng),
    ]
    W, D, H = u(rng, 0.7, 1.2), u(rng, 0.32, 0.42), u(rng, 1.7, 2.1)
    t = 0.02
    low = u(rng, 0.7, 0.9)
    for sy in (-1, 1):
        b.box((D, t, H), (0, sy * (W / 2 - t / 2), H / 2), 0)
    b.box((0.006, W - 2 * t, H), (-D / 2 + 0.003, 0, H / 2), 0)
    b.box((D + 0.03, W + 0.03, 0.04), (0.015, 0, H - 0.02), 0)
    b.box((D, W - 2 * t, low), (0, 0, low / 2), 0)
    fronts = pick(rng, ("doors", "drawers"))
    kind = pick(rng, ("bar", "knob", "cup"))
    if fronts == "doors":
        for sy in (-1, 1):
            b.box(
                (0.018, W / 2 - 0.005, low - 0.09), (D / 2 + 0.009, sy * W / 4, low / 2 + 0.04), 1
            )
            handle(b, kind, D / 2 + 0.018, sy * 0.05, low * 0.7, 2, vertical=True)
    else:
        for k in range(2):
            zc = 0.06 + (low - 0.06) * (k + 0.5) / 2
            b.box((0.018, W - 0.01, (low - 0.06) / 2 - 0.006), (D / 2 + 0.009, 0, zc), 1)
            handle(b, kind, D / 2 + 0.018, 0, zc, 2)
    n = int(rng.integers(2, 5))
    levels = np.linspace(low, H - 0.04, n + 1)
    for z in levels[1:-1]:
        b.box((D - 0.01, W - 2 * t, t), (0.005, 0, float(z)), 0)
    for z0, z1 in zip(levels[:-1], levels[1:]):
        fill_shelf(
            b,
            rng,
            -W / 2 + t,
            W / 2 - t,
            float(z0) + t / 2,
            float(z1 - z0) - t,
            -D / 2 + 0.01,
            D / 2 - 0.005,
            3,
        )
    return b.build("bookshelf", f"bookcase/{fronts}/{n}_shelves", mats)


BOOKSHELVES = (cube_shelf, ladder_shelf, rack_shelf, bookcase_with_doors)

# --------------------------------------------------------------------------------------------
# Cabinets.


def _fronts(
    b: MeshBuilder,
    rng: np.random.Generator,
    W: float,
    x: float,
    z0: float,
    z1: float,
    kind: str,
    cols: int,
    rows: int,
    handle_kind: str,
    vertical: bool,
) -> None:
    """Door or drawer fronts on the plane x (facing +x) over y in [-W/2, W/2], z in [z0, z1]."""
    gap = 0.004
    cw, rh = W / cols, (z1 - z0) / rows
    for i in range(rows):
        for j in range(cols):
            yc = -W / 2 + cw * (j + 0.5)
            zc = z0 + rh * (i + 0.5)
            b.box((0.018, cw - gap, rh - gap), (x + 0.009, yc, zc), 1)
            if kind == "doors":
                hy = yc + (cw / 2 - 0.05) * (1 if j % 2 else -1) * (-1 if cols == 1 else 1)
                handle(
                    b, handle_kind, x + 0.018, hy, zc + rh * 0.2, 2, length=0.14, vertical=vertical
                )
            else:
                handle(b, handle_kind, x + 0.018, yc, zc + rh * 0.15, 2, length=min(0.2, cw * 0.4))


def dresser(rng: np.random.Generator) -> ShapeMesh:
    """A chest of drawers or dresser: one to three columns of two to five drawers, knobs or
    pulls, on tapered legs, a plinth or bun feet."""
    b = MeshBuilder()
    body = bm.board(rng)
    mats = [body, body if rng.random() < 0.6 else bm.paint(rng), bm.metal(rng)]
    cols = int(rng.choice([1, 2, 3], p=[0.35, 0.5, 0.15]))
    W = cols * u(rng, 0.4, 0.6) + 0.04
    D, H = u(rng, 0.4, 0.55), u(rng, 0.7, 1.3)
    rows = int(rng.integers(2, 6))
    base = pick(rng, ("tapered", "plinth", "bun"))
    z0 = u(rng, 0.08, 0.2) if base == "tapered" else u(rng, 0.05, 0.1)
    b.box((D - 0.018, W, H - z0), (-0.009, 0, z0 + (H - z0) / 2), 0)
    _fronts(
        b,
        rng,
        W - 0.04,
        D / 2 - 0.018,
        z0 + 0.02,
        H - 0.03,
        "drawers",
        cols,
        rows,
        pick(rng, ("knob", "bar", "cup", "recess")),
        False,
    )
    if base == "tapered":
        for sx in (-1, 1):
            for sy in (-1, 1):
                leg(
                    b,
                    rng,
                    "splayed",
                    sx * (D / 2 - 0.06),
                    sy * (W / 2 - 0.06),
                    z0,
                    0.04,
                    0,
                    splay=(sx * 0.03, sy * 0.03),
                )
    elif base == "plinth":
        b.box((D - 0.05, W - 0.04, z0), (-0.02, 0, z0 / 2), 0)
    else:
        for sx in (-1, 1):
            for sy in (-1, 1):
                ellipsoid(
                    b, (0.04, 0.04, z0 / 2), (sx * (D / 2 - 0.06), sy * (W / 2 - 0.06), z0 / 2), 0
                )
    return b.build("cabinet", f"dresser/{cols}x{rows}/{base}", mats, top="rect")


def filing_cabinet(rng: np.random.Generator) -> ShapeMesh:
    """A metal filing cabinet or mobile pedestal: two to four drawers with label holders."""
    b = MeshBuilder()
    body = bm.metal(rng)
    mats = [body, body if rng.random() < 0.7 else bm.paint(rng), bm.metal(rng)]
    n = int(rng.integers(2, 5))
    W, D = u(rng, 0.38, 0.5), u(rng, 0.45, 0.65)
    H = 0.3 * n + u(rng, 0.0, 0.1)
    casters = n <= 3 and rng.random() < 0.5
    z0 = 0.06 if casters else 0.02
    b.box((D - 0.018, W, H - z0), (-0.009, 0, z0 + (H - z0) / 2), 0)
    _fronts(b, rng, W - 0.01, D / 2 - 0.018, z0 + 0.01, H - 0.01, "drawers", 1, n, "bar", False)
    for k in range(n):
        zc = z0 + 0.01 + (H - z0 - 0.02) * (k + 0.5) / n
        b.box((0.004, 0.08, 0.03), (D / 2 + 0.002, 0, zc + 0.05), 2)
    if casters:
        for sx in (-1, 1):
            for sy in (-1, 1):
                b.cylinder(
                    0.025,
                    0.02,
                    (sx * (D / 2 - 0.05), sy * (W / 2 - 0.05), 0.028),
                    2,
                    rot=rot_x(np.pi / 2),
                    sections=10,
                )
                b.box((0.03, 0.03, 0.02), (sx * (D / 2 - 0.05), sy * (W / 2 - 0.05), 0.05), 2)
    return b.build(
        "cabinet", f"filing/{n}_drawers/{'casters' if casters else 'floor'}", mats, top="rect"
    )


def locker(rng: np.random.Generator) -> ShapeMesh:
    """A metal locker or wardrobe: one to three tall doors with vent slots and handles."""
    b = MeshBuilder()
    body = bm.metal(rng)
    mats = [
        body,
        body if rng.random() < 0.6 else bm.metal(rng),
        bm.metal(rng),
        bm.solid(np.full(3, 0.05)),
    ]
    n = int(rng.integers(1, 4))
    W, D, H = n * u(rng, 0.3, 0.45), u(rng, 0.4, 0.55), u(rng, 1.6, 1.95)
    b.box((D - 0.018, W, H - 0.1), (-0.009, 0, 0.1 + (H - 0.1) / 2), 0)
    b.box((D - 0.06, W - 0.02, 0.1), (-0.03, 0, 0.05), 0)
    _fronts(b, rng, W, D / 2 - 0.018, 0.1, H, "doors", n, 1, "bar", True)
    for j in range(n):
        yc = -W / 2 + W / n * (j + 0.5)
        for k in range(5):
            b.box((0.004, W / n * 0.5, 0.008), (D / 2 + 0.002, yc, H - 0.1 - 0.025 * k), 3)
    return b.build("cabinet", f"locker/{n}_doors", mats, top="rect")


def sideboard(rng: np.random.Generator) -> ShapeMesh:
    """A sideboard, TV or media unit: low and long, sliding or hinged doors, an open
    compartment, drawers, on legs or a plinth."""
    b = MeshBuilder()
    body = bm.board(rng)
    mats = [
        body,
        bm.board(rng) if rng.random() < 0.5 else body,
        bm.metal(rng),
        bm.solid(np.asarray(body.color) * 0.4),
    ]
    W, D, H = u(rng, 1.2, 2.0), u(rng, 0.38, 0.5), u(rng, 0.45, 0.85)
    base = pick(rng, ("legs", "plinth", "frame"))
    z0 = u(rng, 0.1, 0.25) if base != "plinth" else u(rng, 0.04, 0.08)
    b.box((D - 0.018, W, H - z0), (-0.009, 0, z0 + (H - z0) / 2), 0)
    layout = pick(rng, ("sliding", "open_middle", "doors_drawers"))
    xf = D / 2 - 0.018
    if layout == "sliding":
        for k, sy in enumerate((-1, 1)):
            b.box(
                (0.018, W / 2 + 0.04, H - z0 - 0.03),
                (xf + 0.009 + 0.02 * k, sy * (W / 4 - 0.02), z0 + (H - z0) / 2),
                1,
            )
            handle(
                b, "recess", xf + 0.018 + 0.02 * k, sy * 0.06, z0 + (H - z0) / 2, 3, vertical=True
            )
    elif layout == "open_middle":
        side = W * u(rng, 0.25, 0.33)
        b.box((0.02, W - 2 * side, H - z0 - 0.06), (xf - 0.004, 0, z0 + (H - z0) / 2), 3)
        kind = pick(rng, ("knob", "bar", "cup"))
        for sy in (-1, 1):  # a door each side of the open middle, hinged at the outer edge
            b.box(
                (0.018, side - 0.004, H - z0 - 0.02),
                (xf + 0.009, sy * (W / 2 - side / 2), z0 + (H - z0) / 2),
                1,
            )
            handle(
                b,
                kind,
                xf + 0.018,
                sy * (W / 2 - side + 0.05),
                z0 + (H - z0) * 0.6,
                2,
                vertical=True,
            )
    else:
        _fronts(
            b,
            rng,
            W,
            xf,
            z0 + 0.01,
            z0 + (H - z0) * 0.75,
            "doors",
            int(rng.integers(2, 5)),
            1,
            pick(rng, ("bar", "knob", "cup")),
            True,
        )
        _fronts(
            b,
            rng,
            W,
            xf,
            z0 + (H - z0) * 0.75,
            H - 0.01,
            "drawers",
            int(rng.integers(2, 5)),
            1,
            pick(rng, ("bar", "knob", "cup")),
            False,
        )
    if base == "legs":
        for sx in (-1, 1):
            for sy in (-1, 1):
                leg(b, rng, "tapered", sx * (D / 2 - 0.06), sy * (W / 2 - 0.08), z0, 0.045, 2)
    elif base == "frame":
        for sy in (-1, 1):
            y = sy * (W / 2 - 0.1)
            for sx in (-1, 1):
                b.box((0.025, 0.025, z0), (sx * (D / 2 - 0.04), y, z0 / 2), 2)
            b.box((D - 0.06, 0.025, 0.025), (0, y, z0 - 0.0125), 2)
    else:
        b.box((D - 0.06, W - 0.06, z0), (-0.03, 0, z0 / 2), 0)
    return b.build("cabinet", f"sideboard/{layout}/{base}", mats, top="rect")


def kitchen_cabinet(rng: np.random.Generator) -> ShapeMesh:
    """A kitchen or bathroom base cabinet: a stone or wood counter with an overhang, a recessed
    toe kick, a drawer row over doors, bar or knob handles."""
    b = MeshBuilder()
    mats = [
        bm.board(rng),
        bm.paint(rng) if rng.random() < 0.5 else bm.board(rng),
        bm.metal(rng),
        bm.top(rng),
        bm.solid(np.full(3, u(rng, 0.05, 0.2))),
    ]
    cols = int(rng.integers(1, 4))
    W, D, H = cols * u(rng, 0.4, 0.6), u(rng, 0.5, 0.62), u(rng, 0.82, 0.92)
    ct = u(rng, 0.02, 0.04)
    b.box((D + 0.03, W + 0.02, ct), (0.015, 0, H - ct / 2), 3)
    kick = u(rng, 0.08, 0.12)
    b.box((D - 0.018, W, H - ct - kick), (-0.009, 0, kick + (H - ct - kick) / 2), 0)
    b.box((D - 0.08, W, kick), (-0.04, 0, kick / 2), 4)
    hk = pick(rng, ("bar", "knob", "recess"))
    top_row = u(rng, 0.14, 0.2)
    z_split = H - ct - top_row
    _fronts(b, rng, W, D / 2 - 0.018, z_split, H - ct - 0.004, "drawers", cols, 1, hk, False)
    _fronts(b, rng, W, D / 2 - 0.018, kick, z_split, "doors", cols, 1, hk, True)
    return b.build("cabinet", f"kitchen/{cols}_cols/{hk}", mats, top="rect")


CABINETS = (dresser, filing_cabinet, locker, sideboard, kitchen_cabinet)
