"""Broad grammars of open vessels: trash bins and bathtubs.

Conventions as in ``synth.broad.seating``: own frame x forward, y left, z up, metres (a
bathtub's long side along y); the first token of ``variant`` names the grammar.
"""

from __future__ import annotations

import numpy as np

from synth.broad import materials as bm
from synth.broad.parts import ellipsoid, pick, ring, rod, u
from synth.shapes import MeshBuilder, ShapeMesh, rot_x, rot_y

# --------------------------------------------------------------------------------------------
# Trash bins.


def pedal_bin(rng: np.random.Generator) -> ShapeMesh:
    """A pedal bin: round, oval or rounded-square body, a domed or flat lid, a pedal."""
    b = MeshBuilder()
    mats = [
        bm.metal(rng) if rng.random() < 0.6 else bm.plastic(rng),
        bm.plastic(rng),
        bm.metal(rng),
    ]
    shape = pick(rng, ("round", "oval", "square"))
    h = u(rng, 0.3, 0.7)
    r = u(rng, 0.12, 0.18)
    rx, ry = (r, r) if shape == "round" else ((r * 0.75, r * 1.1) if shape == "oval" else (r, r))
    sections = 8 if shape == "square" else 24
    b.cylinder((rx, ry), h, (0, 0, h / 2), 0, sections=sections)
    lid = pick(rng, ("dome", "flat"))
    if lid == "dome":
        ellipsoid(b, (rx, ry, 0.05), (0, 0, h), 1 if rng.random() < 0.5 else 0)
    else:
        b.cylinder((rx * 1.02, ry * 1.02), 0.02, (0, 0, h + 0.01), 1, sections=sections)
    b.box((0.06, 0.08, 0.02), (rx + 0.025, 0, 0.03), 2)
    b.cylinder((rx * 1.01, ry * 1.01), 0.02, (0, 0, 0.01), 1, sections=sections)
    return b.build("trashbin", f"pedal/{shape}/{lid}", mats)


def wire_bin(rng: np.random.Generator) -> ShapeMesh:
    """A wire-mesh or slatted wastepaper basket: rings and vertical bars, open, round or
    square, often tapered."""
    b = MeshBuilder()
    mats = [bm.metal(rng), bm.solid(np.full(3, u(rng, 0.05, 0.3)))]
    h, r = u(rng, 0.26, 0.4), u(rng, 0.1, 0.16)
    flare = u(rng, 1.0, 1.3)
    square = rng.random() < 0.3
    b.cylinder(r, 0.006, (0, 0, 0.003), 1, sections=4 if square else 20)
    for z in np.linspace(0.005, h, int(rng.integers(3, 6))):
        rz = r * (1 + (flare - 1) * z / h)
        ring(b, rz, rz, 0.006, 0.008, float(z) - 0.004, 0, segments=4 if square else 20)
    n = int(rng.integers(12, 25))
    for k in range(n):
        a = 2 * np.pi * k / n
        rod(
            b,
            (r * np.cos(a), r * np.sin(a), 0.0),
            (r * flare * np.cos(a), r * flare * np.sin(a), h),
            0.002,
            0,
            sections=4,
        )
    return b.build("trashbin", f"wire/{'square' if square else 'round'}", mats)


def multi_bin(rng: np.random.Generator) -> ShapeMesh:
    """A recycling station: two or three square bins side by side with coloured lids."""
    b = MeshBuilder()
    n = int(rng.integers(2, 4))
    mats = [bm.plastic(rng) if rng.random() < 0.5 else bm.metal(rng)]
    mats += [bm.plastic(rng) for _ in range(n)]
    w, d, h = u(rng, 0.2, 0.3), u(rng, 0.25, 0.4), u(rng, 0.45, 0.75)
    for k in range(n):
        y = (k - (n - 1) / 2) * (w + 0.01)
        b.box((d, w, h), (0, y, h / 2), 0, top_scale=u(rng, 1.0, 1.05))
        b.box((d + 0.015, w + 0.01, 0.03), (0, y, h + 0.015), 1 + k)
        b.box((0.01, w * 0.5, 0.04), (d / 2 + 0.012, y, h - 0.03), 1 + k)
    return b.build("trashbin", f"multi/{n}_bins", mats)


def swing_bin(rng: np.random.Generator) -> ShapeMesh:
    """A tall kitchen bin with a swing or butterfly top, or an open bin with its bag folded
    over the rim; hexagonal, octagonal or square."""
    b = MeshBuilder()
    mats = [
        bm.plastic(rng) if rng.random() < 0.6 else bm.metal(rng),
        bm.plastic(rng),
        bm.solid(np.asarray(bm.plastic(rng).color) * 0.9),
    ]
    sides = int(rng.choice([4, 6, 8]))
    r, h = u(rng, 0.13, 0.2), u(rng, 0.45, 0.75)
    b.cylinder(r, h, (0, 0, h / 2), 0, sections=sides)
    top = pick(rng, ("swing", "bag"))
    if top == "swing":
        b.cylinder(r * 1.02, 0.08, (0, 0, h + 0.04), 1, sections=sides, top_scale=0.85)
        b.box((0.02, r * 1.1, 0.09), (0, 0, h + 0.1), 1, rot=rot_y(0.25))
    else:
        b.cylinder(r * 1.03, 0.05, (0, 0, h - 0.02), 2, sections=sides)
    return b.build("trashbin", f"swing/{sides}_sides/{top}", mats)


TRASHBINS = (pedal_bin, wire_bin, multi_bin, swing_bin)

# --------------------------------------------------------------------------------------------
# Bathtubs (long side along y, the open top up).


def clawfoot_tub(rng: np.random.Generator) -> ShapeMesh:
    """A freestanding clawfoot or slipper tub: an oval shell with a rolled rim, one or both
    ends raised, on four feet or a plinth."""
    b = MeshBuilder()
    mats = [
        bm.porcelain(rng),
        bm.paint(rng) if rng.random() < 0.5 else bm.porcelain(rng),
        bm.metal(rng),
    ]
    L, D, H = u(rng, 1.5, 1.75), u(rng, 0.7, 0.8), u(rng, 0.55, 0.7)
    base = pick(rng, ("feet", "plinth"))
    z0 = u(rng, 0.1, 0.16) if base == "feet" else u(rng, 0.05, 0.1)
    rx, ry = D / 2, L / 2
    hz = H - z0
    ring(b, rx * 0.93, ry * 0.93, 0.05, hz * 0.4, z0, 1, segments=24, top_scale=1.0)
    ring(
        b, rx * 0.93, ry * 0.93, 0.05, hz * 0.6, z0 + hz * 0.4, 1, segments=24, top_scale=1.0 / 0.93
    )
    b.cylinder((rx * 0.9, ry * 0.9), 0.05, (0, 0, z0 + 0.04), 0, sections=24)
    ring(b, rx, ry, 0.04, 0.03, H - 0.03, 0, segments=24)
    slipper = rng.random() < 0.4
    if slipper:
        end = int(rng.choice([-1, 1]))
        b.box((D * 0.6, 0.06, 0.15), (0, end * (ry - 0.06), H + 0.06), 1, rot=rot_x(end * 0.5))
    if base == "feet":
        for sx in (-1, 1):
            for sy in (-1, 1):
                ellipsoid(
                    b, (0.045, 0.045, z0 / 2 + 0.01), (sx * rx * 0.6, sy * ry * 0.7, z0 / 2), 2
                )
    else:
        b.cylinder((rx * 0.7, ry * 0.75), z0, (0, 0, z0 / 2), 1, sections=20)
    return b.build("bathtub", f"clawfoot/{base}/{'slipper' if slipper else 'double_ended'}", mats)


def deck_tub(rng: np.random.Generator) -> ShapeMesh:
    """A drop-in tub set in a tiled or panelled deck: a raised frame around a recessed basin,
    a step in front sometimes, deck-mounted taps."""
    b = MeshBuilder()
    mats = [
        bm.porcelain(rng),
        bm.stone(rng) if rng.random() < 0.6 else bm.board(rng),
        bm.metal(rng),
    ]
    L, D, H = u(rng, 1.6, 1.85), u(rng, 0.78, 0.9), u(rng, 0.5, 0.62)
    rim = u(rng, 0.1, 0.18)
    for sy in (-1, 1):
        b.box((D, rim, H), (0, sy * (L / 2 - rim / 2), H / 2), 1)
    for sx in (-1, 1):
        b.box((rim, L - 2 * rim, H), (sx * (D / 2 - rim / 2), 0, H / 2), 1)
    b.box((D - 2 * rim, L - 2 * rim, 0.05), (0, 0, 0.1), 0)
    ring(b, D / 2 - rim, L / 2 - rim, 0.02, H - 0.12, 0.12, 0, segments=20)
    step = rng.random() < 0.3
    if step:
        b.box((0.25, L * 0.5, 0.18), (D / 2 + 0.125, 0, 0.09), 1)
    y = L / 2 - rim / 2
    b.cylinder(0.015, 0.16, (-D / 2 + rim / 2, y, H + 0.08), 2, sections=10)
    b.box((0.14, 0.025, 0.025), (-D / 2 + rim / 2 + 0.06, y, H + 0.15), 2)
    return b.build("bathtub", f"deck/{'step' if step else 'flat'}", mats)


def soaking_tub(rng: np.random.Generator) -> ShapeMesh:
    """A deep soaking tub: short and tall, square or round, wood-slatted or enamel."""
    b = MeshBuilder()
    wood = rng.random() < 0.5
    mats = [bm.porcelain(rng), bm.wood(rng) if wood else bm.porcelain(rng), bm.metal(rng)]
    shape = pick(rng, ("square", "round"))
    L, D, H = u(rng, 1.1, 1.4), u(rng, 0.75, 0.95), u(rng, 0.62, 0.8)
    if shape == "round":
        ring(b, D / 2, L / 2, 0.06, H, 0.0, 1, segments=24)
        b.cylinder((D / 2 - 0.05, L / 2 - 0.05), 0.06, (0, 0, 0.03), 0, sections=24)
    else:
        t = 0.06
        for sy in (-1, 1):
            b.box((D, t, H), (0, sy * (L / 2 - t / 2), H / 2), 1)
        for sx in (-1, 1):
            b.box((t, L - 2 * t, H), (sx * (D / 2 - t / 2), 0, H / 2), 1)
        b.box((D - 2 * t, L - 2 * t, 0.06), (0, 0, 0.03), 0)
        if wood:
            for k in range(1, 6):
                b.box((0.004, L, 0.01), (D / 2 + 0.002, 0, H * k / 6), 2)
    return b.build("bathtub", f"soaking/{shape}/{'wood' if wood else 'enamel'}", mats)


BATHTUBS = (clawfoot_tub, deck_tub, soaking_tub)
