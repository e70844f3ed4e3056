"""One scene of the broad style, deterministic by seed.

:func:`broad_layout` draws everything about a scene that does not depend on the image size
or the number of frames -- room, camera path, furniture, clutter, lights, sensor, field of
view -- and :func:`generate_broad_scene` renders it through the shared stages: ray casting
(``synth.render.trace_view``), broad shading and sensor, and ``synth.assemble`` for the 2D
boxes of the visible objects, the 3D boxes and the surface samples. The seed's random streams
are separate from the classic style's, so seed s gives unrelated scenes in the two styles.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from synth.assemble import (
    GeneratedScene,
    annotations_of,
    make_frame,
    min_visible_pixels,
    sample_surface,
    scan_intrinsics,
    seen_object_ids,
)
from synth.broad.camera import HFOV_RANGE_DEG, KeyframedPath, sample_broad_path
from synth.broad.layout import furnish_broad, place_clutter, wall_clutter
from synth.broad.look import BroadLighting, sample_broad_lighting, shade
from synth.broad.room import BroadRoom, make_broad_room
from synth.broad.sensor import Sensor, auto_gain, blur_streak, develop, sample_sensor
from synth.broad.textures import make_broad_bank
from synth.camera import frame_progress
from synth.layout import MIN_OBJECTS, PlacedObject
from synth.render import CameraModel, RenderedFrame, build_geometry, noise_buffer, trace_view

_STYLE_ENTROPY = 0xB70AD
"""Mixed into the seed so that the broad style's streams differ from the classic ones."""


def _streams(seed: int) -> list[np.random.Generator]:
    if int(seed) < 0:
        raise ValueError(f"seed must be non-negative, got {seed}")
    ss = np.random.SeedSequence([int(seed), _STYLE_ENTROPY])
    return [np.random.default_rng(s) for s in ss.spawn(9)]


@dataclass(frozen=True, eq=False)
class BroadSceneLayout:
    """Everything drawn for a broad scene before rendering.

    room: the room and its openings; trajectory: the scan path; objects: the furniture of the
    classes (ids 1..N); clutter: everything else (ids -2, -3, ...); lighting, sensor: the
    look; hfov_deg: horizontal field of view; principal_offset: (dx, dy) of the principal
    point from the image centre, pixels of a 320 pixel wide image (scaled with the width).
    """

    room: BroadRoom
    trajectory: KeyframedPath
    objects: tuple[PlacedObject, ...]
    clutter: tuple[PlacedObject, ...]
    lighting: BroadLighting
    sensor: Sensor
    hfov_deg: float
    principal_offset: tuple[float, float]

    def intrinsics(self, size: tuple[int, int]) -> np.ndarray:
        """(3, 3) float64 K of a (width, height) image."""
        return scan_intrinsics(size, self.hfov_deg, self.principal_offset)


def broad_layout(seed: int) -> BroadSceneLayout:
    """Room, path, furniture, clutter, lights and sensor of broad scene ``seed``."""
    rng_room, rng_cam, rng_layout, rng_clutter, _, rng_light, rng_sensor = _streams(seed)[:7]
    room = make_broad_room(rng_room)
    hfov = float(rng_cam.uniform(*HFOV_RANGE_DEG))
    offset = rng_cam.uniform(-3, 3, 2)
    dense = np.linspace(0.0, 1.0, 400)
    objects: tuple[PlacedObject, ...] = ()
    for _attempt in range(20):
        path = sample_broad_path(rng_cam, room)
        xy = path.positions(dense)[:, :2]
        before = wall_clutter(room, xy, rng_clutter)
        keep = np.concatenate([room.keep_out, before.keep_out])
        objects = furnish_broad(room, xy, rng_layout, keep)
        if len(objects) >= MIN_OBJECTS:
            break
    after = place_clutter(room, xy, objects, before, rng_clutter)
    lighting = sample_broad_lighting(rng_light, room, after.bulbs)
    sensor = sample_sensor(rng_sensor, lighting.mean_color)
    return BroadSceneLayout(
        room,
        path,
        objects,
        (*before.items, *after.items),
        lighting,
        sensor,
        hfov,
        (float(offset[0]), float(offset[1])),
    )


def generate_broad_scene(
    seed: int,
    frames: int,
    size: tuple[int, int],
    *,
    scene_points: int,
    shadows: bool = True,
) -> GeneratedScene:
    """Generate broad scene ``seed`` in memory (callers validate the arguments; see
    ``synth.generate.generate_scene``): ``frames`` frames of ``size`` (width, height),
    ``scene_points`` surface samples, shadows from the key light when ``shadows``."""
    width, height = size
    layout = broad_layout(seed)
    _, _, _, _, rng_tex, _, _, rng_noise, rng_pts = _streams(seed)
    K = layout.intrinsics(size)
    geom = build_geometry(layout.room.room, (*layout.objects, *layout.clutter))
    textures = make_broad_bank(rng_tex)
    s = frame_progress(frames)
    poses = layout.trajectory.poses(s)
    before = layout.trajectory.poses(np.clip(s - 1.0 / max(frames - 1, 1), 0.0, 1.0))
    camera = CameraModel.create(K, size)
    noise = noise_buffer(rng_noise, camera)
    labels = {o.id: o.label for o in layout.objects}
    min_pixels = min_visible_pixels(size)
    out_frames = []
    masks = np.zeros((frames, height, width), dtype=np.int16)
    gain: float | None = None
    for i, pose in enumerate(poses):
        hits = trace_view(geom, camera, pose)
        radiance = shade(geom, hits, textures, layout.lighting, size, shadows)
        gain = auto_gain(radiance, layout.sensor, gain)
        streak = (0.0, 0.0)
        if layout.sensor.shutter > 0:
            depth = float(np.median(hits.depth[::97])) if hits.hit.any() else 2.0
            streak = blur_streak(K, before[i], pose, depth, layout.sensor.shutter)
        image = develop(radiance, layout.sensor, camera, gain, streak, rng_noise, noise)
        view = RenderedFrame(image, hits.depth.reshape(height, width), hits.instance(geom, size))
        masks[i] = view.instance
        out_frames.append(make_frame(i, K, pose, size, view, labels, min_pixels))
    points = (
        sample_surface(geom.vertices, geom.faces, scene_points, rng_pts)
        if scene_points
        else np.zeros((0, 3), dtype=np.float32)
    )
    return GeneratedScene(
        seed=int(seed),
        room=layout.room.room,
        objects=layout.objects,
        annotations=annotations_of(layout.objects, seen_object_ids(masks, min_pixels)),
        frames=tuple(out_frames),
        instance_masks=masks,
        scene_points=points,
        trajectory=layout.trajectory,
        clutter=layout.clutter,
        style="broad",
    )
