"""The broad style's texture bank: 32 tileable greyscale texture families (wood grains,
floors, tiles, fabrics, patterns, metal, stone, leather, ...), drawn afresh for every scene.

A material's albedo is ``lerp(color, color2, tex(u, v))`` as in the classic renderer
(``synth.materials``); ``(u, v)`` are in tiles, so every texture tiles seamlessly unless its
pattern has seams by design (planks, tiles, bricks).
"""

from __future__ import annotations

import numpy as np

from synth import materials as cm

TEXTURE_FAMILIES: tuple[str, ...] = (
    "plain",
    "noise",
    "wood_straight",
    "wood_flat",
    "wood_knots",
    "planks",
    "parquet",
    "tiles",
    "mosaic",
    "subway",
    "weave",
    "twill",
    "herringbone",
    "plaid",
    "stripes",
    "pinstripe",
    "checker",
    "dots",
    "floral",
    "chevron",
    "brushed",
    "marble",
    "terrazzo",
    "leather",
    "carpet",
    "concrete",
    "wicker",
    "screen",
    "cardboard",
    "foliage",
    "art",
    "blinds",
)
"""The bank's textures, in the order of its first axis."""
T = {name: i for i, name in enumerate(TEXTURE_FAMILIES)}
"""Texture family name -> index into the bank."""
TEXTURE_SIZE = cm.TEXTURE_SIZE


def _grid(s: int) -> tuple[np.ndarray, np.ndarray]:
    return np.meshgrid(np.arange(s) / s, np.arange(s) / s)  # (s, s) each, u along columns


def _periodic_distance(a: np.ndarray, b: float) -> np.ndarray:
    d = np.abs(a - b)
    return np.minimum(d, 1.0 - d)


def _cells(rng: np.random.Generator, s: int, n: int) -> tuple[np.ndarray, np.ndarray]:
    """Tileable Worley noise: the nearest and second-nearest distances (2, s, s) to ``n``
    random sites, in tiles, and the index (s, s) of the nearest site."""
    t = np.arange(s, dtype=np.float32) / s
    sites = rng.random((n, 2)).astype(np.float32)
    du = np.abs(t[None, :] - sites[:, :1])  # (n, s) along u
    dv = np.abs(t[None, :] - sites[:, 1:])  # (n, s) along v
    du, dv = np.minimum(du, 1 - du), np.minimum(dv, 1 - dv)  # periodic
    d = np.sqrt(dv[:, :, None] ** 2 + du[:, None, :] ** 2)  # (n, s, s) indexed [site, v, u]
    near = np.argmin(d, axis=0)  # (s, s)
    d1 = np.take_along_axis(d, near[None], axis=0)[0]
    np.put_along_axis(d, near[None], np.inf, axis=0)  # drop the nearest, then the next one
    return np.stack([d1, d.min(axis=0)]).astype(np.float64), near


def _norm(x: np.ndarray) -> np.ndarray:
    x = x - x.min()
    return x / max(float(x.max()), 1e-9)


def make_broad_bank(rng: np.random.Generator, size: int = TEXTURE_SIZE) -> np.ndarray:
    """Build one scene's textures: (len(TEXTURE_FAMILIES), size, size) float32 in [0, 1],
    indexed ``[texture, v, u]``, every one tileable. The rng varies each family's frequencies
    and details from scene to scene."""
    if size < 16 or size & (size - 1):
        raise ValueError(f"texture size must be a power of two >= 16 texels, got {size}")
    s = size
    uu, vv = _grid(s)
    bank = np.zeros((len(TEXTURE_FAMILIES), s, s))
    fr = cm._fractal

    def put(name: str, tex: np.ndarray) -> None:
        bank[T[name]] = tex

    mottle = fr(rng, s, (4, 8, 16))
    fine = fr(rng, s, (16, 32, 64))
    warp = fr(rng, s, (4, 8))
    put("plain", 0.6 * mottle + 0.4 * fr(rng, s, (2, 4)))
    put("noise", fine)
    g = float(rng.integers(5, 10))
    grain = 0.5 + 0.5 * np.sin(2 * np.pi * (g * vv + 0.35 * warp))
    put("wood_straight", 0.55 * grain**3 + 0.45 * fr(rng, s, (8, 64)))
    # flat-sawn: nested arcs (cathedrals) around a wandering centre line
    centre = 0.5 + 0.15 * np.sin(2 * np.pi * uu + rng.uniform(0, 6.3))
    arcs = np.sqrt(np.abs(vv - centre) * 4 + 0.3 * (1 - np.cos(2 * np.pi * uu)))
    put(
        "wood_flat",
        _norm(0.5 + 0.5 * np.sin(2 * np.pi * (3 * arcs + 0.6 * warp))) ** 2 * 0.8 + 0.2 * fine,
    )
    knots = np.zeros((s, s))
    for _ in range(int(rng.integers(2, 4))):
        ku, kv = rng.random(2)
        r = np.hypot(_periodic_distance(uu, ku) * 2.5, _periodic_distance(vv, kv) * 8)
        knots += np.exp(-(r**2) * 30)
    bend = 0.08 * np.sin(2 * np.pi * 2 * uu) + 0.6 * knots
    put(
        "wood_knots",
        0.7 * (0.5 + 0.5 * np.sin(2 * np.pi * (g * (vv + bend) + warp))) ** 2
        + 0.3 * np.clip(knots * 1.5, 0, 1),
    )

    rows = int(rng.choice([3, 4, 6, 8]))
    plank = np.minimum((vv * rows).astype(np.int64), rows - 1)
    shift = rng.random(rows)[plank]
    along = (uu + shift) % 1.0
    fv = vv * rows - plank
    seam = (np.minimum(fv, 1 - fv) < 0.015 * rows / 4) | (np.minimum(along, 1 - along) < 0.005)
    body = (
        0.3 * rng.random(rows)[plank]
        + 0.4 * (0.5 + 0.5 * np.sin(2 * np.pi * (6 * rows * vv + 2.0 * warp))) ** 2
    )
    put("planks", np.where(seam, 1.0, body))
    # herringbone parquet: blocks whose grain runs along u or v in alternating diagonals
    n = 8
    a, b = uu * n, vv * n
    diag = np.floor(a + b).astype(np.int64)
    horiz = diag % 2 == 0
    local = np.where(horiz, a % 1.0, b % 1.0)
    edge = np.minimum(local, 1 - local) < 0.04
    block_grain = 0.5 + 0.5 * np.sin(2 * np.pi * np.where(horiz, 4 * b, 4 * a) + 3 * warp)
    put("parquet", np.where(edge, 1.0, 0.25 * horiz + 0.45 * block_grain**2))

    for name, count, width in (("tiles", 4, 0.03), ("mosaic", 8, 0.06)):
        ti = np.minimum((uu * count).astype(np.int64), count - 1)
        tj = np.minimum((vv * count).astype(np.int64), count - 1)
        fu, fv_ = uu * count - ti, vv * count - tj
        grout = (np.minimum(fu, 1 - fu) < width) | (np.minimum(fv_, 1 - fv_) < width)
        put(name, np.where(grout, 1.0, 0.3 * rng.random((count, count))[tj, ti] + 0.1 * fine))
    brick_rows = 8
    br = np.minimum((vv * brick_rows).astype(np.int64), brick_rows - 1)
    bu = (uu * 4 + 0.5 * (br % 2)) % 1.0
    bv = vv * brick_rows - br
    mortar = (np.minimum(bv, 1 - bv) < 0.06) | (np.minimum(bu, 1 - bu) < 0.015)
    put(
        "subway",
        np.where(
            mortar,
            1.0,
            0.25
            * rng.random(brick_rows * 5)[
                (br * 5 + np.floor(uu * 4 + 0.5 * (br % 2)).astype(np.int64)) % (brick_rows * 5)
            ]
            + 0.15 * fine,
        ),
    )

    w = int(rng.choice([24, 32, 48]))
    put(
        "weave",
        0.5 + 0.3 * np.sin(2 * np.pi * w * uu) * np.sin(2 * np.pi * w * vv) + 0.2 * (fine - 0.5),
    )
    put(
        "twill",
        0.5
        + 0.35 * np.sin(2 * np.pi * w * (uu + vv)) * (0.7 + 0.3 * np.sin(2 * np.pi * w * uu))
        + 0.15 * (fine - 0.5),
    )
    put(
        "herringbone",
        0.5
        + 0.4
        * np.sin(
            2 * np.pi * (w * vv + np.where((np.floor(uu * 8) % 2) == 0, 1, -1) * w * 0.25 * uu)
        )
        * 0.9
        + 0.1 * fine,
    )
    k1, k2 = int(rng.choice([2, 3, 4])), int(rng.choice([6, 8, 12]))
    band = (np.sin(2 * np.pi * k1 * uu) > 0.3).astype(float) + (np.sin(2 * np.pi * k1 * vv) > 0.3)
    thin = (np.abs(np.sin(2 * np.pi * k2 * uu)) > 0.97) | (
        np.abs(np.sin(2 * np.pi * k2 * vv)) > 0.97
    )
    put("plaid", np.clip(0.35 * band + 0.5 * thin, 0, 1) * 0.9 + 0.1 * fine)
    k = int(rng.choice([3, 4, 5, 6]))
    duty = rng.uniform(0.3, 0.7)
    put("stripes", 0.88 * (((uu * k) % 1.0) < duty) + 0.12 * mottle)
    put("pinstripe", 0.85 * (((uu * 16) % 1.0) < 0.12) + 0.15 * fine)
    c = int(rng.choice([2, 4, 8]))
    put("checker", ((np.floor(uu * c) + np.floor(vv * c)) % 2) * 0.9 + 0.1 * fine)
    dk = int(rng.choice([4, 6, 8]))
    du, dv = (uu * dk) % 1.0 - 0.5, (vv * dk + 0.5 * (np.floor(uu * dk) % 2)) % 1.0 - 0.5
    put("dots", np.clip((rng.uniform(0.18, 0.32) - np.hypot(du, dv)) * 40, 0, 1) * 0.9 + 0.1 * fine)
    blobs = fr(rng, s, (4, 8))
    petals = (np.sin(2 * np.pi * 8 * blobs) > 0.2) & (blobs > 0.35)
    put("floral", np.clip(0.8 * petals + 0.3 * fr(rng, s, (8, 16)) * petals, 0, 1))
    put("chevron", 0.88 * (((vv * 6 + np.abs(((uu * 6) % 1.0) - 0.5)) % 1.0) < 0.5) + 0.12 * fine)
    streak = cm._periodic_noise(rng, s, 64)  # (v, u): rows vary along v only after the mean
    streak = np.repeat(streak.mean(axis=1, keepdims=True), s, axis=1)
    put("brushed", _norm(0.7 * streak + 0.3 * fine))
    put(
        "marble",
        _norm(np.abs(np.sin(2 * np.pi * (2 * uu + 1.5 * vv + 2.5 * fr(rng, s, (2, 4, 8)))))) ** 0.25
        * 0.8
        + 0.2 * fine,
    )
    (d1, d2), near = _cells(rng, s, 90)
    chip_value = rng.random(90)[near]
    put("terrazzo", np.where(d1 < 0.035, 0.35 + 0.65 * chip_value, 0.1 * fine))
    (l1, l2), _ = _cells(rng, s, 48)
    put("leather", np.clip(1.0 - (l2 - l1) * 25, 0, 1) * 0.6 + 0.4 * fine)
    put(
        "carpet",
        _norm(
            fr(rng, s, (32, 64)) + 0.3 * np.sin(2 * np.pi * 64 * uu) * np.sin(2 * np.pi * 64 * vv)
        ),
    )
    put(
        "concrete",
        _norm(0.6 * fr(rng, s, (2, 4, 8)) + 0.4 * fine + 0.4 * (fr(rng, s, (16, 32)) > 0.85)),
    )
    # basket weave: 8 x 8 cells whose strands run along u and v in turn, 3 strands a cell
    cell = (np.floor(uu * 8) + np.floor(vv * 8)) % 2
    strand = np.where(cell == 0, (vv * 8) % 1.0, (uu * 8) % 1.0)
    put("wicker", 0.15 + 0.7 * (0.5 - 0.5 * np.cos(2 * np.pi * 3 * strand)) + 0.15 * fine)
    blocks = np.floor(cm._periodic_noise(rng, s, 8) * 5) / 4.0
    put("screen", 0.8 * blocks + 0.2 * cm._periodic_noise(rng, s, 64))
    put("cardboard", 0.15 * (np.sin(2 * np.pi * 40 * uu) > 0.6) + 0.55 * mottle + 0.3 * fine)
    put("foliage", _norm(fr(rng, s, (8, 16, 32)) + 0.6 * (np.clip(1 - (l2 - l1) * 12, 0, 1))))
    put(
        "art",
        _norm(
            fr(rng, s, (1, 2, 4))
            + 0.5 * (fr(rng, s, (2, 4)) > 0.6)
            + 0.3 * np.sin(2 * np.pi * rng.integers(1, 4) * uu)
        ),
    )
    slats = int(rng.choice([10, 14, 20]))
    put("blinds", 0.85 * (((vv * slats) % 1.0) < 0.12) + 0.15 * mottle)
    return np.clip(bank, 0.0, 1.0).astype(np.float32)
