"""From rendered views to a scene: the 2D boxes of the visible objects, the 3D boxes, the
surface samples, and :class:`GeneratedScene` that holds them -- shared by every style.

Only the objects of the nine classes (ids >= 1 in the instance masks) get boxes; the room
(id 0) and the clutter of the broad style (ids <= -2) are seen, occlude and have depth, but are
never annotated.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import trimesh

from runtime.scene import Box2D, Frame, Object3D, write_scene
from synth.camera import CameraPath, make_intrinsics
from synth.layout import PlacedObject
from synth.render import RenderedFrame, visible_boxes, visible_ids
from synth.room import Room

MIN_VISIBLE_FRACTION = 0.005
"""A 2D box is kept when the object covers at least this fraction of the image..."""
MIN_VISIBLE_PIXELS = 50
"""...and at least this many pixels."""
STYLES = ("classic", "broad")
"""The generators: ``classic`` (the original look) and ``broad`` (much more variety)."""


def check_size(size: tuple[int, int]) -> tuple[int, int]:
    """(width, height) as ints; ValueError unless both lie within 16..4096 pixels."""
    try:
        width, height = (int(v) for v in size)
    except (TypeError, ValueError):
        raise ValueError(f"size must be (width, height) integers, got {size!r}") from None
    if width < 16 or height < 16 or width > 4096 or height > 4096:
        raise ValueError(f"size must lie within 16..4096 pixels per side, got {width}x{height}")
    return width, height


def scan_intrinsics(size: tuple[int, int], hfov_deg: float,
                    principal_offset: tuple[float, float]) -> np.ndarray:
    """(3, 3) float64 K of a (width, height) image of a scene's camera: ``hfov_deg`` wide,
    its principal point ``principal_offset`` from the centre in pixels of a 320 pixel wide
    image (scaled with the width). Both styles' layouts answer with it."""
    width, height = check_size(size)
    off = (principal_offset[0] * width / 320, principal_offset[1] * width / 320)
    return make_intrinsics((width, height), hfov_deg, off)


def check_style(style: str) -> str:
    """``style`` itself; ValueError unless it is one of STYLES."""
    if style not in STYLES:
        raise ValueError(f"style must be one of {', '.join(STYLES)}, got {style!r}")
    return style


@dataclass(frozen=True, eq=False)
class GeneratedScene:
    """One synthetic scene in memory.

    frames: posed frames with ``image`` (H, W, 3) uint8 RGB, ``depth`` (H, W) float32 metres
        (camera z), ``boxes2d`` of the visible objects; K (3, 3) and pose (4, 4) float64.
    annotations: the oriented 3D boxes (world frame, z up, metres) of the annotated objects
        (:func:`annotations_of`: the broad style's seen ones); objects: every placed object.
    instance_masks: (F, H, W) int16 owner seen at each pixel: object id >= 1, 0 = room,
        <= -2 = clutter (never annotated), -1 = nothing.
    scene_points: (N, 3) float32 samples of every surface (objects, clutter and room), world,
        metres.
    clutter: things that are no class (broad style), ids -2, -3, ...; style: the generator.
    """

    seed: int
    room: Room
    objects: tuple[PlacedObject, ...]
    annotations: tuple[Object3D, ...]
    frames: tuple[Frame, ...]
    instance_masks: np.ndarray
    scene_points: np.ndarray
    trajectory: CameraPath
    clutter: tuple[PlacedObject, ...] = ()
    style: str = "classic"

    @property
    def boxes(self) -> np.ndarray:
        """(N, 7) float64 ``[x, y, z, dx, dy, dz, yaw]`` of the objects, world frame."""
        return np.array([o.box for o in self.objects], dtype=np.float64).reshape(-1, 7)

    @property
    def poses(self) -> np.ndarray:
        """(F, 4, 4) float64 camera-to-world poses of the frames."""
        return np.stack([f.pose for f in self.frames])

    def meshes(self) -> dict[int, trimesh.Trimesh]:
        """Object id -> its mesh in the world frame, for the annotated objects."""
        annotated = {a.id for a in self.annotations}
        return {o.id: o.world_mesh() for o in self.objects if o.id in annotated}

    def write(self, root: str | Path, scene_id: str, color_format: str = "jpg") -> Path:
        """Write the scene directory (the FORMAT.md layout) with ``runtime.scene.write_scene``."""
        return write_scene(
            Path(root),
            scene_id,
            self.frames,
            objects=self.annotations,
            scene_points=self.scene_points,
            meshes=self.meshes(),
            color_format=color_format,
        )


def min_visible_pixels(size: tuple[int, int]) -> int:
    """Least visible pixels of an object that gets a 2D box in a (width, height) image."""
    width, height = size
    return max(MIN_VISIBLE_PIXELS, math.ceil(MIN_VISIBLE_FRACTION * width * height))


def make_frame(
    index: int,
    K: np.ndarray,
    pose: np.ndarray,
    size: tuple[int, int],
    view: RenderedFrame,
    labels: dict[int, str],
    min_pixels: int,
) -> Frame:
    """Frame ``index`` of a scene: the view's image and depth, and a 2D box (the extent of its
    visible pixels) per object id of ``labels`` seen on at least ``min_pixels`` pixels."""
    ids, boxes, _ = visible_boxes(view.instance, min_pixels)
    return Frame(
        frame_id=index,
        K=K,
        pose=pose,
        image_size=size,
        image=view.image,
        depth=view.depth,
        boxes2d=tuple(
            Box2D(labels[int(k)], (float(b[0]), float(b[1]), float(b[2]), float(b[3])))
            for k, b in zip(ids, boxes)
        ),
    )


def annotations_of(objects: Sequence[PlacedObject], seen: set[int] | None = None
                   ) -> tuple[Object3D, ...]:
    """The contract's 3D boxes of placed objects (world frame, metres, radians); with ``seen``
    only those whose id is in it (:func:`seen_object_ids`).

    An object no frame shows is not in the scan, as a real scan's annotation is made on what
    was scanned: the broad style annotates the seen objects only (its L-shaped rooms and camera
    paths leave about 40% of its objects unseen). The classic style annotates every object
    (about 2% of them unseen): it is frozen, with every figure published on it."""
    return tuple(
        Object3D(
            id=o.id,
            label=o.label,
            center=(float(box[0]), float(box[1]), float(box[2])),
            size=(float(box[3]), float(box[4]), float(box[5])),
            yaw=float(box[6]),
        )
        for o, box in ((o, o.box) for o in objects if seen is None or o.id in seen)
    )


def seen_object_ids(instance_masks: np.ndarray, min_pixels: int) -> set[int]:
    """The object ids (>= 1) that at least one frame's instance mask shows on ``min_pixels``
    pixels or more: those with a 2D box in some frame."""
    seen: set[int] = set()
    for mask in instance_masks:
        seen.update(int(k) for k in visible_ids(mask, min_pixels)[0])
    return seen


def sample_surface(
    vertices: np.ndarray, faces: np.ndarray, count: int, rng: np.random.Generator
) -> np.ndarray:
    """Area-uniform points on a triangle mesh.

    vertices: (V, 3) float64 world frame; faces: (F, 3) int. Returns (count, 3) float32.
    """
    tri = vertices[faces]  # (F, 3, 3)
    area = 0.5 * np.linalg.norm(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]), axis=1)
    cdf = np.cumsum(area)
    pick = np.searchsorted(cdf, rng.random(count) * cdf[-1], side="right")
    pick = np.minimum(pick, len(faces) - 1)
    r1, r2 = rng.random(count), rng.random(count)
    flip = r1 + r2 > 1
    r1[flip], r2[flip] = 1 - r1[flip], 1 - r2[flip]
    t = tri[pick]
    pts = t[:, 0] + r1[:, None] * (t[:, 1] - t[:, 0]) + r2[:, None] * (t[:, 2] - t[:, 0])
    return pts.astype(np.float32)
