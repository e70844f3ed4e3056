"""Furnishing and cluttering a broad room of any outline.

Furniture is placed by the classic rejection sampler (``synth.layout.Layout``: chairs at
tables, monitors on tables, no interpenetration, clear of the camera path), with a footprint
test against the floor polygon's walls instead of the rectangle's, wall poses along any wall,
the broad shapes, and keep-out rectangles in front of doors and wherever wall clutter stands.
Clutter is then placed around the furniture in this order: curtains and radiators (before the
furniture, so it keeps clear), doors' leaves (open only as far as the camera path allows),
free-standing things, rugs, pieces on the walls, pendants and items on tops.

Clutter ids are -2, -3, ...; they never enter the annotation.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from synth.broad import clutter as cl
from synth.broad.parts import u
from synth.broad.room import BroadRoom, Opening, distance_to_walls, points_in_polygon, rect_inside
from synth.broad.shapes import make_broad_shape
from synth.layout import (
    CAMERA_CLEARANCE,
    FOOTPRINT_MARGIN,
    MIN_OBJECTS,
    Layout,
    PlacedObject,
    draw_classes,
    point_rect_distance,
    rect_corners,
    rects_overlap,
)
from synth.room import WALL_GAP
from synth.shapes import ShapeMesh

CLUTTER_CLEARANCE = 0.3
"""Least distance from the camera path (x, y) to a clutter footprint, metres."""
PENDANT_LOWEST = 1.95
"""Lowest point of a pendant lamp above the floor, metres (above the highest camera)."""


class BroadLayout(Layout):
    """The classic placement in a broad room: polygon walls, keep-outs, broad shapes."""

    def __init__(
        self, broad: BroadRoom, path_xy: np.ndarray, rng: np.random.Generator, keep_out: np.ndarray
    ) -> None:
        super().__init__(broad.room, path_xy, rng, make=make_broad_shape)
        self.broad = broad
        self.keep_out = np.asarray(keep_out, dtype=np.float64).reshape(-1, 5)

    def fits(self, rect: np.ndarray) -> bool:
        if not rect_inside(rect, self.broad, WALL_GAP):
            return False
        if any(rects_overlap(rect, k) for k in self.keep_out):
            return False
        if point_rect_distance(self.path_xy, rect).min() < CAMERA_CLEARANCE:
            return False
        return not any(
            rects_overlap(rect, p.rect, FOOTPRINT_MARGIN) for p in self.placed if p.support is None
        )

    def _wall_pose(self, shape: ShapeMesh) -> tuple[float, float, float]:
        return wall_pose(self.rng, self.broad, shape.extents[0], shape.extents[1])


def wall_pose(
    rng: np.random.Generator, broad: BroadRoom, dx: float, dy: float, gap: float = WALL_GAP + 0.01
) -> tuple[float, float, float]:
    """A pose (x, y, yaw) against a wall drawn by length, the footprint's +x facing into the
    room and its back ``gap`` (plus a little) off the wall; (-1, -1, 0) when it is too long."""
    lengths = np.array([broad.wall_frame(w)[3] for w in range(len(broad.walls))])
    w = int(rng.choice(len(lengths), p=lengths / lengths.sum()))
    p0, d, n, length = broad.wall_frame(w)
    lo, hi = dy / 2 + gap, length - dy / 2 - gap
    if hi <= lo:
        return -1.0, -1.0, 0.0
    along = float(rng.choice([lo, hi])) if rng.random() < 0.3 else u(rng, lo, hi)
    jitter = u(rng, -0.02, 0.02)
    off = dx / 2 + gap + abs(jitter) * max(dx, dy) / 2 + u(rng, 0, 0.05)
    c = p0 + d * along + n * off
    return float(c[0]), float(c[1]), float(np.arctan2(n[1], n[0])) + jitter


def furnish_broad(
    broad: BroadRoom, path_xy: np.ndarray, rng: np.random.Generator, keep_out: np.ndarray
) -> tuple[PlacedObject, ...]:
    """Place 3 to 12 objects of the classes in ``broad`` around the camera path (N, 2); ids
    1..K. K may fall short of 3 in a cramped room (the caller then draws again)."""
    layout = BroadLayout(broad, np.asarray(path_xy, dtype=np.float64).reshape(-1, 2), rng, keep_out)
    for label in draw_classes(rng, broad.room.kind, broad.area):
        if label == "monitor":
            layout.place_monitor()
        else:
            layout.place_floor(label)
    for _ in range(10):
        if len(layout.placed) >= MIN_OBJECTS:
            break
        layout.place_floor("chair" if rng.random() < 0.5 else "trashbin", tries=100)
    return tuple(layout.placed)


# --------------------------------------------------------------------------------------------
# Clutter.


@dataclass(frozen=True, eq=False)
class Clutter:
    """The clutter of a room: items (ids -2, -3, ...), the footprints that furniture must
    keep out of (K, 5) ``[cx, cy, hx, hy, yaw]``, and the lamps' bulbs (L, 3) world, metres."""

    items: tuple[PlacedObject, ...]
    keep_out: np.ndarray
    bulbs: np.ndarray


class _Clutterer:
    def __init__(
        self, broad: BroadRoom, path_xy: np.ndarray, rng: np.random.Generator, first_id: int = -2
    ) -> None:
        self.broad, self.path_xy, self.rng = broad, path_xy, rng
        self.items: list[PlacedObject] = []
        self.bulbs: list[np.ndarray] = []
        self.next_id = first_id
        self.floor: list[np.ndarray] = []  # footprints of floor-standing clutter

    def add(
        self,
        c: cl.ClutterShape,
        x: float,
        y: float,
        z: float,
        yaw: float,
        support: int | None = None,
        floor: bool = False,
    ) -> PlacedObject:
        o = PlacedObject(self.next_id, c.shape, np.array([x, y, z]), float(yaw), support)
        self.next_id -= 1
        self.items.append(o)
        if c.bulb is not None:
            self.bulbs.append(o.rotation @ c.bulb + o.position)
        if floor:
            self.floor.append(o.rect)
        return o

    def wall_pose(
        self, c: cl.ClutterShape, w: int, along: float, back: float
    ) -> tuple[float, float, float]:
        """Where ``c`` (facing +x) stands against wall ``w``, its back ``back`` metres off the
        wall, centred ``along`` it: (x, y, yaw)."""
        p0, d, n, _ = self.broad.wall_frame(w)
        centre = p0 + d * along + n * (back + c.shape.extents[0] / 2)
        return float(centre[0]), float(centre[1]), float(np.arctan2(n[1], n[0]))

    def on_wall(
        self, c: cl.ClutterShape, w: int, along: float, z: float, back: float, floor: bool = False
    ) -> PlacedObject:
        """Hang or stand ``c`` against wall ``w`` (see ``wall_pose``), its bottom at z."""
        x, y, yaw = self.wall_pose(c, w, along, back)
        return self.add(c, x, y, z, yaw, floor=floor)

    def clear(
        self,
        rect: np.ndarray,
        objects: tuple[PlacedObject, ...],
        keep: np.ndarray,
        clearance: float = CLUTTER_CLEARANCE,
    ) -> bool:
        if not rect_inside(rect, self.broad, WALL_GAP):
            return False
        if any(rects_overlap(rect, k) for k in keep):
            return False
        if point_rect_distance(self.path_xy, rect).min() < clearance:
            return False
        if any(rects_overlap(rect, o.rect, 0.03) for o in objects if o.support is None):
            return False
        return not any(rects_overlap(rect, f, 0.03) for f in self.floor)


def _openings_on(broad: BroadRoom, w: int) -> list[tuple[float, float]]:
    out = [
        (o.along - o.width / 2 - 0.12, o.along + o.width / 2 + 0.12)
        for o in (*broad.doors, *broad.windows)
        if o.wall == w
    ]
    return out


def wall_clutter(broad: BroadRoom, path_xy: np.ndarray, rng: np.random.Generator) -> Clutter:
    """Curtains and radiators at the windows, placed before the furniture; their footprints
    become keep-outs."""
    c = _Clutterer(broad, path_xy, rng)
    H = broad.room.size[2]
    keep: list[np.ndarray] = []
    for win in broad.windows:
        if rng.random() < 0.45:
            width = win.width + u(rng, 0.3, 0.6)
            _, _, _, length = broad.wall_frame(win.wall)
            if win.along - width / 2 < 0.05 or win.along + width / 2 > length - 0.05:
                continue
            top = min(H - 0.05, win.bottom + win.height + u(rng, 0.1, 0.3))
            piece, back = cl.curtains(rng, width, top), 0.03
        elif win.bottom > 0.55 and rng.random() < 0.4:
            width = win.width * u(rng, 0.6, 1.0)
            piece, back = cl.radiator(rng, width, win.bottom - u(rng, 0.05, 0.2)), 0.02
        else:
            continue
        x, y, yaw = c.wall_pose(piece, win.wall, win.along, back)
        ext = piece.shape.extents
        rect = np.array([x, y, ext[0] / 2 + 0.02, ext[1] / 2 + 0.02, yaw])
        if any(rects_overlap(rect, k) for k in (*broad.keep_out, *keep)):  # doors' swings
            continue
        c.add(piece, x, y, 0.0, yaw)
        keep.append(rect)
    return Clutter(
        tuple(c.items), np.asarray(keep, dtype=np.float64).reshape(-1, 5), np.zeros((0, 3))
    )


def _door(c: _Clutterer, door: Opening, objects: tuple[PlacedObject, ...]) -> None:
    rng, broad = c.rng, c.broad
    p0, d, n, _ = broad.wall_frame(door.wall)
    hinge_side = 1 if rng.random() < 0.5 else -1
    hinge = p0 + d * (door.along + hinge_side * door.width / 2)
    r = rng.random()
    wanted = u(rng, 1.1, np.pi / 2) if r < 0.4 else (u(rng, 0.2, 0.7) if r < 0.65 else 0.0)
    for angle in (wanted, wanted * 0.5, 0.0):
        t = 0.04 if angle > 0 else 0.02
        leaf = cl.door_leaf(rng, door.width - 0.01, door.height - 0.01, t, both_faces=angle > 0)
        closed = -hinge_side * d  # from the hinge towards the door's centre
        along = np.cos(angle) * closed + np.sin(angle) * n
        normal = np.array([along[1], -along[0]])  # the leaf's +x, into the room when closed
        if normal @ n < 0:
            normal = -normal
        ext = leaf.shape.extents
        centre = hinge + along * (door.width / 2) + normal * (ext[0] / 2 + 0.002) + n * 0.004
        yaw = float(np.arctan2(normal[1], normal[0]))
        rect = np.array([centre[0], centre[1], ext[0] / 2, ext[1] / 2, yaw])
        if angle > 0 and (
            point_rect_distance(c.path_xy, rect).min() < CLUTTER_CLEARANCE
            or any(
                rects_overlap(rect, o.rect, 0.02) for o in (*objects, *c.items) if o.support is None
            )
        ):
            continue
        c.add(leaf, centre[0], centre[1], 0.005, yaw)
        return


def place_clutter(
    broad: BroadRoom,
    path_xy: np.ndarray,
    objects: tuple[PlacedObject, ...],
    before: Clutter,
    rng: np.random.Generator,
) -> Clutter:
    """Everything after the furniture: doors' leaves, free-standing clutter, rugs, wall
    pieces, pendants and items on tops, ids continuing after ``before``'s."""
    c = _Clutterer(broad, path_xy, rng, first_id=-2 - len(before.items))
    keep = np.concatenate([broad.keep_out, before.keep_out]).reshape(-1, 5)
    Lx, Ly, H = broad.room.size
    for door in broad.doors:
        _door(c, door, objects)

    n_floor = int(rng.integers(0, 2 + int(broad.area / 12)))
    if rng.random() < 0.12:
        col = cl.column(rng, H)
        for _ in range(30):
            x, y = u(rng, 0, Lx), u(rng, 0, Ly)
            rect = np.array([x, y, *col.shape.extents[:2] / 2, 0.0])
            if c.clear(rect, objects, keep, 0.4):
                c.add(col, x, y, 0.0, 0.0, floor=True)
                break
    makers, weights = zip(*cl.FLOOR_CLUTTER)
    p = np.asarray(weights) / np.sum(weights)
    for _ in range(n_floor):
        item = makers[int(rng.choice(len(makers), p=p))](rng)
        ext = item.shape.extents
        for _ in range(25):
            if rng.random() < 0.65:
                x, y, yaw = wall_pose(rng, broad, ext[0], ext[1])
            else:
                x, y, yaw = u(rng, 0, Lx), u(rng, 0, Ly), u(rng, -np.pi, np.pi)
            if c.clear(np.array([x, y, ext[0] / 2, ext[1] / 2, yaw]), objects, keep):
                c.add(item, x, y, 0.0, yaw, floor=True)
                break

    rugs: list[np.ndarray] = []
    for _ in range(int(rng.choice(3, p=[0.35, 0.5, 0.15]))):
        rug = cl.rug(rng, u(rng, 1.2, min(6.0, broad.area * 0.25)))
        ext = rug.shape.extents
        for _ in range(20):
            x, y = u(rng, 0, Lx), u(rng, 0, Ly)
            yaw = float(rng.integers(4)) * np.pi / 2 + u(rng, -0.15, 0.15)
            rect = np.array([x, y, ext[0] / 2, ext[1] / 2, yaw])
            if (
                rect_inside(rect, broad, 0.08)
                and not any(rects_overlap(rect, k) for k in keep)
                and not any(rects_overlap(rect, r, 0.1) for r in rugs)
            ):
                rugs.append(rect)
                c.add(rug, x, y, 0.0, yaw)
                break

    office = broad.room.kind == "office"
    for _ in range(int(rng.integers(1, 3 + len(broad.walls) // 2))):
        piece = cl.wall_piece(rng, office)
        w = int(rng.integers(len(broad.walls)))
        _, _, _, length = broad.wall_frame(w)
        width, height = piece.shape.extents[1], piece.shape.extents[2]
        if length < width + 0.4:
            continue
        a = u(rng, width / 2 + 0.15, length - width / 2 - 0.15)
        taken = _openings_on(broad, w) + [(float(s), float(e)) for s, e in _wall_spans(c, w)]
        if any(a + width / 2 > s and a - width / 2 < e for s, e in taken):
            continue
        if piece.shape.variant.startswith("switch"):
            z = u(rng, 1.0, 1.3)
        else:
            z = min(u(rng, 1.15, 1.9) - height / 2, H - height - 0.15)
        c.on_wall(piece, w, a, max(z, 0.3), 0.001)

    if H - PENDANT_LOWEST > 0.35 and rng.random() < 0.3:
        tables = [o for o in objects if o.label == "table"]
        for _ in range(int(rng.integers(1, 4))):
            drop = u(rng, 0.35, H - PENDANT_LOWEST)
            if tables and rng.random() < 0.7:
                t = tables[int(rng.integers(len(tables)))]
                x, y = t.position[0] + u(rng, -0.2, 0.2), t.position[1] + u(rng, -0.2, 0.2)
            else:
                x, y = u(rng, 0, Lx), u(rng, 0, Ly)
            if not points_in_polygon(np.array([[x, y]]), broad.room.floor_polygon)[0]:
                continue
            if distance_to_walls(np.array([[x, y]]), broad.walls)[0] < 0.5:
                continue
            below = [
                o
                for o in objects
                if o.support is None
                and point_rect_distance(np.array([[x, y]]), o.rect)[0] < 0.35
                and o.box[2] + o.box[5] / 2 > H - drop - 0.1
            ]
            if below:
                continue
            c.add(cl.pendant(rng, drop), x, y, H - drop, u(rng, 0, np.pi))

    for o in objects:
        if o.shape.top is None or o.support is not None or rng.random() < 0.35:
            continue
        _items_on(c, o, objects)
    return Clutter(tuple(c.items), keep, np.asarray(c.bulbs, dtype=np.float64).reshape(-1, 3))


def _wall_spans(c: _Clutterer, w: int) -> list[tuple[float, float]]:
    """Spans (start, end) along wall ``w`` already taken by wall-hung clutter."""
    p0, d, n, _ = c.broad.wall_frame(w)
    spans = []
    for o in c.items:
        rel = o.position[:2] - p0
        if abs(rel @ n) < 0.06 and abs(np.cos(o.yaw) * n[0] + np.sin(o.yaw) * n[1] - 1) < 1e-6:
            a = float(rel @ d)
            half = o.shape.extents[1] / 2 + 0.1
            spans.append((a - half, a + half))
    return spans


def _items_on(c: _Clutterer, support: PlacedObject, objects: tuple[PlacedObject, ...]) -> None:
    """One to three small items on ``support``'s top, clear of its monitors and each other."""
    rng = c.rng
    ext = support.shape.extents
    hx, hy = ext[0] / 2 - 0.03, ext[1] / 2 - 0.03
    taken = [o.rect for o in objects if o.support == support.id]
    for _ in range(int(rng.integers(1, 4))):
        item = cl.top_item(rng)
        ie = item.shape.extents
        for _ in range(15):
            local = np.array([u(rng, -hx, hx), u(rng, -hy, hy)])
            rel = u(rng, -np.pi, np.pi)
            corners = rect_corners(np.array([local[0], local[1], ie[0] / 2, ie[1] / 2, rel]))
            if support.shape.top == "disc":
                if np.linalg.norm(corners, axis=1).max() > min(hx, hy):
                    continue
            elif (np.abs(corners) > np.array([hx, hy])).any():
                continue
            world = support.rotation[:2, :2] @ local + support.position[:2]
            yaw = support.yaw + rel
            rect = np.array([world[0], world[1], ie[0] / 2, ie[1] / 2, yaw])
            if any(rects_overlap(rect, t, 0.03) for t in taken):
                continue
            taken.append(rect)
            c.add(item, world[0], world[1], support.position[2] + ext[2], yaw, support=support.id)
            break
