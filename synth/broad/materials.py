"""Materials of the broad style: the palettes that draw a material of a real-world family
(twelve woods, paints, laminates, fabrics, leathers, metals, plastics, stones, ...) over the
texture families of ``synth.broad.textures``.

The albedo model is the classic one (``synth.materials``); only the bank and the palettes
differ. A broad scene renders every surface against ``make_broad_bank``, so a classic shape
is re-dressed by :func:`redress` before it enters a broad scene.
"""

from __future__ import annotations

import dataclasses

import numpy as np

from synth import materials as cm
from synth.broad.textures import T
from synth.materials import Material, as_rgb, hsv_color, texture_offset
from synth.shapes import ShapeMesh

# --------------------------------------------------------------------------------------------
# Palettes: each draws one Material of a family of real-world surfaces.

_WOODS = (
    (0.62, 0.46, 0.30),
    (0.36, 0.22, 0.13),
    (0.52, 0.28, 0.17),
    (0.80, 0.64, 0.44),
    (0.25, 0.16, 0.10),
    (0.86, 0.80, 0.71),
    (0.72, 0.55, 0.35),
    (0.58, 0.36, 0.20),
    (0.45, 0.30, 0.18),
    (0.68, 0.66, 0.62),
    (0.12, 0.10, 0.09),
    (0.85, 0.70, 0.50),
)
"""Oak, walnut, cherry, pine, wenge, white-wash, teak, mahogany, ash, grey-wash, ebonised,
maple."""

_PAINTS = (
    ((0.0, 1.0), (0.0, 0.06), (0.88, 0.97)),  # whites and off-whites
    ((0.0, 1.0), (0.0, 0.05), (0.45, 0.8)),  # greys
    ((0.0, 1.0), (0.15, 0.35), (0.75, 0.95)),  # pastels
    ((0.0, 1.0), (0.4, 0.8), (0.35, 0.75)),  # strong colours
    ((0.0, 1.0), (0.0, 0.25), (0.08, 0.3)),  # charcoal, navy, black-green
    ((0.05, 0.14), (0.2, 0.5), (0.55, 0.9)),  # warm: beige, terracotta, sand
)


def tone(rng: np.random.Generator, kinds: tuple[int, ...] | None = None) -> np.ndarray:
    """(3,) RGB of a paint colour of the families ``kinds`` (indices into the paint table:
    0 whites, 1 greys, 2 pastels, 3 strong, 4 dark, 5 warm), any family when None."""
    k = int(rng.choice(kinds)) if kinds else int(rng.integers(len(_PAINTS)))
    h, sat, v = (rng.uniform(*r) for r in _PAINTS[k])
    return hsv_color(h, sat, v)


def material(
    rng: np.random.Generator, c1: np.ndarray, c2: np.ndarray, tex: str, scale: tuple[float, float]
) -> Material:
    """A Material lerping RGB ``c1`` to ``c2`` over texture family ``tex``, at a scale (tiles
    per metre) drawn from ``scale``, with a random texture offset."""
    return Material(
        as_rgb(np.clip(c1, 0, 1)),
        as_rgb(np.clip(c2, 0, 1)),
        T[tex],
        float(rng.uniform(*scale)),
        texture_offset(rng),
    )


def wood(rng: np.random.Generator) -> Material:
    """Solid or veneered wood: twelve species and stains, three grain figures."""
    base = np.asarray(_WOODS[int(rng.integers(len(_WOODS)))]) * rng.uniform(0.88, 1.12, 3)
    tex = ("wood_straight", "wood_flat", "wood_knots")[int(rng.choice(3, p=[0.45, 0.35, 0.2]))]
    return material(rng, base, base * rng.uniform(0.5, 0.8), tex, (0.8, 2.5))


def paint(rng: np.random.Generator, kinds: tuple[int, ...] | None = None) -> Material:
    """A painted or lacquered surface: whites, greys, pastels, strong, dark or warm tones."""
    base = tone(rng, kinds)
    return material(rng, base, base * rng.uniform(0.88, 0.97), "plain", (0.3, 1.5))


def laminate(rng: np.random.Generator) -> Material:
    """Melamine or laminate board: a plain colour or a printed wood."""
    if rng.random() < 0.5:
        base = tone(rng, (0, 1, 2, 4))
        return material(rng, base, base * 0.93, "noise", (1.0, 3.0))
    w = wood(rng)
    return dataclasses.replace(w, color2=as_rgb(np.asarray(w.color) * rng.uniform(0.8, 0.9)))


def fabric(rng: np.random.Generator) -> Material:
    """Upholstery: plain weaves, twill, herringbone, boucle, velvet, plaid, stripes, dots."""
    base = hsv_color(rng.random(), rng.uniform(0.05, 0.8), rng.uniform(0.2, 0.88))
    tex = str(
        rng.choice(
            [
                "weave",
                "twill",
                "herringbone",
                "carpet",
                "plain",
                "plaid",
                "stripes",
                "dots",
                "pinstripe",
            ],
            p=[0.25, 0.15, 0.12, 0.1, 0.12, 0.08, 0.07, 0.05, 0.06],
        )
    )
    if tex in ("plaid", "stripes", "dots", "pinstripe"):
        alt = hsv_color(rng.random(), rng.uniform(0.1, 0.7), rng.uniform(0.2, 0.9))
    else:
        alt = base * rng.uniform(0.55, 0.85)
    return material(rng, base, alt, tex, (1.5, 5.0))


def leather(rng: np.random.Generator) -> Material:
    """Leather or vinyl: browns, tan, cognac, black, white, oxblood, grey."""
    h = float(rng.choice([0.06, 0.07, 0.08, 0.0, 0.02, 0.6]))
    base = hsv_color(h, rng.uniform(0.0, 0.75), rng.uniform(0.08, 0.85))
    return material(rng, base, base * rng.uniform(0.6, 0.85), "leather", (2.0, 5.0))


def metal(rng: np.random.Generator) -> Material:
    """Chrome and steel, black or coloured powder coat, brass, copper, aluminium."""
    kind = int(rng.choice(6, p=[0.22, 0.28, 0.12, 0.1, 0.08, 0.2]))
    if kind == 0:  # steel / chrome / aluminium, brushed
        base = np.full(3, rng.uniform(0.55, 0.85)) * rng.uniform(0.97, 1.03, 3)
        return material(rng, base, base * rng.uniform(0.7, 0.85), "brushed", (2.0, 8.0))
    if kind == 1:  # black / graphite powder coat
        base = np.full(3, rng.uniform(0.05, 0.2))
    elif kind == 2:  # brass / gold
        base = hsv_color(rng.uniform(0.1, 0.14), rng.uniform(0.45, 0.7), rng.uniform(0.55, 0.8))
        return material(rng, base, base * 0.75, "brushed", (2.0, 6.0))
    elif kind == 3:  # copper / bronze
        base = hsv_color(rng.uniform(0.03, 0.07), rng.uniform(0.5, 0.75), rng.uniform(0.35, 0.7))
        return material(rng, base, base * 0.7, "brushed", (2.0, 6.0))
    elif kind == 4:  # white powder coat
        base = np.full(3, rng.uniform(0.8, 0.94))
    else:  # coloured powder coat
        base = hsv_color(rng.random(), rng.uniform(0.35, 0.8), rng.uniform(0.3, 0.8))
    return material(rng, base, base * 0.9, "noise", (2.0, 6.0))


def plastic(rng: np.random.Generator) -> Material:
    """Moulded plastic: white, black, grey, pastel or bright."""
    kind = int(rng.choice(5, p=[0.25, 0.25, 0.15, 0.15, 0.2]))
    base = (
        np.full(3, rng.uniform(0.82, 0.96)),
        np.full(3, rng.uniform(0.04, 0.14)),
        np.full(3, rng.uniform(0.35, 0.6)),
        hsv_color(rng.random(), rng.uniform(0.15, 0.35), rng.uniform(0.75, 0.95)),
        hsv_color(rng.random(), rng.uniform(0.5, 0.95), rng.uniform(0.45, 0.9)),
    )[kind]
    return material(rng, base, base * 0.92, "plain", (1.0, 3.0))


def stone(rng: np.random.Generator) -> Material:
    """Marble, terrazzo, concrete or granite."""
    tex = str(rng.choice(["marble", "terrazzo", "concrete", "noise"]))
    if tex == "marble":
        base = np.full(3, rng.uniform(0.82, 0.95)) * rng.uniform(0.97, 1.03, 3)
        if rng.random() < 0.25:
            base = np.full(3, rng.uniform(0.06, 0.15))
            alt = np.full(3, rng.uniform(0.6, 0.8))
        else:
            alt = base * rng.uniform(0.45, 0.7)
    else:
        base = tone(rng, (0, 1, 5))
        alt = base * rng.uniform(0.5, 0.8) if tex != "terrazzo" else tone(rng)
    return material(rng, base, alt, tex, (0.5, 2.0))


def wicker(rng: np.random.Generator) -> Material:
    """Rattan or cane weave."""
    base = hsv_color(rng.uniform(0.07, 0.11), rng.uniform(0.3, 0.6), rng.uniform(0.45, 0.8))
    return material(rng, base, base * 0.5, "wicker", (4.0, 8.0))


def porcelain(rng: np.random.Generator) -> Material:
    """Sanitary ceramic or enamel: white, or a rare colour."""
    if rng.random() < 0.15:
        base = hsv_color(rng.random(), rng.uniform(0.1, 0.4), rng.uniform(0.3, 0.9))
    else:
        base = np.full(3, rng.uniform(0.86, 0.97)) * rng.uniform(0.97, 1.03, 3)
    return material(rng, base, base * 0.94, "plain", (1.0, 3.0))


def screen(rng: np.random.Generator) -> Material:
    """A screen: off, or showing content."""
    dark = np.full(3, rng.uniform(0.02, 0.07))
    if rng.random() < 0.35:
        return material(rng, dark, dark * 1.6, "plain", (1.0, 1.0))
    bright = hsv_color(rng.random(), rng.uniform(0.0, 0.6), rng.uniform(0.6, 1.0))
    tex = "screen" if rng.random() < 0.7 else "art"
    return material(rng, dark * 3, bright, tex, (1.5, 3.0))


def textile(rng: np.random.Generator) -> Material:
    """Bedding, cushions, curtains, rugs: solids and patterns."""
    base = hsv_color(rng.random(), rng.uniform(0.0, 0.6), rng.uniform(0.45, 0.96))
    tex = str(
        rng.choice(
            [
                "weave",
                "checker",
                "stripes",
                "plaid",
                "dots",
                "floral",
                "chevron",
                "pinstripe",
                "plain",
            ]
        )
    )
    alt = (
        base * rng.uniform(0.6, 0.85)
        if tex in ("weave", "plain")
        else hsv_color(rng.random(), rng.uniform(0.1, 0.7), rng.uniform(0.25, 0.95))
    )
    return material(rng, base, alt, tex, (1.5, 6.0))


def cardboard(rng: np.random.Generator) -> Material:
    """Kraft cardboard (or a printed storage box)."""
    if rng.random() < 0.25:
        return paint(rng, (0, 2, 3))
    base = hsv_color(rng.uniform(0.07, 0.1), rng.uniform(0.35, 0.55), rng.uniform(0.5, 0.75))
    return material(rng, base, base * 0.8, "cardboard", (2.0, 4.0))


def foliage(rng: np.random.Generator) -> Material:
    """Leaves: greens, some yellowed or dark."""
    base = hsv_color(rng.uniform(0.2, 0.38), rng.uniform(0.4, 0.85), rng.uniform(0.2, 0.6))
    return material(rng, base, base * rng.uniform(0.35, 0.6), "foliage", (3.0, 8.0))


def art(rng: np.random.Generator) -> Material:
    """A picture or poster: two colours over a large composition."""
    a = hsv_color(rng.random(), rng.uniform(0.1, 0.9), rng.uniform(0.1, 0.95))
    b = hsv_color(rng.random(), rng.uniform(0.1, 0.9), rng.uniform(0.1, 0.95))
    tex = str(
        rng.choice(
            ["art", "floral", "chevron", "stripes", "dots", "marble"],
            p=[0.5, 0.1, 0.1, 0.1, 0.1, 0.1],
        )
    )
    return material(rng, a, b, tex, (0.8, 2.0))


def solid(rgb: tuple[float, float, float] | np.ndarray) -> Material:
    """An untextured colour."""
    c = as_rgb(np.clip(np.asarray(rgb, dtype=np.float64), 0, 1))
    return Material(c, c, T["plain"], 1.0)


def board(rng: np.random.Generator) -> Material:
    """Case furniture and frames: wood, laminate or paint."""
    r = rng.random()
    return wood(rng) if r < 0.55 else (laminate(rng) if r < 0.75 else paint(rng))


def upholstery(rng: np.random.Generator) -> Material:
    """Seats and cushions: fabric, leather or (rarely) wicker."""
    r = rng.random()
    return fabric(rng) if r < 0.7 else (leather(rng) if r < 0.93 else wicker(rng))


def frame(rng: np.random.Generator) -> Material:
    """Legs and frames: metal, wood, paint or plastic."""
    r = rng.random()
    return (
        metal(rng)
        if r < 0.45
        else (wood(rng) if r < 0.8 else (paint(rng) if r < 0.92 else plastic(rng)))
    )


def top(rng: np.random.Generator) -> Material:
    """Table and counter tops: wood, stone, laminate or paint."""
    r = rng.random()
    return (
        wood(rng)
        if r < 0.5
        else (stone(rng) if r < 0.68 else (laminate(rng) if r < 0.88 else paint(rng)))
    )


# --------------------------------------------------------------------------------------------
# Re-dressing a classic shape for the broad bank.


def redress(shape: ShapeMesh, rng: np.random.Generator) -> ShapeMesh:
    """The classic ``shape`` with every material redrawn from the broad palettes, by what the
    classic material was (its texture): wood -> board, fabric -> upholstery, textile ->
    textile, noise -> metal, screen -> screen, plain -> paint, plastic or porcelain, and an
    untextured colour kept as it is. Slots that shared a material share the new one."""
    new: dict[int, Material] = {}
    out = []
    for m in shape.materials:
        key = id(m)
        if key not in new:
            new[key] = _redraw(m, shape.label, rng)
        out.append(new[key])
    return dataclasses.replace(shape, materials=tuple(out))


def _redraw(m: Material, label: str, rng: np.random.Generator) -> Material:
    if m.color == m.color2:
        return solid(m.color)
    if m.texture == cm.TEX_WOOD:
        return board(rng)
    if m.texture == cm.TEX_FABRIC:
        return upholstery(rng)
    if m.texture in (cm.TEX_CHECKER, cm.TEX_STRIPES):
        return textile(rng)
    if m.texture == cm.TEX_NOISE:
        return metal(rng) if rng.random() < 0.8 else plastic(rng)
    if m.texture == cm.TEX_SCREEN:
        return screen(rng)
    if label == "bathtub":
        return porcelain(rng)
    return plastic(rng) if label in ("monitor", "trashbin") else paint(rng)
