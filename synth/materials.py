"""Surface appearance of synthetic scenes: materials, colour palettes and procedural textures.

A material's albedo at a surface point is ``lerp(color, color2, tex(u, v))`` where ``tex`` is a
tileable greyscale texture of the bank built by :func:`make_texture_bank` and ``(u, v)`` are two
coordinates of the point in its object's own frame (metres) times ``scale`` (tiles per metre),
shifted by ``offset``. Colours are RGB in [0, 1] (display space).
"""

from __future__ import annotations

import colorsys
from dataclasses import dataclass

import numpy as np

# Indices into the texture bank (first axis of make_texture_bank's output).
TEX_PLAIN = 0  # low-contrast mottling (paint, plastic)
TEX_NOISE = 1  # fine fractal noise (stone, carpet, worn surfaces)
TEX_WOOD = 2  # grain stripes running along u, warped by noise
TEX_TILES = 3  # 4 x 4 tiles with grout lines (grout = 1)
TEX_PLANKS = 4  # floor planks along u with seams (seam = 1)
TEX_FABRIC = 5  # woven cross-hatch
TEX_STRIPES = 6  # wallpaper stripes along v
TEX_CHECKER = 7  # 4 x 4 checkerboard
TEX_SCREEN = 8  # blocky "desktop" content for monitor screens
NUM_TEXTURES = 9

TEXTURE_SIZE = 128
"""Side of each texture tile in texels."""


@dataclass(frozen=True)
class Material:
    """Albedo of one kind of surface.

    color, color2: RGB in [0, 1]; the albedo is ``color + (color2 - color) * tex``.
    texture: index into the bank (``TEX_*``); scale: texture tiles per metre;
    offset: (2,) shift of the texture coordinates in tiles, so that copies differ.
    """

    color: tuple[float, float, float]
    color2: tuple[float, float, float]
    texture: int = TEX_PLAIN
    scale: float = 1.0
    offset: tuple[float, float] = (0.0, 0.0)


def _periodic_noise(rng: np.random.Generator, size: int, cells: int) -> np.ndarray:
    """Tileable value noise: (size, size) float64 in [0, 1], ``cells`` lattice cells per side."""
    grid = rng.random((cells, cells))
    x = np.arange(size) * (cells / size)
    i0 = np.floor(x).astype(np.int64)
    f = x - i0
    f = f * f * (3.0 - 2.0 * f)  # smoothstep
    i1 = (i0 + 1) % cells
    rows0 = grid[i0] * (1 - f)[:, None] + grid[i1] * f[:, None]  # (size, cells), rows = v
    return rows0[:, i0] * (1 - f)[None, :] + rows0[:, i1] * f[None, :]


def _fractal(rng: np.random.Generator, size: int, cells: tuple[int, ...]) -> np.ndarray:
    """Sum of octaves of periodic noise, normalised to [0, 1]: (size, size) float64."""
    out = np.zeros((size, size))
    amp = 1.0
    for c in cells:
        out += amp * _periodic_noise(rng, size, c)
        amp *= 0.5
    out -= out.min()
    return out / max(out.max(), 1e-9)


def make_texture_bank(rng: np.random.Generator, size: int = TEXTURE_SIZE) -> np.ndarray:
    """Build the tileable procedural textures of one scene.

    Returns (NUM_TEXTURES, size, size) float32 in [0, 1], indexed ``[texture, v, u]``.
    """
    if size < 16 or size & (size - 1):
        raise ValueError(f"texture size must be a power of two >= 16 texels, got {size}")
    s = size
    uu, vv = np.meshgrid(np.arange(s) / s, np.arange(s) / s)  # (s, s), in tiles
    bank = np.zeros((NUM_TEXTURES, s, s))
    bank[TEX_PLAIN] = _fractal(rng, s, (4, 8, 16))
    bank[TEX_NOISE] = _fractal(rng, s, (16, 32, 64))
    warp = _fractal(rng, s, (4, 8))
    grain = 0.5 + 0.5 * np.sin(2 * np.pi * (6 * vv + 1.2 * warp))
    bank[TEX_WOOD] = 0.75 * grain**3 + 0.25 * _fractal(rng, s, (32, 64))

    tiles = 4
    tile_rand = rng.random((tiles, tiles))
    ti = np.minimum((uu * tiles).astype(np.int64), tiles - 1)
    tj = np.minimum((vv * tiles).astype(np.int64), tiles - 1)
    fu, fv = uu * tiles - ti, vv * tiles - tj
    grout = (np.minimum(fu, 1 - fu) < 0.03) | (np.minimum(fv, 1 - fv) < 0.03)
    body = 0.25 * tile_rand[tj, ti] + 0.1 * bank[TEX_NOISE]
    bank[TEX_TILES] = np.where(grout, 1.0, body)

    rows = 4
    plank = np.minimum((vv * rows).astype(np.int64), rows - 1)
    shift = rng.random(rows)[plank]  # staggered end seams
    along = (uu + shift) % 1.0
    fv = vv * rows - plank
    seam = (np.minimum(fv, 1 - fv) < 0.02) | (np.minimum(along, 1 - along) < 0.006)
    plank_grain = 0.5 + 0.5 * np.sin(2 * np.pi * (24 * vv + 2.0 * warp))
    body = 0.35 * rng.random(rows)[plank] + 0.35 * plank_grain**2
    bank[TEX_PLANKS] = np.where(seam, 1.0, body)

    weave = np.sin(2 * np.pi * 32 * uu) * np.sin(2 * np.pi * 32 * vv)
    bank[TEX_FABRIC] = 0.5 + 0.3 * weave + 0.2 * (bank[TEX_NOISE] - 0.5)
    stripes = 0.5 + 0.5 * np.sin(2 * np.pi * 6 * uu)
    bank[TEX_STRIPES] = 0.85 * (stripes > 0.5) + 0.15 * bank[TEX_PLAIN]
    bank[TEX_CHECKER] = ((np.floor(uu * 4) + np.floor(vv * 4)) % 2) * 0.9 + 0.1 * bank[TEX_NOISE]
    blocks = _periodic_noise(rng, s, 8)
    blocks = np.floor(blocks * 5) / 4.0
    bank[TEX_SCREEN] = 0.8 * blocks + 0.2 * _periodic_noise(rng, s, 64)
    return np.clip(bank, 0.0, 1.0).astype(np.float32)


# --------------------------------------------------------------------------------------------
# Palettes: each returns one Material drawn from a family of plausible real-world surfaces.

_WOODS = (
    (0.62, 0.46, 0.30),  # oak
    (0.36, 0.22, 0.13),  # walnut
    (0.52, 0.28, 0.17),  # cherry
    (0.78, 0.62, 0.42),  # pine / birch
    (0.25, 0.16, 0.10),  # wenge
    (0.85, 0.80, 0.72),  # white-washed
)


def _jitter(rng: np.random.Generator, rgb: tuple[float, ...], amount: float) -> np.ndarray:
    return np.clip(np.asarray(rgb) * rng.uniform(1 - amount, 1 + amount, 3), 0.0, 1.0)


def texture_offset(rng: np.random.Generator) -> tuple[float, float]:
    """A random shift of texture coordinates, in tiles: (u, v) in [0, 1)."""
    u, v = rng.random(2)
    return float(u), float(v)


def as_rgb(c: np.ndarray) -> tuple[float, float, float]:
    """(3,) array -> RGB tuple of floats."""
    return float(c[0]), float(c[1]), float(c[2])


def hsv_color(h: float, s: float, v: float) -> np.ndarray:
    """(3,) float64 RGB in [0, 1] of hue ``h`` (turns, wrapped), saturation and value in [0, 1]."""
    return np.array(colorsys.hsv_to_rgb(h % 1.0, s, v))


def wood(rng: np.random.Generator) -> Material:
    """Wood with grain: one of several species, jittered."""
    base = _jitter(rng, _WOODS[rng.integers(len(_WOODS))], 0.12)
    dark = base * rng.uniform(0.55, 0.75)
    return Material(
        as_rgb(base), as_rgb(dark), TEX_WOOD, float(rng.uniform(1.0, 2.5)), texture_offset(rng)
    )


def metal(rng: np.random.Generator) -> Material:
    """Painted or brushed metal: greys, black, occasionally a colour."""
    kind = rng.random()
    if kind < 0.4:
        base = np.full(3, rng.uniform(0.08, 0.18))
    elif kind < 0.85:
        base = np.full(3, rng.uniform(0.5, 0.8)) * rng.uniform(0.95, 1.05, 3)
    else:
        base = hsv_color(rng.random(), rng.uniform(0.3, 0.7), rng.uniform(0.4, 0.8))
    base = np.clip(base, 0, 1)
    return Material(
        as_rgb(base), as_rgb(base * 0.85), TEX_NOISE, float(rng.uniform(2, 6)), texture_offset(rng)
    )


def fabric(rng: np.random.Generator) -> Material:
    """Upholstery: muted or saturated hues with a woven texture."""
    base = hsv_color(rng.random(), rng.uniform(0.1, 0.75), rng.uniform(0.25, 0.85))
    return Material(
        as_rgb(base),
        as_rgb(base * rng.uniform(0.6, 0.8)),
        TEX_FABRIC,
        float(rng.uniform(2, 5)),
        texture_offset(rng),
    )


def plastic(rng: np.random.Generator) -> Material:
    """Moulded plastic: white, black, grey or a bright hue."""
    kind = rng.random()
    if kind < 0.3:
        base = np.full(3, rng.uniform(0.8, 0.95))
    elif kind < 0.55:
        base = np.full(3, rng.uniform(0.05, 0.15))
    elif kind < 0.7:
        base = np.full(3, rng.uniform(0.35, 0.6))
    else:
        base = hsv_color(rng.random(), rng.uniform(0.5, 0.9), rng.uniform(0.5, 0.9))
    return Material(
        as_rgb(base), as_rgb(base * 0.9), TEX_PLAIN, float(rng.uniform(1, 3)), texture_offset(rng)
    )


def paint(rng: np.random.Generator, light: bool = True) -> Material:
    """Painted surface (walls, cabinet fronts): mostly light, desaturated colours."""
    v = rng.uniform(0.7, 0.95) if light else rng.uniform(0.3, 0.7)
    base = hsv_color(rng.random(), rng.uniform(0.0, 0.3), v)
    return Material(
        as_rgb(base),
        as_rgb(base * rng.uniform(0.85, 0.95)),
        TEX_PLAIN,
        float(rng.uniform(0.5, 2)),
        texture_offset(rng),
    )


def porcelain(rng: np.random.Generator) -> Material:
    """Bathroom ceramic: near white, faintly tinted."""
    base = np.clip(np.full(3, rng.uniform(0.85, 0.97)) * rng.uniform(0.97, 1.03, 3), 0, 1)
    return Material(
        as_rgb(base), as_rgb(base * 0.93), TEX_PLAIN, float(rng.uniform(1, 3)), texture_offset(rng)
    )


def screen(rng: np.random.Generator) -> Material:
    """A monitor's screen: off (near black) or showing blocky content."""
    dark = np.full(3, rng.uniform(0.02, 0.06))
    if rng.random() < 0.4:
        return Material(as_rgb(dark), as_rgb(dark * 1.5), TEX_PLAIN, 1.0, texture_offset(rng))
    bright = hsv_color(rng.random(), rng.uniform(0.0, 0.5), rng.uniform(0.7, 1.0))
    return Material(
        as_rgb(dark * 3),
        as_rgb(bright),
        TEX_SCREEN,
        float(rng.uniform(1.5, 3)),
        texture_offset(rng),
    )


def textile(rng: np.random.Generator) -> Material:
    """Bedding and cushions: light or patterned cloth."""
    base = hsv_color(rng.random(), rng.uniform(0.0, 0.5), rng.uniform(0.6, 0.95))
    tex = (TEX_FABRIC, TEX_CHECKER, TEX_STRIPES)[rng.integers(3)]
    alt = (
        base * rng.uniform(0.6, 0.85)
        if tex == TEX_FABRIC
        else hsv_color(rng.random(), rng.uniform(0.2, 0.6), rng.uniform(0.4, 0.9))
    )
    return Material(as_rgb(base), as_rgb(alt), tex, float(rng.uniform(2, 6)), texture_offset(rng))


def solid(rgb: tuple[float, float, float]) -> Material:
    """An untextured colour."""
    return Material(rgb, rgb, TEX_PLAIN, 1.0)
