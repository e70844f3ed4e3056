"""Broad grammars of the things one sits or lies on: chairs, sofas, beds.

Each builder takes a ``numpy.random.Generator`` and returns a :class:`synth.shapes.ShapeMesh`
in the object's own frame (x forward: a seat's front, a bed's foot; y left; z up; metres),
recentred on its tight box by ``MeshBuilder.build`` so that the annotation box is the tight
box of the mesh. The first token of ``variant`` names the grammar.
"""

from __future__ import annotations

import numpy as np

from synth.broad import materials as bm
from synth.broad.parts import cushion, leg, pick, pillow, rod, u
from synth.shapes import MeshBuilder, ShapeMesh, rot_y, rot_z

# --------------------------------------------------------------------------------------------
# Chairs.


def cantilever_chair(rng: np.random.Generator) -> ShapeMesh:
    """A tubular cantilever chair: each side one bent tube (floor runner, front upright, seat
    rail, back post); seat and back panels of fabric, leather, cane or wood."""
    b = MeshBuilder()
    mats = [
        bm.metal(rng) if rng.random() < 0.85 else bm.paint(rng),
        bm.upholstery(rng) if rng.random() < 0.7 else bm.wood(rng),
    ]
    w, d = u(rng, 0.42, 0.52), u(rng, 0.42, 0.52)
    sh, bh = u(rng, 0.43, 0.48), u(rng, 0.35, 0.48)
    r = u(rng, 0.009, 0.014)
    lean = u(rng, 0.0, 0.12)
    arms = rng.random() < 0.3
    for sy in (-1, 1):
        y = sy * (w / 2 - r)
        front, back = d / 2, -d / 2
        pts = [
            (back + 0.05, y, r),
            (front, y, r),
            (front - 0.04, y, sh - 0.03),
            (back + 0.02, y, sh - 0.03),
            (back - lean * bh, y, sh + bh),
        ]
        for p0, p1 in zip(pts[:-1], pts[1:]):
            rod(b, p0, p1, r, 0)
        if arms:
            az = sh + u(rng, 0.18, 0.24)
            rod(b, (back + 0.02 - lean * 0.3, y, az), (front - 0.05, y, az), r, 0)
            rod(b, (front - 0.05, y, az), (front - 0.04, y, sh - 0.03), r, 0)
    b.box((d - 0.04, w - 4 * r, 0.02), (0, 0, sh - 0.03 + r + 0.01), 1)
    back_h = bh * u(rng, 0.45, 0.8)
    R = rot_y(-np.arctan2(lean * bh, bh))
    c = np.array([-d / 2 + 0.02 - lean * (bh - back_h / 2), 0, sh + bh - back_h / 2])
    b.box((0.02, w - 4 * r, back_h), c, 1, rot=R)
    return b.build("chair", f"cantilever/{'arms' if arms else 'no_arms'}", mats)


def armchair(rng: np.random.Generator) -> ShapeMesh:
    """An upholstered armchair: club (low boxy arms), wingback (tall back with wings) or lounge
    (low and deep); seat cushion, optional back cushion, on legs or a skirt."""
    b = MeshBuilder()
    kind = pick(rng, ("club", "wingback", "lounge"))
    body = bm.upholstery(rng)
    mats = [body, body if rng.random() < 0.6 else bm.fabric(rng), bm.frame(rng)]
    w, d = u(rng, 0.7, 0.92), u(rng, 0.72, 0.92)
    h = {"club": u(rng, 0.75, 0.88), "wingback": u(rng, 1.0, 1.12), "lounge": u(rng, 0.68, 0.8)}[
        kind
    ]
    sh = u(rng, 0.38, 0.45) if kind != "lounge" else u(rng, 0.33, 0.4)
    legs = rng.random() < 0.6
    z0 = u(rng, 0.08, 0.18) if legs else 0.0
    aw = u(rng, 0.1, 0.2)
    ah = sh + u(rng, 0.15, 0.25) if kind != "wingback" else sh + u(rng, 0.18, 0.24)
    bt = u(rng, 0.14, 0.22)
    ct = u(rng, 0.1, 0.15)
    b.box((d, w, sh - ct - z0), (0, 0, z0 + (sh - ct - z0) / 2), 0)  # base
    b.box((bt, w, h - z0), (-d / 2 + bt / 2, 0, z0 + (h - z0) / 2), 0)  # back
    for sy in (-1, 1):
        b.box((d - bt, aw, ah - z0), (bt / 2, sy * (w / 2 - aw / 2), z0 + (ah - z0) / 2), 0)
        if kind == "wingback":
            wing_h = h - ah - 0.05
            b.box(
                (0.22, aw * 0.8, wing_h),
                (-d / 2 + bt + 0.11, sy * (w / 2 - aw * 0.4), ah + wing_h / 2),
                0,
            )
    cushion(
        b,
        (d - bt - 0.02, w - 2 * aw - 0.01, ct),
        (bt / 2, 0, sh - ct / 2),
        1,
        puff=u(rng, 0.0, 0.4),
    )
    if rng.random() < 0.6:
        bc = u(rng, 0.1, 0.16)
        b.box(
            (bc, w - 2 * aw - 0.02, (h - sh) * 0.75),
            (-d / 2 + bt + bc / 2, 0, sh + (h - sh) * 0.38),
            1,
        )
    if legs:
        profile = pick(rng, ("tapered", "round", "square", "turned"))
        for sx in (-1, 1):
            for sy in (-1, 1):
                leg(b, rng, profile, sx * (d / 2 - 0.06), sy * (w / 2 - 0.06), z0, 0.045, 2)
    return b.build("chair", f"armchair/{kind}/{'legs' if legs else 'skirt'}", mats)


def folding_chair(rng: np.random.Generator) -> ShapeMesh:
    """A folding chair: crossed legs seen from the side, a slim seat and a slatted or panel
    back."""
    b = MeshBuilder()
    mats = [bm.frame(rng), bm.board(rng) if rng.random() < 0.6 else bm.plastic(rng)]
    w, d, sh = u(rng, 0.4, 0.46), u(rng, 0.42, 0.48), u(rng, 0.44, 0.47)
    bh = u(rng, 0.3, 0.4)
    r = u(rng, 0.01, 0.014)
    for sy in (-1, 1):
        y = sy * (w / 2 - r)
        rod(b, (-d / 2, y, 0), (d / 2 - 0.02, y, sh - 0.02), r, 0, square=True)
        rod(b, (d / 2, y, 0), (-d / 2 + 0.03, y, sh + bh), r, 0, square=True)
    b.box((d - 0.04, w - 4 * r, 0.018), (0.01, 0, sh), 1)
    n = int(rng.integers(1, 4))
    for k in range(n):
        z = sh + bh - 0.04 - k * 0.09
        x = -d / 2 + 0.03 + (sh + bh - z) / (sh + bh) * d * 0.05
        b.box((0.015, w - 4 * r, 0.07), (x, 0, z), 1)
    rod(b, (-d / 2 + 0.02, -w / 2 + r, 0.15), (-d / 2 + 0.02, w / 2 - r, 0.15), r * 0.8, 0)
    return b.build("chair", f"folding/{n}_slats", mats)


def shell_chair(rng: np.random.Generator) -> ShapeMesh:
    """A moulded shell chair: a bucket seat (tapered elliptic shell with a raised back) on
    splayed dowel legs, a wire cross base or a swivel disc."""
    b = MeshBuilder()
    mats = [
        bm.plastic(rng) if rng.random() < 0.7 else bm.wood(rng),
        bm.frame(rng),
        bm.upholstery(rng),
    ]
    w, d = u(rng, 0.45, 0.55), u(rng, 0.44, 0.54)
    sh = u(rng, 0.42, 0.47)
    base = pick(rng, ("dowel", "wire", "swivel"))
    st = 0.06
    b.cylinder((d / 2, w / 2), st, (0, 0, sh - st / 2), 0, sections=20, top_scale=1.05)
    if rng.random() < 0.4:
        b.cylinder((d / 2 - 0.04, w / 2 - 0.04), 0.015, (0.01, 0, sh + 0.0075), 2, sections=20)
    bh = u(rng, 0.3, 0.42)
    tilt = u(rng, 0.1, 0.25)
    R = rot_y(-tilt)
    c = np.array([-d / 2 + 0.04 - np.sin(tilt) * bh / 2, 0, sh + np.cos(tilt) * bh / 2 - 0.02])
    b.cylinder((0.03, w / 2 * u(rng, 0.9, 1.02)), bh, c, 0, rot=R, sections=20)
    under = sh - st
    if base == "dowel":
        spread = u(rng, 0.03, 0.07)
        for sx in (-1, 1):
            for sy in (-1, 1):
                top = (sx * d * 0.25, sy * w * 0.25, under)
                foot = (sx * (d * 0.25 + spread + 0.05), sy * (w * 0.25 + spread), 0.0)
                rod(b, foot, top, 0.015, 1)
        rod(b, (-d * 0.3, -w * 0.28, 0.2), (-d * 0.3, w * 0.28, 0.2), 0.006, 1)
        rod(b, (d * 0.3, -w * 0.28, 0.2), (d * 0.3, w * 0.28, 0.2), 0.006, 1)
    elif base == "wire":
        for sx in (-1, 1):
            for sy in (-1, 1):
                foot = (sx * d * 0.38, sy * w * 0.38, 0.0)
                rod(b, foot, (sx * d * 0.2, sy * w * 0.2, under), 0.006, 1)
                rod(b, foot, (0, 0, under * 0.5), 0.005, 1)
    else:
        b.cylinder(0.025, under - 0.02, (0, 0, 0.02 + (under - 0.02) / 2), 1, sections=12)
        b.cylinder(u(rng, 0.2, 0.26), 0.02, (0, 0, 0.01), 1, sections=24)
    return b.build("chair", f"shell/{base}", mats)


def task_chair(rng: np.random.Generator) -> ShapeMesh:
    """An office task chair with a high back (optional headrest), gas lift, five-star base
    with casters and T-shaped armrests."""
    b = MeshBuilder()
    mats = [bm.plastic(rng) if rng.random() < 0.6 else bm.metal(rng), bm.upholstery(rng)]
    w, d, sh = u(rng, 0.48, 0.56), u(rng, 0.46, 0.52), u(rng, 0.44, 0.52)
    st = u(rng, 0.06, 0.09)
    cushion(b, (d, w, st), (0, 0, sh - st / 2), 1, puff=0.35)
    under = sh - st
    b.box((0.18, 0.18, 0.05), (0, 0, under - 0.025), 0)
    b.cylinder(0.028, under - 0.13, (0, 0, 0.08 + (under - 0.13) / 2), 0, sections=14)
    star = u(rng, 0.3, 0.34)
    a0 = u(rng, 0, 2 * np.pi / 5)
    for k in range(5):
        a = a0 + 2 * np.pi * k / 5
        R = rot_z(a)
        b.box((star, 0.045, 0.035), R @ np.array([star / 2, 0, 0.075]), 0, rot=R)
        b.cylinder(0.028, 0.05, R @ np.array([star - 0.02, 0, 0.028]), 0, sections=10, rot=_rx90())
    bh = u(rng, 0.5, 0.7)
    tilt = u(rng, 0.05, 0.2)
    R = rot_y(-tilt)
    pivot = np.array([-d / 2 + 0.03, 0.0, sh + 0.04])
    b.box((0.05, w * u(rng, 0.85, 0.98), bh), pivot + R @ np.array([0, 0, bh / 2]), 1, rot=R)
    b.box((0.03, 0.06, 0.12), pivot + np.array([0.02, 0, -0.06]), 0)
    head = rng.random() < 0.4
    if head:
        b.box((0.06, w * 0.55, 0.14), pivot + R @ np.array([0.0, 0, bh + 0.1]), 1, rot=R)
        b.box((0.02, 0.04, 0.06), pivot + R @ np.array([0.0, 0, bh + 0.02]), 0, rot=R)
    if rng.random() < 0.75:
        az = sh + u(rng, 0.18, 0.25)
        for sy in (-1, 1):
            y = sy * (w / 2 + 0.03)
            b.box((0.025, 0.03, az - sh + 0.02), (-0.05, y, sh + (az - sh) / 2 - 0.01), 0)
            b.box((0.26, 0.07, 0.03), (-0.02, y, az), 0)
    return b.build("chair", f"task/{'headrest' if head else 'no_headrest'}", mats)


def counter_chair(rng: np.random.Generator) -> ShapeMesh:
    """A counter or bar chair: a high seat (0.6-0.78 m) with a short back, four legs or a
    pedestal, and a footrest."""
    b = MeshBuilder()
    mats = [bm.frame(rng), bm.upholstery(rng) if rng.random() < 0.6 else bm.wood(rng)]
    w, d, sh = u(rng, 0.4, 0.48), u(rng, 0.4, 0.46), u(rng, 0.6, 0.78)
    b.box((d, w, 0.05), (0, 0, sh - 0.025), 1)
    bh = u(rng, 0.18, 0.32)
    b.box((0.03, w, bh), (-d / 2 + 0.015, 0, sh + bh / 2 + 0.02), 1)
    for sy in (-1, 1):
        b.box((0.02, 0.02, bh), (-d / 2 + 0.015, sy * (w / 2 - 0.02), sh + bh / 2), 0)
    base = pick(rng, ("legs", "pedestal"))
    under = sh - 0.05
    if base == "legs":
        for sx in (-1, 1):
            for sy in (-1, 1):
                foot = (sx * (d / 2 - 0.01), sy * (w / 2 - 0.01), 0.0)
                rod(b, foot, (sx * (d / 2 - 0.05), sy * (w / 2 - 0.05), under), 0.013, 0)
        fz = u(rng, 0.22, 0.32)
        f = 1 - fz / under
        hx, hy = d / 2 - 0.01 - 0.04 * (1 - f), w / 2 - 0.01 - 0.04 * (1 - f)
        for p0, p1 in (
            ((hx, -hy), (hx, hy)),
            ((-hx, -hy), (-hx, hy)),
            ((-hx, hy), (hx, hy)),
            ((-hx, -hy), (hx, -hy)),
        ):
            rod(b, (*p0, fz), (*p1, fz), 0.008, 0)
    else:
        b.cylinder(0.035, under, (0, 0, under / 2), 0, sections=14)
        b.cylinder(u(rng, 0.19, 0.23), 0.02, (0, 0, 0.01), 0, sections=24)
        b.cylinder(0.17, 0.02, (0, 0, u(rng, 0.22, 0.3)), 0, sections=20)
    return b.build("chair", f"counter/{base}", mats)


CHAIRS = (cantilever_chair, armchair, folding_chair, shell_chair, task_chair, counter_chair)


# --------------------------------------------------------------------------------------------
# Sofas.


def _sofa_legs(
    b: MeshBuilder,
    rng: np.random.Generator,
    d: float,
    w: float,
    z0: float,
    mat: int,
    x_extra: float = 0.0,
) -> str:
    profile = pick(rng, ("tapered", "round", "square", "turned", "splayed"))
    n_y = 3 if w > 2.0 else 2
    for x in (-d / 2 + 0.06, d / 2 + x_extra - 0.06):
        for y in np.linspace(-w / 2 + 0.06, w / 2 - 0.06, n_y):
            splay = (0.03 * np.sign(x), 0.03 * np.sign(y)) if profile == "splayed" else (0, 0)
            leg(b, rng, profile, x, float(y), z0, 0.045, mat, splay=splay)
    return profile


def chesterfield_sofa(rng: np.random.Generator) -> ShapeMesh:
    """A Chesterfield: arms as high as the back with rolled tops, a buttoned back, two or
    three seat cushions, on short turned legs or bun feet."""
    b = MeshBuilder()
    body = bm.leather(rng) if rng.random() < 0.6 else bm.fabric(rng)
    mats = [body, body, bm.wood(rng), bm.solid(np.asarray(body.color) * 0.5)]
    W, D, H = u(rng, 1.6, 2.3), u(rng, 0.85, 1.0), u(rng, 0.7, 0.8)
    z0, sh = u(rng, 0.06, 0.12), u(rng, 0.42, 0.47)
    ar = u(rng, 0.07, 0.1)
    aw = 2 * ar + 0.04
    bt = u(rng, 0.18, 0.24)
    b.box((D, W, sh - 0.12 - z0), (0, 0, z0 + (sh - 0.12 - z0) / 2), 0)
    b.box((bt, W, H - z0 - ar), (-D / 2 + bt / 2, 0, z0 + (H - z0 - ar) / 2), 0)
    b.cylinder(ar, W, (-D / 2 + bt / 2, 0, H - ar), 0, rot=_rx90(), sections=14)
    for sy in (-1, 1):
        y = sy * (W / 2 - aw / 2)
        b.box((D, aw, H - z0 - ar), (0, y, z0 + (H - z0 - ar) / 2), 0)
        b.cylinder(ar * 1.15, D, (0, y, H - ar), 0, rot=_ry90(), sections=14)
    n = int(rng.integers(2, 4))
    inner = W - 2 * aw
    for k in range(n):
        y = -inner / 2 + inner / n * (k + 0.5)
        cushion(b, (D - bt - 0.02, inner / n - 0.01, 0.12), (bt / 2, y, sh - 0.06), 1, puff=0.3)
    rows, cols = 2, max(4, int(inner / 0.2))
    for i in range(rows):
        for j in range(cols):
            z = sh + 0.1 + (H - sh - 0.2) * (i + 0.5) / rows
            y = -inner / 2 + inner * (j + 0.5 + 0.5 * (i % 2)) / (cols + 0.5)
            b.box((0.008, 0.02, 0.02), (-D / 2 + bt + 0.004, y, z), 3)
    _sofa_legs(b, rng, D, W, z0, 2)
    return b.build("sofa", f"chesterfield/{n}_cushions", mats)


def _rx90() -> np.ndarray:
    return np.array([[1.0, 0, 0], [0, 0, -1.0], [0, 1.0, 0]])


def _ry90() -> np.ndarray:
    return np.array([[0, 0, 1.0], [0, 1.0, 0], [-1.0, 0, 0]])


def modern_sofa(rng: np.random.Generator) -> ShapeMesh:
    """A mid-century or modern sofa: thin slab arms (or none), loose back cushions, throw
    pillows, on splayed, tapered or metal legs; two- or three-seater."""
    b = MeshBuilder()
    body = bm.upholstery(rng)
    mats = [body, body if rng.random() < 0.5 else bm.fabric(rng), bm.frame(rng), bm.textile(rng)]
    seats = int(rng.integers(2, 4))
    W = seats * u(rng, 0.58, 0.72) + 0.2
    D, H = u(rng, 0.78, 0.95), u(rng, 0.72, 0.88)
    z0 = u(rng, 0.12, 0.22)
    sh = u(rng, 0.4, 0.46)
    arm = pick(rng, ("slab", "track", "none"), (0.45, 0.4, 0.15))
    aw = {"slab": u(rng, 0.05, 0.09), "track": u(rng, 0.14, 0.22), "none": 0.0}[arm]
    ah = sh + u(rng, 0.12, 0.22)
    bt = u(rng, 0.08, 0.14)
    b.box((D, W, sh - 0.12 - z0 + 0.02), (0, 0, z0 + (sh - 0.1 - z0) / 2), 0)
    b.box((bt, W, H - z0 - 0.12), (-D / 2 + bt / 2, 0, z0 + (H - z0 - 0.12) / 2), 0)
    for sy in (-1, 1) if aw else ():
        b.box((D, aw, ah - z0), (0, sy * (W / 2 - aw / 2), z0 + (ah - z0) / 2), 0)
    inner = W - 2 * aw
    for k in range(seats):
        y = -inner / 2 + inner / seats * (k + 0.5)
        cushion(
            b,
            (D - bt - 0.03, inner / seats - 0.012, 0.12),
            (bt / 2, y, sh - 0.06),
            1,
            puff=u(rng, 0.0, 0.3),
        )
        bc = u(rng, 0.12, 0.18)
        back_h = H - sh + u(rng, -0.04, 0.02)
        b.box(
            (bc, inner / seats - 0.02, back_h),
            (-D / 2 + bt + bc / 2 - 0.01, y, sh + back_h / 2),
            1,
            rot=rot_y(-0.1),
        )
    for k in range(int(rng.integers(0, 3))):
        y = (inner / 2 - 0.25) * (1 if k == 0 else -1)
        pillow(
            b,
            rng,
            (0.12, 0.4, 0.4),
            (-D / 2 + bt + 0.2, y, sh + 0.2),
            3,
            tilt=-0.25,
            yaw=u(rng, -0.3, 0.3),
        )
    profile = _sofa_legs(b, rng, D, W, z0, 2)
    return b.build("sofa", f"modern/{seats}_seats/{arm}_arms/{profile}", mats)


def daybed_sofa(rng: np.random.Generator) -> ShapeMesh:
    """A daybed or futon: a mattress on a low slatted frame, a back rail and low side rails,
    pillows along the back."""
    b = MeshBuilder()
    mats = [bm.board(rng), bm.textile(rng), bm.textile(rng)]
    W, D = u(rng, 1.8, 2.1), u(rng, 0.8, 0.95)
    z0, mt = u(rng, 0.15, 0.3), u(rng, 0.12, 0.18)
    b.box((D, W, 0.04), (0, 0, z0 - 0.02), 0)
    for x in (-D / 2 + 0.04, D / 2 - 0.04):
        for y in (-W / 2 + 0.04, W / 2 - 0.04):
            b.box((0.05, 0.05, z0), (x, y, z0 / 2), 0)
    b.box((D - 0.04, W - 0.06, mt), (0.01, 0, z0 + mt / 2), 1)
    back = u(rng, 0.35, 0.5)
    b.box((0.04, W, back), (-D / 2 + 0.02, 0, z0 + back / 2), 0)
    side = u(rng, 0.15, 0.35)
    for sy in (-1, 1):
        b.box((D, 0.04, side + mt), (0, sy * (W / 2 - 0.02), z0 + (side + mt) / 2), 0)
    n = int(rng.integers(2, 5))
    for k in range(n):
        y = -W / 2 + 0.15 + (W - 0.3) * (k + 0.5) / n
        pillow(
            b,
            rng,
            (0.14, min(0.5, (W - 0.3) / n), 0.42),
            (-D / 2 + 0.14, y, z0 + mt + 0.2),
            2,
            tilt=-0.2,
        )
    return b.build("sofa", f"daybed/{n}_pillows", mats)


def sectional_sofa(rng: np.random.Generator) -> ShapeMesh:
    """A modular sectional: a straight run of armless modules plus a corner chaise, low
    back, block arms at the ends, on a plinth."""
    b = MeshBuilder()
    body = bm.fabric(rng)
    mats = [body, body, bm.textile(rng)]
    mods = int(rng.integers(2, 4))
    mw = u(rng, 0.7, 0.9)
    aw = u(rng, 0.12, 0.2)
    W = mods * mw + 2 * aw
    D, H, sh = u(rng, 0.85, 1.0), u(rng, 0.65, 0.78), u(rng, 0.38, 0.44)
    ext = u(rng, 0.6, 0.85)
    side = int(rng.choice([-1, 1]))
    b.box((D, W, sh - 0.1), (0, 0, (sh - 0.1) / 2), 0)
    b.box((0.2, W, H), (-D / 2 + 0.1, 0, H / 2), 0)
    cy = side * (W / 2 - aw - mw / 2)
    b.box(
        (ext, mw + aw, sh - 0.1),
        (D / 2 + ext / 2, side * (W / 2 - (mw + aw) / 2), (sh - 0.1) / 2),
        0,
    )
    for sy in (-1, 1):
        length = D + (ext if sy == side else 0.0)
        b.box(
            (length, aw, sh + 0.15),
            (-D / 2 + length / 2, sy * (W / 2 - aw / 2), (sh + 0.15) / 2),
            0,
        )
    for k in range(mods):
        y = -W / 2 + aw + mw * (k + 0.5)
        b.box((D - 0.22, mw - 0.01, 0.1), (0.1, y, sh - 0.05), 1)
        b.box(
            (0.16, mw - 0.02, H - sh - 0.02),
            (-D / 2 + 0.28, y, sh + (H - sh) / 2),
            1,
            rot=rot_y(-0.08),
        )
    b.box((ext - 0.02, mw - 0.01, 0.1), (D / 2 + ext / 2 - 0.01, cy, sh - 0.05), 1)
    for k in range(int(rng.integers(1, 4))):
        y = -W / 2 + aw + 0.3 + k * 0.45
        pillow(
            b,
            rng,
            (0.12, 0.42, 0.42),
            (-D / 2 + 0.42, y, sh + 0.22),
            2,
            tilt=-0.25,
            yaw=u(rng, -0.4, 0.4),
        )
    return b.build("sofa", f"sectional/{mods}_modules", mats)


SOFAS = (chesterfield_sofa, modern_sofa, daybed_sofa, sectional_sofa)


# --------------------------------------------------------------------------------------------
# Beds (head at -x, foot at +x).


def _bedding(
    b: MeshBuilder,
    rng: np.random.Generator,
    L: float,
    W: float,
    mtop: float,
    mats: tuple[int, int, int],
) -> int:
    """Duvet, optional throw at the foot, and 1-4 pillows on a mattress whose top is at
    ``mtop``; returns the number of pillows."""
    duvet, pillow_mat, throw = mats
    cover = L * u(rng, 0.6, 0.85)
    thick = u(rng, 0.04, 0.1)
    hang = u(rng, 0.0, 0.2)
    b.box((cover, W + 0.04, thick), (L / 2 - cover / 2, 0, mtop + thick / 2), duvet)
    if hang > 0.03:
        for sy in (-1, 1):
            b.box(
                (cover, 0.015, hang),
                (L / 2 - cover / 2, sy * (W / 2 + 0.02), mtop - hang / 2 + 0.01),
                duvet,
            )
    if rng.random() < 0.4:
        b.box((0.45, W + 0.06, 0.025), (L / 2 - 0.3, 0, mtop + thick + 0.012), throw)
    n = int(rng.integers(1, 3)) * (1 if W < 1.2 else 2)
    per_row = 1 if W < 1.2 else 2
    for k in range(n):
        row, col = divmod(k, per_row)
        pw = (W - 0.1) / per_row
        y = -W / 2 + 0.05 + pw * (col + 0.5)
        pillow(
            b,
            rng,
            (u(rng, 0.3, 0.42), pw - 0.06, u(rng, 0.1, 0.16)),
            (-L / 2 + 0.22 + 0.12 * row, y, mtop + 0.07 + 0.04 * row),
            pillow_mat,
            tilt=-0.3 * row,
            yaw=u(rng, -0.05, 0.05),
        )
    return n


def _bed_size(rng: np.random.Generator) -> tuple[float, float]:
    W = u(rng, *((0.9, 1.0), (1.35, 1.45), (1.5, 1.65), (1.8, 1.95))[int(rng.integers(4))])
    return u(rng, 1.95, 2.12), W


def platform_bed(rng: np.random.Generator) -> ShapeMesh:
    """A low platform bed: a wide base over a recessed plinth, a long low headboard panel
    (optionally with side shelves), the mattress set into it."""
    b = MeshBuilder()
    mats = [
        bm.board(rng),
        bm.textile(rng),
        bm.textile(rng),
        bm.textile(rng),
        bm.solid(np.full(3, u(rng, 0.85, 0.95))),
    ]
    L, W = _bed_size(rng)
    lip = u(rng, 0.03, 0.12)
    bh = u(rng, 0.12, 0.22)
    b.box((L - 0.3, W - 0.3, 0.08), (0, 0, 0.04), 0)
    b.box((L + 2 * lip, W + 2 * lip, bh - 0.08), (0, 0, 0.08 + (bh - 0.08) / 2), 0)
    mth = u(rng, 0.16, 0.25)
    b.box((L - 0.02, W - 0.02, mth), (0, 0, bh + mth / 2), 4)
    hw = W + 2 * lip + (u(rng, 0.4, 1.0) if rng.random() < 0.4 else 0.0)
    hh = u(rng, 0.35, 0.7)
    b.box((0.05, hw, bh + hh), (-L / 2 - lip - 0.025, 0, (bh + hh) / 2), 0)
    n = _bedding(b, rng, L, W, bh + mth, (1, 2, 3))
    return b.build("bed", f"platform/{n}_pillows", mats)


def poster_bed(rng: np.random.Generator) -> ShapeMesh:
    """A four-poster: corner posts 1.6-2.1 m high, optional canopy rails, panel headboard,
    low footboard, on its posts."""
    b = MeshBuilder()
    mats = [
        bm.wood(rng) if rng.random() < 0.7 else bm.metal(rng),
        bm.textile(rng),
        bm.textile(rng),
        bm.textile(rng),
        bm.solid(np.full(3, u(rng, 0.85, 0.95))),
    ]
    L, W = _bed_size(rng)
    ph = u(rng, 1.6, 2.1)
    pr = u(rng, 0.025, 0.045)
    fz = u(rng, 0.22, 0.32)
    for sx in (-1, 1):
        for sy in (-1, 1):
            b.cylinder(pr, ph, (sx * (L / 2 - pr), sy * (W / 2 - pr), ph / 2), 0, sections=12)
    b.box((L - 4 * pr, W - 4 * pr, 0.1), (0, 0, fz - 0.05), 0)
    mth = u(rng, 0.2, 0.3)
    b.box((L - 4 * pr, W - 4 * pr, mth), (0, 0, fz + mth / 2), 4)
    hh = u(rng, 0.5, 0.8)
    b.box((0.03, W - 2 * pr, hh), (-L / 2 + pr, 0, fz + mth + hh / 2 - 0.1), 0)
    b.box((0.03, W - 2 * pr, 0.25), (L / 2 - pr, 0, fz + 0.12), 0)
    canopy = rng.random() < 0.6
    if canopy:
        for sy in (-1, 1):
            b.box((L, 0.04, 0.05), (0, sy * (W / 2 - pr), ph - 0.025), 0)
        for sx in (-1, 1):
            b.box((0.04, W, 0.05), (sx * (L / 2 - pr), 0, ph - 0.025), 0)
    n = _bedding(b, rng, L - 4 * pr, W - 4 * pr, fz + mth, (1, 2, 3))
    return b.build("bed", f"four_poster/{'canopy' if canopy else 'open'}/{n}_pillows", mats)


def upholstered_bed(rng: np.random.Generator) -> ShapeMesh:
    """An upholstered bed: a tall padded headboard (plain, channelled or buttoned), padded
    side rails, on short legs."""
    b = MeshBuilder()
    cover = bm.upholstery(rng)
    mats = [
        cover,
        bm.textile(rng),
        bm.textile(rng),
        bm.textile(rng),
        bm.solid(np.full(3, u(rng, 0.85, 0.95))),
        bm.frame(rng),
        bm.solid(np.asarray(cover.color) * 0.55),
    ]
    L, W = _bed_size(rng)
    z0, rail = u(rng, 0.06, 0.14), u(rng, 0.22, 0.32)
    b.box((L, W + 0.08, rail), (0, 0, z0 + rail / 2), 0)
    mth = u(rng, 0.18, 0.28)
    b.box((L - 0.06, W, mth), (0.02, 0, z0 + rail - 0.06 + mth / 2), 4)
    mtop = z0 + rail - 0.06 + mth
    hh, ht = u(rng, 1.0, 1.45), u(rng, 0.08, 0.14)
    style = pick(rng, ("plain", "channel", "buttoned", "wing"))
    b.box((ht, W + 0.12, hh), (-L / 2 - ht / 2, 0, hh / 2), 0)
    if style == "channel":
        n = int((W + 0.1) / 0.16)
        for k in range(n):
            y = -(W + 0.1) / 2 + (W + 0.1) * (k + 0.5) / n
            b.cylinder(0.035, hh - mtop - 0.1, (-L / 2 + 0.01, y, (hh + mtop) / 2), 0, sections=10)
    elif style == "buttoned":
        for i in range(3):
            for j in range(int(W / 0.2)):
                y = -W / 2 + 0.1 + 0.2 * j + 0.1 * (i % 2)
                b.box((0.006, 0.02, 0.02), (-L / 2 + 0.003, min(y, W / 2), mtop + 0.2 + i * 0.2), 6)
    elif style == "wing":
        for sy in (-1, 1):
            b.box((0.3, ht, hh * 0.9), (-L / 2 + 0.1, sy * (W / 2 + 0.06 + ht / 2), hh * 0.45), 0)
    for sx in (-1, 1):
        for sy in (-1, 1):
            leg(b, rng, "square", sx * (L / 2 - 0.05), sy * (W / 2 - 0.02), z0, 0.05, 5)
    n = _bedding(b, rng, L - 0.06, W, mtop, (1, 2, 3))
    return b.build("bed", f"upholstered/{style}/{n}_pillows", mats)


def bunk_bed(rng: np.random.Generator) -> ShapeMesh:
    """A bunk bed: two single mattresses stacked on four posts, guard rails and a ladder."""
    b = MeshBuilder()
    mats = [
        bm.wood(rng) if rng.random() < 0.6 else bm.metal(rng),
        bm.textile(rng),
        bm.textile(rng),
        bm.textile(rng),
        bm.solid(np.full(3, u(rng, 0.85, 0.95))),
    ]
    L, W = u(rng, 1.95, 2.05), u(rng, 0.92, 1.05)
    H = u(rng, 1.55, 1.75)
    pr = 0.035
    for sx in (-1, 1):
        for sy in (-1, 1):
            b.box((2 * pr, 2 * pr, H), (sx * (L / 2 - pr), sy * (W / 2 - pr), H / 2), 0)
    n = 0
    for z in (0.25, H * 0.62):
        b.box((L - 4 * pr, W - 2 * pr, 0.06), (0, 0, z - 0.03), 0)
        b.box((L - 4 * pr, W - 4 * pr, 0.14), (0, 0, z + 0.07), 4)
        n += _bedding(b, rng, L - 4 * pr, W - 4 * pr, z + 0.14, (1, 2, 3))
        for sx in (-1, 1):
            b.box((0.03, W - 2 * pr, 0.3), (sx * (L / 2 - pr), 0, z + 0.2), 0)
    for zr in (H * 0.62 + 0.3, H - 0.04):
        b.box((L * 0.6, 0.03, 0.05), (-L * 0.2, W / 2 - pr, zr), 0)
    lx = L / 2 - 0.25
    for dx in (-0.18, 0.18):
        b.box((0.04, 0.04, H * 0.62 + 0.25), (lx + dx, W / 2 + 0.02, (H * 0.62 + 0.25) / 2), 0)
    for k in range(int(H * 0.62 / 0.28)):
        b.box((0.36, 0.03, 0.03), (lx, W / 2 + 0.02, 0.3 + 0.28 * k), 0)
    return b.build("bed", f"bunk/{n}_pillows", mats)


def storage_bed(rng: np.random.Generator) -> ShapeMesh:
    """A captain's bed: a box base with two to four drawers on one or both sides and a low
    panel headboard, or a sleigh-like curved head and foot."""
    b = MeshBuilder()
    mats = [
        bm.board(rng),
        bm.textile(rng),
        bm.textile(rng),
        bm.textile(rng),
        bm.solid(np.full(3, u(rng, 0.85, 0.95))),
        bm.metal(rng),
    ]
    L, W = _bed_size(rng)
    bh = u(rng, 0.35, 0.48)
    b.box((L, W, bh), (0, 0, bh / 2), 0)
    sides = (-1, 1) if rng.random() < 0.5 else (int(rng.choice([-1, 1])),)
    n = int(rng.integers(2, 5))
    for sy in sides:
        for k in range(n):
            x = -L / 2 + L * (k + 0.5) / n
            b.box((L / n - 0.01, 0.018, bh - 0.1), (x, sy * (W / 2 + 0.009), bh / 2), 0)
            b.box((0.12, 0.02, 0.015), (x, sy * (W / 2 + 0.028), bh / 2 + 0.05), 5)
    mth = u(rng, 0.16, 0.24)
    b.box((L - 0.04, W - 0.04, mth), (0, 0, bh + mth / 2), 4)
    head = pick(rng, ("panel", "sleigh"))
    if head == "panel":
        hh = u(rng, 0.8, 1.1)
        b.box((0.05, W, hh), (-L / 2 - 0.025, 0, hh / 2), 0)
    else:
        hh = u(rng, 0.85, 1.05)
        b.box((0.06, W, hh - 0.1), (-L / 2 - 0.03, 0, (hh - 0.1) / 2), 0)
        b.cylinder(0.08, W, (-L / 2 - 0.08, 0, hh - 0.08), 0, rot=_rx90(), sections=14)
        b.box((0.06, W, bh + mth + 0.1), (L / 2 + 0.03, 0, (bh + mth + 0.1) / 2), 0)
        b.cylinder(0.06, W, (L / 2 + 0.06, 0, bh + mth + 0.08), 0, rot=_rx90(), sections=14)
    k = _bedding(b, rng, L - 0.04, W - 0.04, bh + mth, (1, 2, 3))
    return b.build("bed", f"storage/{head}/{len(sides)}_sides/{k}_pillows", mats)


BEDS = (platform_bed, poster_bed, upholstered_bed, bunk_bed, storage_bed)
