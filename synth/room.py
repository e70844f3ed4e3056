"""The room shell of a synthetic scene: floor, four walls, ceiling, and flat wall fittings.

The room spans ``[0, Lx] x [0, Ly] x [0, H]`` in the world frame (z up, metres), axis-aligned
like an aligned ScanNet scan. The shell is six single-sided quads facing inward; fittings (a
door, a window, a picture, baseboards, ceiling lamps) are thin boxes that stand at most
``FITTING_DEPTH`` off the walls, so furniture kept ``WALL_GAP`` from the walls never touches them.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from synth import materials as mt
from synth.materials import Material
from synth.shapes import MeshBuilder

ROOM_WIDTH_RANGE = (3.5, 8.0)
"""Extent along x, metres."""
ROOM_DEPTH_RANGE = (3.0, 7.0)
"""Extent along y, metres."""
ROOM_HEIGHT_RANGE = (2.4, 3.0)
"""Floor to ceiling, metres."""
FITTING_DEPTH = 0.02
"""How far fittings stand off a wall, metres."""
WALL_GAP = 0.03
"""Least distance of furniture from a wall plane, metres."""


@dataclass(frozen=True, eq=False)
class Room:
    """An axis-aligned room and its surfaces.

    size: (Lx, Ly, H) metres; the room spans [0, Lx] x [0, Ly] x [0, H].
    vertices: (V, 3) float64 world frame; faces: (F, 3) int64; face_material: (F,) int32
    into ``materials``; the first 12 faces are the shell (floor, ceiling, walls).
    lights: (L, 3) float64 positions of the ceiling lamps, world frame, metres.
    door: (4,) float64 keep-out rectangle in front of the door, ``[x0, y0, x1, y1]`` metres.
    kind: the room type that drives which classes furnish it.
    outline: (N, 2) float64 floor polygon, counter-clockwise seen from above, world frame,
        metres, for a room that is not the whole rectangle (an L-shaped one); None = the
        rectangle. The room is the prism of this polygon from 0 to H.
    """

    size: tuple[float, float, float]
    vertices: np.ndarray
    faces: np.ndarray
    face_material: np.ndarray
    materials: tuple[Material, ...]
    lights: np.ndarray
    door: np.ndarray
    kind: str
    outline: np.ndarray | None = None

    @property
    def center(self) -> np.ndarray:
        """(3,) float64 centre of the room's bounding box, world frame, metres."""
        return np.asarray(self.size, dtype=np.float64) / 2

    @property
    def floor_polygon(self) -> np.ndarray:
        """(N, 2) float64 counter-clockwise floor outline, world frame, metres."""
        if self.outline is not None:
            return self.outline
        Lx, Ly, _ = self.size
        return np.array([[0.0, 0.0], [Lx, 0.0], [Lx, Ly], [0.0, Ly]])


ROOM_KINDS: tuple[str, ...] = ("office", "living", "bedroom", "bathroom", "mixed")


def make_room(rng: np.random.Generator, kind: str | None = None) -> Room:
    """Draw a room: its size, surfaces, fittings and 1-2 ceiling lamps.

    kind: one of ROOM_KINDS, or None to draw it. Bathrooms are drawn smaller.
    """
    if kind is None:
        kind = ROOM_KINDS[int(rng.choice(len(ROOM_KINDS), p=[0.22, 0.22, 0.22, 0.12, 0.22]))]
    if kind not in ROOM_KINDS:
        raise ValueError(f"unknown room kind {kind!r}; expected one of {', '.join(ROOM_KINDS)}")
    if kind == "bathroom":
        Lx, Ly = rng.uniform(3.5, 5.0), rng.uniform(3.0, 4.5)
    else:
        Lx, Ly = rng.uniform(*ROOM_WIDTH_RANGE), rng.uniform(*ROOM_DEPTH_RANGE)
    H = rng.uniform(*ROOM_HEIGHT_RANGE)
    Lx, Ly, H = float(Lx), float(Ly), float(H)

    floor_kind = rng.choice(3, p=[0.5, 0.3, 0.2])
    if kind == "bathroom" or floor_kind == 1:
        base = mt.hsv_color(rng.random(), rng.uniform(0, 0.3), rng.uniform(0.5, 0.9))
        floor = Material(
            mt.as_rgb(base),
            mt.as_rgb(base * rng.uniform(0.4, 0.7)),
            mt.TEX_TILES,
            float(rng.uniform(0.8, 1.6)),
            mt.texture_offset(rng),
        )
    elif floor_kind == 0:
        w = mt.wood(rng)
        floor = Material(w.color, w.color2, mt.TEX_PLANKS, float(rng.uniform(1.2, 1.8)), w.offset)
    else:
        base = mt.hsv_color(rng.random(), rng.uniform(0.05, 0.4), rng.uniform(0.25, 0.6))
        floor = Material(
            mt.as_rgb(base), mt.as_rgb(base * 0.7), mt.TEX_NOISE, 1.5, mt.texture_offset(rng)
        )
    wall = mt.paint(rng)
    if rng.random() < 0.25:
        alt = mt.paint(rng)
        wall = Material(wall.color, alt.color, mt.TEX_STRIPES, float(rng.uniform(1.0, 2.5)))
    ceiling = mt.paint(rng)
    ceiling = Material(ceiling.color, ceiling.color, mt.TEX_PLAIN, 1.0)
    door_mat = mt.wood(rng) if rng.random() < 0.6 else mt.paint(rng, light=True)
    trim = mt.paint(rng, light=rng.random() < 0.7)
    window = mt.solid(mt.as_rgb(rng.uniform(0.85, 1.0, 3)))
    picture = mt.textile(rng)
    lamp = mt.solid((1.0, 0.98, 0.92))
    mats = [floor, ceiling, wall, door_mat, trim, window, picture, lamp]

    b = MeshBuilder()
    b.quad([[0, 0, 0], [Lx, 0, 0], [Lx, Ly, 0], [0, Ly, 0]], 0)  # floor, normal +z
    b.quad([[0, 0, H], [0, Ly, H], [Lx, Ly, H], [Lx, 0, H]], 1)  # ceiling, normal -z
    b.quad([[0, 0, 0], [0, Ly, 0], [0, Ly, H], [0, 0, H]], 2)  # x = 0, normal +x
    b.quad([[Lx, 0, 0], [Lx, 0, H], [Lx, Ly, H], [Lx, Ly, 0]], 2)  # x = Lx, normal -x
    b.quad([[0, 0, 0], [0, 0, H], [Lx, 0, H], [Lx, 0, 0]], 2)  # y = 0, normal +y
    b.quad([[0, Ly, 0], [Lx, Ly, 0], [Lx, Ly, H], [0, Ly, H]], 2)  # y = Ly, normal -y

    fd = FITTING_DEPTH
    bb_h = float(rng.uniform(0.06, 0.1))
    b.box((Lx, 0.012, bb_h), (Lx / 2, 0.006, bb_h / 2), 4)
    b.box((Lx, 0.012, bb_h), (Lx / 2, Ly - 0.006, bb_h / 2), 4)
    b.box((0.012, Ly - 0.024, bb_h), (0.006, Ly / 2, bb_h / 2), 4)
    b.box((0.012, Ly - 0.024, bb_h), (Lx - 0.006, Ly / 2, bb_h / 2), 4)

    walls = rng.permutation(4)  # 0: x=0, 1: x=Lx, 2: y=0, 3: y=Ly

    def on_wall(
        w: int, along: float, z: float, width: float, height: float, mat: int, depth: float = fd
    ) -> None:
        if w < 2:
            x = depth / 2 if w == 0 else Lx - depth / 2
            b.box((depth, width, height), (x, along, z), mat)
        else:
            y = depth / 2 if w == 2 else Ly - depth / 2
            b.box((width, depth, height), (along, y, z), mat)

    def wall_len(w: int) -> float:
        return Ly if w < 2 else Lx

    dw, dh = float(rng.uniform(0.8, 0.95)), float(rng.uniform(2.0, min(2.15, H - 0.15)))
    dwall = int(walls[0])
    da = float(rng.uniform(0.3 + dw / 2, wall_len(dwall) - 0.3 - dw / 2))
    on_wall(dwall, da, dh / 2, dw, dh, 3)
    keep = 0.9  # keep-out depth in front of the door
    if dwall == 0:
        door = [0.0, da - dw / 2 - 0.1, keep, da + dw / 2 + 0.1]
    elif dwall == 1:
        door = [Lx - keep, da - dw / 2 - 0.1, Lx, da + dw / 2 + 0.1]
    elif dwall == 2:
        door = [da - dw / 2 - 0.1, 0.0, da + dw / 2 + 0.1, keep]
    else:
        door = [da - dw / 2 - 0.1, Ly - keep, da + dw / 2 + 0.1, Ly]

    wwall = int(walls[1])
    ww, wh = float(rng.uniform(0.8, min(1.8, wall_len(wwall) - 1.0))), float(rng.uniform(0.8, 1.3))
    wa = float(rng.uniform(0.4 + ww / 2, wall_len(wwall) - 0.4 - ww / 2))
    wz = float(rng.uniform(0.8, 1.0)) + wh / 2
    on_wall(wwall, wa, wz, ww + 0.08, wh + 0.08, 4, fd / 2)  # frame, behind the pane
    on_wall(wwall, wa, wz, ww, wh, 5)
    if rng.random() < 0.7:
        pwall = int(walls[2])
        pw, ph = float(rng.uniform(0.4, 0.9)), float(rng.uniform(0.3, 0.7))
        pa = float(rng.uniform(0.3 + pw / 2, wall_len(pwall) - 0.3 - pw / 2))
        on_wall(pwall, pa, float(rng.uniform(1.4, 1.8)), pw, ph, 6)

    n_lights = 1 if Lx * Ly < 20 or rng.random() < 0.3 else 2
    lights = []
    for k in range(n_lights):
        if n_lights == 1:
            lx, ly = Lx * rng.uniform(0.35, 0.65), Ly * rng.uniform(0.35, 0.65)
        else:
            lx = Lx * (rng.uniform(0.2, 0.4) if k == 0 else rng.uniform(0.6, 0.8))
            ly = Ly * rng.uniform(0.3, 0.7)
        r = float(rng.uniform(0.12, 0.25))
        b.cylinder(r, 0.03, (lx, ly, H - 0.015), 7, sections=20)
        lights.append((lx, ly, H - 0.25))

    verts, faces, face_mat = b.arrays()
    return Room(
        size=(Lx, Ly, H),
        vertices=verts,
        faces=faces,
        face_material=face_mat,
        materials=tuple(mats),
        lights=np.asarray(lights, dtype=np.float64),
        door=np.asarray(door, dtype=np.float64),
        kind=kind,
    )
