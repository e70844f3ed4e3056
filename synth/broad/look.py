"""Lighting of a broad scene: how many lights, where, their colour temperature and strength,
the ambient term, and the shading of the surfaces a view's rays hit.

Lights are point lights of three groups that each share a colour temperature, as real rooms
do: the ceiling lamps (2700-5000 K), the clutter's floor, table and pendant lamps
(2400-3200 K) and daylight just inside the windows (5000-7500 K, off at night). Some lamps are
off. Irradiance from a light is ``I * max(n . l, 0) / (1 + d^2 / f^2)`` as in the classic
renderer, plus a hemispherical ambient term; one key light casts hard shadows. Radiance is
linear RGB: the sensor (``synth.broad.sensor``) turns it into pixels. A quarter of the scenes
have no key light (diffuse light, no hard shadows).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from synth.broad.parts import u
from synth.broad.room import BroadRoom
from synth.render import SceneGeometry, SurfaceHits, albedo, shadow_mask

LIGHT_GROUPS = ("ceiling", "lamp", "window")
TEMPERATURE_RANGES = {
    "ceiling": (2700.0, 5000.0),
    "lamp": (2400.0, 3200.0),
    "window": (5000.0, 7500.0),
}
"""Colour temperature of each group, kelvin."""
MAX_LIGHTS = 4
"""Most lights lit in one scene (the strongest are kept)."""


def kelvin_rgb(kelvin: float) -> np.ndarray:
    """(3,) float64 RGB of a black body at ``kelvin`` (1000-40000 K), the largest channel 1
    (the usual fit to the Planckian locus)."""
    t = float(np.clip(kelvin, 1000.0, 40000.0)) / 100.0
    if t <= 66:
        r, g = 255.0, 99.4708025861 * np.log(t) - 161.1195681661
    else:
        r = 329.698727446 * (t - 60) ** -0.1332047592
        g = 288.1221695283 * (t - 60) ** -0.0755148492
    if t >= 66:
        b = 255.0
    elif t <= 19:
        b = 0.0
    else:
        b = 138.5177312231 * np.log(t - 10) - 305.0447927307
    rgb = np.clip(np.array([r, g, b]), 0.0, 255.0)
    return rgb / rgb.max()


@dataclass(frozen=True)
class BroadLighting:
    """The lights of a broad scene.

    positions: (L, 3) float64 world frame, metres; group: (L,) int index into LIGHT_GROUPS;
    intensity: (L,) float64; colors: (G, 3) float64 RGB of each group (largest channel 1);
    kelvin: (G,) float64; falloff: metres at which irradiance halves; ambient: (3,) RGB;
    key: index of the light that casts shadows (-1 = none: diffuse light).
    """

    positions: np.ndarray
    group: np.ndarray
    intensity: np.ndarray
    colors: np.ndarray
    kelvin: np.ndarray
    falloff: float
    ambient: np.ndarray
    key: int

    @property
    def mean_color(self) -> np.ndarray:
        """(3,) RGB of all the light together (intensity-weighted), for white balance."""
        w = np.bincount(self.group, weights=self.intensity, minlength=len(LIGHT_GROUPS))
        c = (w[:, None] * self.colors).sum(axis=0) + self.ambient
        return c / c.max()


def sample_broad_lighting(
    rng: np.random.Generator, broad: BroadRoom, bulbs: np.ndarray
) -> BroadLighting:
    """Draw the lights of ``broad``: its ceiling lamps, the clutter's ``bulbs`` (B, 3) world
    metres, and daylight at its windows; at least one is lit."""
    kelvin = np.array([u(rng, *TEMPERATURE_RANGES[g]) for g in LIGHT_GROUPS])
    night = rng.random() < 0.3
    H = broad.room.size[2]
    pos, group, inten = [], [], []
    for p in broad.room.lights:
        if rng.random() < 0.85:
            pos.append(p)
            group.append(0)
            inten.append(u(rng, 0.6, 1.2))
    for p in bulbs:
        if rng.random() < 0.7:
            pos.append(p)
            group.append(1)
            inten.append(u(rng, 0.25, 0.6))
    for win in broad.windows if not night else ():
        p0, d, n, _ = broad.wall_frame(win.wall)
        c = p0 + d * win.along + n * u(rng, 0.8, 1.2)  # in front of what stands at the wall
        pos.append(np.array([c[0], c[1], min(H - 0.1, win.bottom + win.height)]))
        group.append(2)
        inten.append(u(rng, 0.5, 1.4) * win.width)
    if not pos:  # everything drawn off: light the first ceiling lamp
        pos, group, inten = [broad.room.lights[0]], [0], [u(rng, 0.8, 1.2)]
    inten_a = np.asarray(inten, dtype=np.float64)
    keep = np.argsort(-inten_a)[:MAX_LIGHTS]
    positions = np.asarray(pos, dtype=np.float64)[keep]
    group_a = np.asarray(group, dtype=np.int64)[keep]
    inten_a = inten_a[keep] / np.sqrt(len(keep))
    colors = np.stack([kelvin_rgb(k) for k in kelvin])
    ambient_level = u(rng, 0.05, 0.3)
    ambient = (
        ambient_level
        * (0.5 * colors[group_a].mean(axis=0) + 0.5 * np.ones(3))
        * rng.uniform(0.95, 1.05, 3)
    )
    ranked = [np.flatnonzero(group_a == g) for g in (0, 2, 1)]  # ceiling, window, lamp
    key = int(next(r[0] for r in ranked if len(r))) if rng.random() < 0.75 else -1
    return BroadLighting(
        positions, group_a, inten_a, colors, kelvin, u(rng, 2.0, 3.5), ambient, key
    )


def coarse_shadow(
    geom: SceneGeometry, hits: SurfaceHits, light: np.ndarray, size: tuple[int, int]
) -> np.ndarray:
    """How much of each pixel of a (width, height) view lies in the shadow of the point
    ``light`` (3,), world metres: one shadow ray per 2 x 2 pixel block (from its top-left
    pixel's hit), spread over the block and smoothed by a 2 x 2 box -- a quarter of the rays,
    and shadow edges a few pixels soft. Returns (H * W,) float32 in [0, 1]."""
    width, height = size
    rows, cols = np.arange(0, height, 2), np.arange(0, width, 2)
    select = (rows[:, None] * width + cols[None, :]).ravel()
    blocked = shadow_mask(geom, hits, light, select).reshape(len(rows), len(cols))
    full = np.repeat(np.repeat(blocked.astype(np.float32), 2, axis=0), 2, axis=1)
    full = np.pad(full[:height, :width], ((0, 1), (0, 1)), mode="edge")
    soft = full[:-1, :-1] + full[1:, :-1] + full[:-1, 1:] + full[1:, 1:]
    return (soft * np.float32(0.25)).ravel()


def shade(
    geom: SceneGeometry,
    hits: SurfaceHits,
    textures: np.ndarray,
    lighting: BroadLighting,
    size: tuple[int, int],
    shadows: bool = True,
) -> np.ndarray:
    """Linear RGB radiance (3, P) float32 leaving the hit surfaces of a (width, height) view
    towards the camera (albedo times irradiance), 0 where nothing is hit; the key light's
    shadows (``coarse_shadow``) when ``shadows``."""
    px, py, pz = hits.point
    nx, ny, nz = hits.normal
    light = (
        lighting.ambient.astype(np.float32)[:, None]
        * (np.float32(0.75) + np.float32(0.25) * nz)[None]
    )  # (3, P)
    inv_f2 = np.float32(1.0 / lighting.falloff**2)
    for g in range(len(LIGHT_GROUPS)):
        members = np.flatnonzero(lighting.group == g)
        if not len(members):
            continue
        irr = np.zeros_like(px)
        for k in members:  # in place: this loop is most of the shading's time
            lp = lighting.positions[k].astype(np.float32)
            lx, ly, lz = lp[0] - px, lp[1] - py, lp[2] - pz
            dist2 = lx * lx
            dist2 += ly * ly
            dist2 += lz * lz
            lit = nx * lx
            lit += ny * ly
            lit += nz * lz
            np.maximum(lit, np.float32(0.0), out=lit)  # |l| cos(angle), facing side only
            den = dist2 * inv_f2
            den += np.float32(1.0)
            den *= np.sqrt(dist2)
            lit /= den  # cos(angle) / (1 + d^2 / f^2)
            if shadows and k == lighting.key:
                lit *= np.float32(1.0) - coarse_shadow(geom, hits, lp, size)
            lit *= np.float32(lighting.intensity[k])
            irr += lit
        light += lighting.colors[g].astype(np.float32)[:, None] * irr[None]
    color = albedo(hits.rows, textures, px, py, pz)  # (3, P)
    color *= light * hits.hit[None]
    return color
