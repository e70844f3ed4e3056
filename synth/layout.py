"""Furnishing a room: which objects, where, and how they face, without interpenetration.

Objects rest on the floor (monitors on a table's top) with a yaw about world +z. Placement is
rejection sampling of oriented footprints: a candidate is kept when its footprint lies inside
the room (``WALL_GAP`` off the walls), does not come within ``FOOTPRINT_MARGIN`` of any placed
footprint (2D oriented-rectangle separating-axis test), keeps out of the door's swing, and stays
``CAMERA_CLEARANCE`` away from the camera path so the camera is never inside an object.
Monitors are the one exception: their footprint lies inside their table's top.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
import trimesh

from synth.room import WALL_GAP, Room
from synth.shapes import CLASSES, ShapeMesh, make_shape, rot_z

FOOTPRINT_MARGIN = 0.05
"""Least gap between the footprints of two floor-standing objects, metres."""
CAMERA_CLEARANCE = 0.4
"""Least distance from the camera path (x, y) to any footprint, metres."""
MAX_OBJECTS = 12
MIN_OBJECTS = 3

# Relative frequency of each class per room kind (classes left out are never drawn).
_CLASS_WEIGHTS: dict[str, dict[str, float]] = {
    "office": {
        "chair": 5,
        "table": 2,
        "monitor": 3,
        "sofa": 0.5,
        "trashbin": 2,
        "bookshelf": 2,
        "cabinet": 2,
    },
    "living": {
        "chair": 3,
        "table": 1.2,
        "monitor": 0.7,
        "sofa": 3,
        "trashbin": 1,
        "bookshelf": 1.5,
        "cabinet": 1.5,
    },
    "bedroom": {
        "chair": 2,
        "table": 0.8,
        "monitor": 0.6,
        "sofa": 0.4,
        "bed": 3,
        "trashbin": 1,
        "bookshelf": 1,
        "cabinet": 2,
    },
    "bathroom": {"chair": 0.3, "trashbin": 2, "bathtub": 3, "bookshelf": 0.4, "cabinet": 2},
    "mixed": {name: 1.0 for name in CLASSES},
}
_ANCHOR = {"office": "table", "living": "sofa", "bedroom": "bed", "bathroom": "bathtub"}
_MAX_COUNT = {"bed": 2, "sofa": 2, "bathtub": 1}
_WALL_PROB = {
    "bed": 0.9,
    "sofa": 0.7,
    "bookshelf": 0.9,
    "cabinet": 0.85,
    "bathtub": 0.9,
    "trashbin": 0.4,
    "table": 0.25,
    "chair": 0.0,
}
# Larger, wall-bound furniture first: it is the hardest to fit.
_ORDER = ("bed", "bathtub", "sofa", "bookshelf", "cabinet", "table", "chair", "trashbin")


@dataclass(frozen=True, eq=False)
class PlacedObject:
    """One object placed in the room.

    position: (3,) float64 world frame, metres: the bottom centre of its box (x, y, z0); z0 is
        0 on the floor or the table height for a monitor.
    yaw: radians about world +z, counter-clockwise, taking world +x to the object's +x.
    support: id of the table a monitor stands on, else None.
    """

    id: int
    shape: ShapeMesh
    position: np.ndarray
    yaw: float
    support: int | None = None

    @property
    def label(self) -> str:
        return self.shape.label

    @property
    def rotation(self) -> np.ndarray:
        """(3, 3) float64 object-to-world rotation."""
        return rot_z(self.yaw)

    @property
    def box(self) -> np.ndarray:
        """(7,) float64 ``[x, y, z, dx, dy, dz, yaw]``, centre = geometric centre of the box."""
        size = self.shape.extents
        x, y, z0 = self.position
        return np.array([x, y, z0 + size[2] / 2, *size, self.yaw], dtype=np.float64)

    @property
    def rect(self) -> np.ndarray:
        """(5,) float64 footprint ``[cx, cy, half_dx, half_dy, yaw]``, metres."""
        size = self.shape.extents
        return np.array([self.position[0], self.position[1], size[0] / 2, size[1] / 2, self.yaw])

    def world_vertices(self) -> np.ndarray:
        """(V, 3) float64 mesh vertices in the world frame, metres."""
        return self.shape.vertices @ self.rotation.T + self.position

    def world_mesh(self) -> trimesh.Trimesh:
        """The object's mesh in the world frame (not merged, not processed)."""
        return trimesh.Trimesh(self.world_vertices(), self.shape.faces, process=False)


def rect_corners(rect: np.ndarray) -> np.ndarray:
    """Corners (4, 2) float64 of an oriented rectangle ``[cx, cy, hx, hy, yaw]``, CCW."""
    cx, cy, hx, hy, yaw = rect
    local = np.array([[hx, hy], [-hx, hy], [-hx, -hy], [hx, -hy]])
    c, s = np.cos(yaw), np.sin(yaw)
    return local @ np.array([[c, s], [-s, c]]) + np.array([cx, cy])


def rects_overlap(a: np.ndarray, b: np.ndarray, margin: float = 0.0) -> bool:
    """Whether two oriented rectangles ``[cx, cy, hx, hy, yaw]`` come closer than ``margin``.

    Separating-axis test on the four edge normals: the rectangles are apart when, along some
    axis, the gap between their projections is at least ``margin`` (metres).
    """
    d = np.array([b[0] - a[0], b[1] - a[1]])
    ca, sa, cb, sb = np.cos(a[4]), np.sin(a[4]), np.cos(b[4]), np.sin(b[4])
    a_axes = np.array([[ca, sa], [-sa, ca]])
    b_axes = np.array([[cb, sb], [-sb, cb]])
    for axis in np.concatenate([a_axes, b_axes]):
        ra = a[2] * abs(axis @ a_axes[0]) + a[3] * abs(axis @ a_axes[1])
        rb = b[2] * abs(axis @ b_axes[0]) + b[3] * abs(axis @ b_axes[1])
        if abs(axis @ d) >= ra + rb + margin:
            return False
    return True


def point_rect_distance(points: np.ndarray, rect: np.ndarray) -> np.ndarray:
    """Distance (N,) float64 from points (N, 2) to an oriented rectangle (0 inside), metres."""
    cx, cy, hx, hy, yaw = rect
    c, s = np.cos(yaw), np.sin(yaw)
    d = np.asarray(points, dtype=np.float64) - np.array([cx, cy])
    local = np.stack([c * d[:, 0] + s * d[:, 1], -s * d[:, 0] + c * d[:, 1]], axis=1)
    q = np.maximum(np.abs(local) - np.array([hx, hy]), 0.0)
    return np.linalg.norm(q, axis=1)


def draw_classes(rng: np.random.Generator, kind: str, area: float) -> list[str]:
    """The class of each object of a room of ``kind`` and floor ``area`` (m^2), 3 to 12 of them,
    placement order (large wall furniture first, monitors last)."""
    if kind not in _CLASS_WEIGHTS:
        raise ValueError(f"unknown room kind {kind!r}")
    n_max = int(np.clip(round(area / 2.2), MIN_OBJECTS + 1, MAX_OBJECTS))
    n = int(rng.integers(max(MIN_OBJECTS, n_max // 2), n_max + 1))
    weights = np.array([_CLASS_WEIGHTS[kind].get(name, 0.0) for name in CLASSES])
    labels: list[str] = [_ANCHOR[kind]] if kind in _ANCHOR else []
    while len(labels) < n:
        w = weights.copy()
        for name, cap in _MAX_COUNT.items():
            if labels.count(name) >= cap:
                w[CLASSES.index(name)] = 0.0
        labels.append(CLASSES[int(rng.choice(len(CLASSES), p=w / w.sum()))])
    if "monitor" in labels and "table" not in labels:
        labels[labels.index("monitor")] = "table"
    order = {name: i for i, name in enumerate(_ORDER)}
    return sorted(labels, key=lambda name: order.get(name, len(order)))


class Layout:
    """Places objects one at a time in a rectangular room; ``make`` draws an object of a class
    (``make_shape`` here; another style passes its own). Subclasses may change where an object
    may stand (``fits``) and how a pose against a wall is drawn (``_wall_pose``)."""

    def __init__(
        self,
        room: Room,
        path_xy: np.ndarray,
        rng: np.random.Generator,
        make: Callable[[str, np.random.Generator], ShapeMesh] = make_shape,
    ) -> None:
        self.room = room
        self.make = make
        self.path_xy = path_xy
        self.rng = rng
        self.placed: list[PlacedObject] = []
        self.at_wall: dict[int, bool] = {}
        d = room.door
        self.door_rect = np.array(
            [(d[0] + d[2]) / 2, (d[1] + d[3]) / 2, (d[2] - d[0]) / 2, (d[3] - d[1]) / 2, 0.0]
        )

    def fits(self, rect: np.ndarray) -> bool:
        Lx, Ly, _ = self.room.size
        corners = rect_corners(rect)
        if corners.min() < WALL_GAP or corners[:, 0].max() > Lx - WALL_GAP:
            return False
        if corners[:, 1].max() > Ly - WALL_GAP:
            return False
        if rects_overlap(rect, self.door_rect):
            return False
        if point_rect_distance(self.path_xy, rect).min() < CAMERA_CLEARANCE:
            return False
        return not any(
            rects_overlap(rect, p.rect, FOOTPRINT_MARGIN) for p in self.placed if p.support is None
        )

    def _wall_pose(self, shape: ShapeMesh) -> tuple[float, float, float]:
        rng, (Lx, Ly, _) = self.rng, self.room.size
        dx, dy = shape.extents[:2]
        lengths = np.array([Ly, Ly, Lx, Lx])
        wall = int(rng.choice(4, p=lengths / lengths.sum()))
        length = lengths[wall]
        lo, hi = dy / 2 + WALL_GAP + 0.01, length - dy / 2 - WALL_GAP - 0.01
        if hi <= lo:
            return -1.0, -1.0, 0.0
        along = float(rng.choice([lo, hi])) if rng.random() < 0.3 else float(rng.uniform(lo, hi))
        jitter = float(rng.uniform(-0.02, 0.02))
        off = dx / 2 + WALL_GAP + 0.01 + abs(jitter) * max(dx, dy) / 2 + float(rng.uniform(0, 0.05))
        if wall == 0:
            return off, along, 0.0 + jitter
        if wall == 1:
            return Lx - off, along, np.pi + jitter
        if wall == 2:
            return along, off, np.pi / 2 + jitter
        return along, Ly - off, -np.pi / 2 + jitter

    def _free_pose(self) -> tuple[float, float, float]:
        rng, (Lx, Ly, _) = self.rng, self.room.size
        x, y = float(rng.uniform(0, Lx)), float(rng.uniform(0, Ly))
        if rng.random() < 0.5:
            yaw = float(rng.integers(4)) * np.pi / 2 + float(rng.uniform(-0.1, 0.1))
        else:
            yaw = float(rng.uniform(-np.pi, np.pi))
        return x, y, yaw

    def _chair_at_table(self, shape: ShapeMesh) -> tuple[float, float, float] | None:
        tables = [p for p in self.placed if p.label == "table"]
        if not tables:
            return None
        rng = self.rng
        t = tables[int(rng.integers(len(tables)))]
        thx, thy = t.shape.extents[:2] / 2
        side = int(rng.integers(4))
        if self.at_wall.get(t.id) and side == 2:
            side = 0  # a table against a wall is used from its front (+x)
        normal = [np.array([1.0, 0]), np.array([0, 1.0]), np.array([-1.0, 0]), np.array([0, -1.0])]
        n = normal[side]
        half_n, half_t = (thx, thy) if side in (0, 2) else (thy, thx)
        dist = half_n + shape.extents[0] / 2 + float(rng.uniform(0.03, 0.2))
        lateral = float(rng.uniform(-0.6, 0.6)) * half_t
        local = n * dist + np.array([-n[1], n[0]]) * lateral
        world = t.rotation[:2, :2] @ local + t.position[:2]
        yaw = float(np.arctan2(-(t.rotation[:2, :2] @ n)[1], -(t.rotation[:2, :2] @ n)[0]))
        return float(world[0]), float(world[1]), yaw + float(rng.uniform(-0.25, 0.25))

    def place_floor(self, label: str, tries: int = 60) -> bool:
        rng = self.rng
        shape = self.make(label, rng)
        wall_p = _WALL_PROB.get(label, 0.0)
        if label == "table" and shape.variant.startswith("desk"):
            wall_p = 0.7
        for attempt in range(tries):
            at_wall = rng.random() < wall_p
            pose: tuple[float, float, float] | None = None
            if label == "chair" and rng.random() < 0.6:
                pose = self._chair_at_table(shape)
            if pose is None:
                pose = self._wall_pose(shape) if at_wall else self._free_pose()
            x, y, yaw = pose
            yaw = float(np.arctan2(np.sin(yaw), np.cos(yaw)))
            obj = PlacedObject(len(self.placed) + 1, shape, np.array([x, y, 0.0]), yaw)
            if self.fits(obj.rect):
                self.placed.append(obj)
                self.at_wall[obj.id] = at_wall
                return True
            if attempt % 20 == 19:  # this one may just be too large: try another of its class
                shape = self.make(label, rng)
        return False

    def place_monitor(self, tries: int = 40) -> bool:
        rng = self.rng
        tables = [p for p in self.placed if p.label == "table" and p.shape.top is not None]
        if not tables:
            return False
        shape = self.make("monitor", rng)
        mhx, mhy = shape.extents[:2] / 2
        for _ in range(tries):
            t = tables[int(rng.integers(len(tables)))]
            ext = t.shape.extents
            thx, thy = ext[0] / 2 - 0.02, ext[1] / 2 - 0.02
            if self.at_wall.get(t.id):
                rel = float(rng.uniform(-0.3, 0.3))
            else:
                rel = float(rng.integers(4)) * np.pi / 2 + float(rng.uniform(-0.3, 0.3))
            local = np.array([rng.uniform(-thx, thx), rng.uniform(-thy, thy)])
            if self.at_wall.get(t.id):
                local[0] = rng.uniform(-thx, 0.0)
            corners = rect_corners(np.array([local[0], local[1], mhx, mhy, rel]))
            if t.shape.top == "disc":
                if np.linalg.norm(corners, axis=1).max() > min(thx, thy):
                    continue
            elif np.abs(corners[:, 0]).max() > thx or np.abs(corners[:, 1]).max() > thy:
                continue
            world = t.rotation[:2, :2] @ local + t.position[:2]
            yaw = float(np.arctan2(np.sin(t.yaw + rel), np.cos(t.yaw + rel)))
            obj = PlacedObject(
                len(self.placed) + 1,
                shape,
                np.array([world[0], world[1], float(ext[2])]),
                yaw,
                support=t.id,
            )
            others = [p for p in self.placed if p.support == t.id]
            if any(rects_overlap(obj.rect, p.rect, 0.03) for p in others):
                continue
            self.placed.append(obj)
            return True
        return False


def furnish(room: Room, path_xy: np.ndarray, rng: np.random.Generator) -> tuple[PlacedObject, ...]:
    """Place 3 to 12 objects (as many as fit) in ``room`` around the camera path.

    path_xy: (N, 2) float64 densely sampled camera positions (x, y), world frame, metres.
    Returns the placed objects with ids 1..K in placement order; K may fall short of 3 in a
    cramped room, in which case the caller draws a new path or layout.
    """
    Lx, Ly, _ = room.size
    layout = Layout(room, np.asarray(path_xy, dtype=np.float64).reshape(-1, 2), rng)
    labels = draw_classes(rng, room.kind, Lx * Ly)
    for label in labels:
        if label == "monitor":
            layout.place_monitor()
        else:
            layout.place_floor(label)
    for _ in range(10):  # fill up with small things if large furniture did not fit
        if len(layout.placed) >= MIN_OBJECTS:
            break
        layout.place_floor("chair" if rng.random() < 0.5 else "trashbin", tries=100)
    return tuple(layout.placed)
