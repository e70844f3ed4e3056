"""Rooms of the broad style: rectangular, L-shaped or notched (a chimney breast or column
against one wall), with varied floors, walls (accent wall, wainscot, wallpaper, brick),
ceilings, windows, doors and ceiling lamps.

The room is the prism of a rectilinear floor polygon (world frame, z up, metres) spanning the
bounding box ``[0, Lx] x [0, Ly]`` from 0 to H. Its walls are the polygon's edges, listed
counter-clockwise seen from above, so each wall's inward normal is its direction turned left.
Fittings stand at most ``synth.room.FITTING_DEPTH`` off a wall, so furniture kept
``WALL_GAP`` from the walls never touches them. Anything that stands further into the room
(a door's leaf, curtains, radiators) is clutter (``synth.broad.clutter``), placed around the
keep-out rectangles this module leaves in front of doors and windows.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from synth.broad import materials as bm
from synth.broad.parts import pick, u
from synth.broad.textures import T
from synth.layout import rect_corners, rects_overlap
from synth.materials import Material
from synth.room import FITTING_DEPTH, ROOM_KINDS, Room
from synth.shapes import MeshBuilder, rot_z

ROOM_SHAPES = ("rectangle", "l_shaped", "notched")
"""Floor outlines: the rectangle, a rectangle less one corner, less a bite from one wall."""
MIN_ARM = 2.5
"""Least width of any part of a room, metres (room for furniture and a camera path)."""
DOOR_KEEP_OUT = 0.95
"""Depth of the keep-out rectangle in front of a door, metres."""


@dataclass(frozen=True)
class Opening:
    """A door or window in wall ``wall``: centred ``along`` metres from the wall's start,
    ``width`` wide, from ``bottom`` to ``bottom + height`` metres above the floor."""

    wall: int
    along: float
    width: float
    height: float
    bottom: float


@dataclass(frozen=True, eq=False)
class BroadRoom:
    """A broad room: the renderable ``room`` (``room.outline`` its floor polygon) and what
    placing things in it needs.

    shape: one of ROOM_SHAPES; walls: (N, 4) float64 ``[x0, y0, x1, y1]`` of each wall,
    counter-clockwise; floor_rects: (R, 4) float64 ``[x0, y0, x1, y1]`` axis-aligned rectangles
    whose union is the floor; doors, windows: the openings; keep_out: (K, 5) float64 footprints
    ``[cx, cy, hx, hy, yaw]`` that furniture and floor clutter must stay out of.
    """

    room: Room
    shape: str
    walls: np.ndarray
    floor_rects: np.ndarray
    doors: tuple[Opening, ...]
    windows: tuple[Opening, ...]
    keep_out: np.ndarray

    def wall_frame(self, wall: int) -> tuple[np.ndarray, np.ndarray, np.ndarray, float]:
        """Start point (2,), unit direction (2,), inward unit normal (2,) and length (metres)
        of wall ``wall``."""
        return wall_frame(self.walls, wall)

    @property
    def area(self) -> float:
        """Floor area, square metres."""
        r = self.floor_rects
        return float(np.sum((r[:, 2] - r[:, 0]) * (r[:, 3] - r[:, 1])))


def wall_frame(walls: np.ndarray, wall: int) -> tuple[np.ndarray, np.ndarray, np.ndarray, float]:
    """Start point (2,), unit direction (2,), inward unit normal (2,) and length (metres) of
    wall ``wall`` of counter-clockwise walls (W, 4)."""
    x0, y0, x1, y1 = walls[wall]
    d = np.array([x1 - x0, y1 - y0])
    length = float(np.linalg.norm(d))
    d = d / length
    return np.array([x0, y0]), d, np.array([-d[1], d[0]]), length


def points_in_polygon(points: np.ndarray, polygon: np.ndarray) -> np.ndarray:
    """Whether each point (N, 2) lies inside a simple polygon (M, 2) (even-odd rule):
    (N,) bool."""
    p = np.asarray(points, dtype=np.float64).reshape(-1, 2)
    x, y = p[:, :1], p[:, 1:]
    a = np.asarray(polygon, dtype=np.float64)
    b = np.roll(a, -1, axis=0)
    ax, ay, bx, by = a[:, 0], a[:, 1], b[:, 0], b[:, 1]
    crosses = (ay > y) != (by > y)  # (N, M)
    with np.errstate(divide="ignore", invalid="ignore"):
        xc = ax + (y - ay) * (bx - ax) / (by - ay)
    return np.logical_and(crosses, x < xc).sum(axis=1) % 2 == 1


def distance_to_walls(points: np.ndarray, walls: np.ndarray) -> np.ndarray:
    """Least distance (N,) from points (N, 2) to wall segments (W, 4), metres."""
    p = np.asarray(points, dtype=np.float64).reshape(-1, 1, 2)
    a, b = walls[None, :, :2], walls[None, :, 2:]
    ab = b - a
    t = np.clip(np.sum((p - a) * ab, axis=2) / np.sum(ab * ab, axis=2), 0.0, 1.0)
    closest = a + t[..., None] * ab
    return np.linalg.norm(p - closest, axis=2).min(axis=1)


def rect_inside(rect: np.ndarray, broad: BroadRoom, gap: float) -> bool:
    """Whether an oriented footprint ``[cx, cy, hx, hy, yaw]`` lies inside the floor polygon
    with at least ``gap`` metres (separating-axis gap, which is conservative) to every wall."""
    if not points_in_polygon(rect[None, :2], broad.room.floor_polygon)[0]:
        return False
    for x0, y0, x1, y1 in broad.walls:
        seg = np.array(
            [
                (x0 + x1) / 2,
                (y0 + y1) / 2,
                np.hypot(x1 - x0, y1 - y0) / 2,
                0.0,
                np.arctan2(y1 - y0, x1 - x0),
            ]
        )
        if rects_overlap(rect, seg, gap):
            return False
    return True


def _outline(
    rng: np.random.Generator, shape: str, A: float, B: float
) -> tuple[np.ndarray, np.ndarray]:
    """Counter-clockwise polygon and floor rectangles of an A x B room of ``shape``, with
    the cut at the top right (L) or in the top wall (notched), in the canonical frame."""
    poly: list[tuple[float, float]]
    rects: list[tuple[float, float, float, float]]
    if shape == "l_shaped":
        nx = u(rng, 0.3, 0.5) * A
        ny = u(rng, 0.3, 0.5) * B
        nx, ny = min(nx, A - MIN_ARM), min(ny, B - MIN_ARM)
        poly = [(0, 0), (A, 0), (A, B - ny), (A - nx, B - ny), (A - nx, B), (0, B)]
        rects = [(0, 0, A, B - ny), (0, B - ny, A - nx, B)]
    elif shape == "notched":
        w = u(rng, 0.5, min(1.6, A * 0.35))
        dp = u(rng, 0.3, 0.8)
        a = u(rng, 0.6, A - w - 0.6)
        poly = [(0, 0), (A, 0), (A, B), (a + w, B), (a + w, B - dp), (a, B - dp), (a, B), (0, B)]
        rects = [(0, 0, A, B - dp), (0, B - dp, a, B), (a + w, B - dp, A, B)]
    else:
        poly = [(0, 0), (A, 0), (A, B), (0, B)]
        rects = [(0, 0, A, B)]
    return np.asarray(poly, dtype=np.float64), np.asarray(rects, dtype=np.float64)


def _transform(
    poly: np.ndarray, rects: np.ndarray, A: float, B: float, flip_x: bool, flip_y: bool, swap: bool
) -> tuple[np.ndarray, np.ndarray, float, float]:
    """Apply one of the rectangle's eight symmetries; keep the polygon counter-clockwise."""

    def f(p: np.ndarray) -> np.ndarray:
        q = p.copy()
        if flip_x:
            q[:, 0] = A - q[:, 0]
        if flip_y:
            q[:, 1] = B - q[:, 1]
        return q[:, ::-1] if swap else q

    poly = f(poly)
    if flip_x ^ flip_y ^ swap:  # a reflection reverses the winding
        poly = poly[::-1]
    lo, hi = f(rects[:, :2]), f(rects[:, 2:])
    rects = np.concatenate([np.minimum(lo, hi), np.maximum(lo, hi)], axis=1)
    Lx, Ly = (B, A) if swap else (A, B)
    return poly, rects, Lx, Ly


def _spans(length: float, cuts: list[tuple[float, float]]) -> list[tuple[float, float]]:
    """The parts of a wall [0.015, length - 0.015] (short of the corners) outside ``cuts``,
    each at least 2 cm long."""
    out, start = [], 0.015
    for c0, c1 in sorted(cuts):
        if c0 - start > 0.02:
            out.append((start, c0))
        start = max(start, c1)
    if length - 0.015 - start > 0.02:
        out.append((start, length - 0.015))
    return out


def _walls_of(poly: np.ndarray) -> np.ndarray:
    return np.concatenate([poly, np.roll(poly, -1, axis=0)], axis=1)


def _floor_material(rng: np.random.Generator, kind: str) -> Material:
    options: tuple[str, ...] = ("planks", "parquet", "tiles", "carpet", "concrete", "terrazzo",
                                "vinyl")
    weights: tuple[float, ...] = (0.3, 0.1, 0.15, 0.15, 0.1, 0.05, 0.15)
    if kind == "bathroom":
        options, weights = ("tiles", "mosaic", "terrazzo", "vinyl"), (0.5, 0.25, 0.1, 0.15)
    f = pick(rng, options, weights)
    if f in ("planks", "parquet"):
        w = bm.wood(rng)
        return Material(w.color, w.color2, T[f], u(rng, 0.6, 1.2), w.offset)
    if f in ("tiles", "mosaic"):
        base = bm.tone(rng)
        grout = base * u(rng, 0.4, 0.7) if rng.random() < 0.6 else np.full(3, u(rng, 0.7, 0.9))
        return bm.material(rng, base, grout, f, (0.4, 1.5) if f == "tiles" else (0.8, 1.6))
    if f == "carpet":
        base = bm.hsv_color(rng.random(), u(rng, 0.0, 0.5), u(rng, 0.2, 0.7))
        return bm.material(rng, base, base * 0.7, "carpet", (1.0, 3.0))
    if f == "vinyl":
        return bm.laminate(rng)
    return (
        bm.stone(rng)
        if f == "terrazzo"
        else bm.material(
            rng, bm.tone(rng, (1, 5)), bm.tone(rng, (1,)) * 0.8, "concrete", (0.3, 1.0)
        )
    )


def _wall_material(rng: np.random.Generator) -> Material:
    r = rng.random()
    if r < 0.55:
        return bm.paint(rng, (0, 0, 0, 1, 2, 5))
    if r < 0.75:  # wallpaper
        m = bm.textile(rng)
        return Material(m.color, m.color2, m.texture, u(rng, 0.5, 2.0), m.offset)
    if r < 0.85:  # brick or subway tile
        base = (
            bm.tone(rng, (0, 5))
            if rng.random() < 0.5
            else bm.hsv_color(u(rng, 0.02, 0.07), u(rng, 0.4, 0.7), u(rng, 0.35, 0.6))
        )
        return bm.material(rng, base, np.full(3, u(rng, 0.6, 0.85)), "subway", (0.8, 1.5))
    if r < 0.93:
        return bm.material(rng, bm.tone(rng, (1,)), bm.tone(rng, (1,)), "concrete", (0.3, 0.8))
    return bm.paint(rng, (3, 4))  # a strong or dark colour


def make_broad_room(
    rng: np.random.Generator, kind: str | None = None, shape: str | None = None
) -> BroadRoom:
    """Draw a broad room: kind (ROOM_KINDS, drawn when None), outline (ROOM_SHAPES, drawn when
    None), size, surfaces, 1-2 doors, 0-3 windows, baseboards, wainscot, 1-4 ceiling lamps."""
    if kind is None:
        kind = ROOM_KINDS[int(rng.choice(len(ROOM_KINDS), p=[0.22, 0.22, 0.22, 0.12, 0.22]))]
    if kind not in ROOM_KINDS:
        raise ValueError(f"unknown room kind {kind!r}; expected one of {', '.join(ROOM_KINDS)}")
    if shape is None:
        shape = pick(rng, ROOM_SHAPES, (0.45, 0.4, 0.15) if kind != "bathroom" else (0.8, 0.1, 0.1))
    if shape not in ROOM_SHAPES:
        raise ValueError(f"unknown room shape {shape!r}; expected one of {', '.join(ROOM_SHAPES)}")
    if kind == "bathroom":
        A, B = u(rng, 3.2, 5.0), u(rng, 2.8, 4.5)
    else:
        A, B = u(rng, 3.5, 8.5), u(rng, 3.0, 7.5)
    if shape == "l_shaped":
        A, B = max(A, 2 * MIN_ARM + 0.3), max(B, 2 * MIN_ARM)
    elif shape == "notched":
        A, B = max(A, 3.6), max(B, MIN_ARM + 0.9)
    H = u(rng, 2.4, 3.2)
    poly, rects = _outline(rng, shape, A, B)
    poly, rects, Lx, Ly = _transform(
        poly, rects, A, B, rng.random() < 0.5, rng.random() < 0.5, rng.random() < 0.5
    )
    walls = _walls_of(poly)

    floor, ceiling = _floor_material(rng, kind), bm.paint(rng, (0, 0, 0, 1))
    if rng.random() < 0.1:
        ceiling = bm.wood(rng)
    wall = _wall_material(rng)
    accent = _wall_material(rng) if rng.random() < 0.35 else wall
    trim = bm.paint(rng, (0, 0, 1, 4))
    wainscot = bm.paint(rng) if rng.random() < 0.5 else bm.wood(rng)
    pane = bm.solid(np.clip(np.array([0.86, 0.92, 1.0]) * u(rng, 0.85, 1.05), 0, 1))
    blinds = bm.material(
        rng, np.full(3, u(rng, 0.8, 0.95)), np.full(3, u(rng, 0.3, 0.6)), "blinds", (1.0, 1.0)
    )
    doorway = bm.material(
        rng, np.full(3, u(rng, 0.1, 0.3)), np.full(3, u(rng, 0.05, 0.15)), "plain", (0.3, 0.6)
    )
    lamp = bm.solid((1.0, 0.98, 0.93))
    mats = [floor, ceiling, wall, accent, trim, wainscot, pane, blinds, doorway, lamp]
    FLOOR, CEIL, WALL, ACCENT, TRIM, WAIN, PANE, BLINDS, DOORWAY, LAMP = range(len(mats))

    b = MeshBuilder()
    for x0, y0, x1, y1 in rects:
        b.quad([[x0, y0, 0], [x1, y0, 0], [x1, y1, 0], [x0, y1, 0]], FLOOR)
        b.quad([[x0, y0, H], [x0, y1, H], [x1, y1, H], [x1, y0, H]], CEIL)
    accent_wall = int(rng.integers(len(walls)))
    for k, (x0, y0, x1, y1) in enumerate(walls):
        b.quad(
            [[x1, y1, 0], [x0, y0, 0], [x0, y0, H], [x1, y1, H]],
            ACCENT if k == accent_wall else WALL,
        )

    def on_wall(
        w: int,
        along: float,
        z: float,
        width: float,
        height: float,
        mat: int,
        depth: float = FITTING_DEPTH,
    ) -> None:
        p0, d, n, _ = wall_frame(walls, w)
        c = p0 + d * along + n * depth / 2
        b.box((width, depth, height), (c[0], c[1], z), mat, rot=rot_z(np.arctan2(d[1], d[0])))

    lengths = np.array([wall_frame(walls, w)[3] for w in range(len(walls))])
    used: dict[int, list[tuple[float, float]]] = {w: [] for w in range(len(walls))}

    def free_spot(w: int, width: float, margin: float) -> float | None:
        lo, hi = width / 2 + margin, lengths[w] - width / 2 - margin
        for _ in range(12):
            if hi <= lo:
                return None
            a = u(rng, lo, hi)
            if all(a + width / 2 + 0.15 < s or a - width / 2 - 0.15 > e for s, e in used[w]):
                used[w].append((a - width / 2, a + width / 2))
                return a
        return None

    doors, keep = [], []
    for _ in range(1 if rng.random() < 0.7 or kind == "bathroom" else 2):
        w = int(rng.choice(len(walls), p=lengths / lengths.sum()))
        dw, dh = u(rng, 0.78, 0.95), u(rng, 2.0, min(2.2, H - 0.15))
        a = free_spot(w, dw + 0.16, 0.2)
        if a is None:
            continue
        doors.append(Opening(w, a, dw, dh, 0.0))
        for side in (-1, 1):  # architrave: two jambs and a head; the leaf is clutter
            on_wall(w, a + side * (dw / 2 + 0.04), (dh + 0.08) / 2, 0.08, dh + 0.08, TRIM, 0.015)
        on_wall(w, a, dh + 0.04, dw, 0.08, TRIM, 0.015)
        on_wall(w, a, dh / 2, dw, dh, DOORWAY, 0.008)  # the dark hall beyond, if it opens
        p0, d, n, _ = wall_frame(walls, w)
        c = p0 + d * a + n * DOOR_KEEP_OUT / 2
        keep.append([c[0], c[1], (dw + 0.2) / 2, DOOR_KEEP_OUT / 2, np.arctan2(d[1], d[0])])
    windows = []
    n_win = int(rng.choice(4, p=[0.15, 0.45, 0.3, 0.1]))
    for _ in range(n_win):
        w = int(rng.choice(len(walls), p=lengths / lengths.sum()))
        ww = u(rng, 0.6, min(2.2, max(0.7, lengths[w] - 1.2)))
        wh = u(rng, 0.8, min(1.6, H - 1.1))
        bottom = u(rng, 0.5, min(1.1, H - wh - 0.25))
        a = free_spot(w, ww + 0.1, 0.3)
        if a is None:
            continue
        windows.append(Opening(w, a, ww, wh, bottom))
        on_wall(w, a, bottom + wh / 2, ww + 0.1, wh + 0.1, TRIM, 0.01)
        on_wall(w, a, bottom + wh / 2, ww, wh, BLINDS if rng.random() < 0.25 else PANE, 0.015)
        n_mull = int(rng.integers(0, 3))
        for j in range(n_mull):
            on_wall(w, a - ww / 2 + ww * (j + 1) / (n_mull + 1), bottom + wh / 2, 0.04, wh, TRIM)
        if rng.random() < 0.6:
            on_wall(w, a, bottom + wh / 2, ww, 0.04, TRIM)
        on_wall(w, a, bottom - 0.02, ww + 0.16, 0.04, TRIM)  # sill

    bb = u(rng, 0.06, 0.12)
    wain_h = u(rng, 0.8, 1.1) if rng.random() < 0.2 else 0.0
    for w, length in enumerate(lengths):  # baseboards and wainscot, stopping at openings
        doors_here = [
            (o.along - o.width / 2 - 0.08, o.along + o.width / 2 + 0.08)
            for o in doors
            if o.wall == w
        ]
        wins_here = [
            (o.along - o.width / 2 - 0.08, o.along + o.width / 2 + 0.08)
            for o in windows
            if o.wall == w and o.bottom < wain_h + 0.1
        ]
        for s0, s1 in _spans(length, doors_here):
            on_wall(w, (s0 + s1) / 2, bb / 2, s1 - s0, bb, TRIM, 0.012)
        for s0, s1 in _spans(length, doors_here + wins_here) if wain_h else ():
            on_wall(w, (s0 + s1) / 2, wain_h / 2, s1 - s0, wain_h, WAIN, 0.008)
            on_wall(w, (s0 + s1) / 2, wain_h, s1 - s0, 0.03, TRIM, 0.016)

    area = float(np.sum((rects[:, 2] - rects[:, 0]) * (rects[:, 3] - rects[:, 1])))
    n_lights = int(np.clip(round(area / 12 + rng.uniform(-0.5, 0.8)), 1, 4))
    dims = rects[:, 2:] - rects[:, :2]
    weights = dims[:, 0] * dims[:, 1] * (dims.min(axis=1) > 1.2)  # lamps in the main parts
    lights = []
    fixture = pick(rng, ("disc", "panel", "spot"))
    for _ in range(n_lights):
        x0, y0, x1, y1 = rects[int(rng.choice(len(rects), p=weights / weights.sum()))]
        lx, ly = u(rng, x0 + 0.5, x1 - 0.5), u(rng, y0 + 0.5, y1 - 0.5)
        if fixture == "disc":
            b.cylinder(u(rng, 0.12, 0.25), 0.03, (lx, ly, H - 0.015), LAMP, sections=20)
        elif fixture == "panel":
            s = u(rng, 0.3, 0.6)
            b.box((s, s, 0.02), (lx, ly, H - 0.01), LAMP)
        else:
            b.cylinder(0.05, 0.06, (lx, ly, H - 0.03), LAMP, sections=12)
        lights.append((lx, ly, H - 0.25))

    verts, faces, face_mat = b.arrays()
    main_door = np.zeros(4)
    if keep:  # the main door's keep-out as the classic [x0, y0, x1, y1]
        c = rect_corners(np.asarray(keep[0]))
        main_door = np.array([c[:, 0].min(), c[:, 1].min(), c[:, 0].max(), c[:, 1].max()])
    room = Room(
        size=(Lx, Ly, H),
        vertices=verts,
        faces=faces,
        face_material=face_mat,
        materials=tuple(mats),
        lights=np.asarray(lights, dtype=np.float64),
        door=main_door,
        kind=kind,
        outline=poly,
    )
    return BroadRoom(
        room,
        shape,
        walls,
        rects,
        tuple(doors),
        tuple(windows),
        np.asarray(keep, dtype=np.float64).reshape(-1, 5),
    )
