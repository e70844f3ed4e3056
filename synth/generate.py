"""Generate synthetic ScanNet-like scenes and datasets, written through ``runtime.scene``.

``generate_scene(seed)`` builds one scene in memory: a room, 3-12 objects of the nine classes,
a handheld camera path, and per frame a colour image, a depth map, a pose and the 2D boxes of
the visible objects; plus the oriented 3D boxes, world-frame meshes and surface samples.
``generate_dataset(out, scenes, seed)`` writes ``out/train/<id>/``, ``out/val/<id>/`` and
``out/splits.json`` in parallel worker processes. Everything is deterministic by seed: scene
``i`` of split ``s`` gets its own seed from (seed, s, i) whatever the worker count.

``style`` picks the generator: ``"classic"`` (this module's rooms, furniture, lights and
camera; unchanged since the first datasets) or ``"broad"`` (``synth.broad``: more furniture
grammars, materials, lights, camera paths and sensors, clutter, L-shaped rooms). A dataset
records its style in ``splits.json``, and ``extend_dataset`` keeps it.
"""

from __future__ import annotations

import json
import os
import shutil
import time
from collections import Counter
from collections.abc import Sequence
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np

from runtime.parallel import process_map
from synth.assemble import (
    STYLES,
    GeneratedScene,
    annotations_of,
    check_size,
    check_style,
    make_frame,
    min_visible_pixels,
    sample_surface,
    scan_intrinsics,
)
from synth.broad.scene import generate_broad_scene
from synth.camera import (
    HFOV_RANGE_DEG,
    Trajectory,
    frame_progress,
    sample_trajectory,
)
from synth.layout import MIN_OBJECTS, PlacedObject, furnish
from synth.materials import make_texture_bank
from synth.render import (
    CameraModel,
    build_geometry,
    noise_buffer,
    render_frame,
    sample_lighting,
)
from synth.room import Room, make_room

DEFAULT_FRAMES = 50
DEFAULT_SIZE = (320, 240)
DEFAULT_SCENE_POINTS = 100_000
SPLITS = ("train", "val")


@dataclass(frozen=True)
class DatasetSummary:
    """What generate_dataset wrote and how fast.

    train, val: scene ids per split; objects_per_class: total objects of each class;
    seconds: wall time; scenes_per_minute: scenes / (seconds / 60); style: the generator.
    """

    out: Path
    train: tuple[str, ...]
    val: tuple[str, ...]
    frames: int
    size: tuple[int, int]
    seed: int
    workers: int
    seconds: float
    objects_per_class: dict[str, int] = field(default_factory=dict)
    boxes2d: int = 0
    style: str = "classic"

    @property
    def scenes(self) -> int:
        return len(self.train) + len(self.val)

    @property
    def scenes_per_minute(self) -> float:
        return 60.0 * self.scenes / max(self.seconds, 1e-9)


def scene_seed(seed: int, split: str, index: int) -> int:
    """The seed of scene ``index`` of ``split``: a 63-bit integer derived from all three."""
    if split not in SPLITS:
        raise ValueError(f"split must be one of {SPLITS}, got {split!r}")
    if seed < 0 or index < 0:
        raise ValueError(f"seed and index must be non-negative, got {seed}, {index}")
    ss = np.random.SeedSequence([seed, SPLITS.index(split), index])
    return int(ss.generate_state(1, dtype=np.uint64)[0] >> np.uint64(1))


@dataclass(frozen=True, eq=False)
class SceneLayout:
    """The geometry of a scene before rendering: room, furniture and camera.

    hfov_deg: horizontal field of view; principal_offset: (dx, dy) of the principal point
    from the image centre, in pixels of a 320 pixel wide image (scaled with the width).
    """

    room: Room
    objects: tuple[PlacedObject, ...]
    trajectory: Trajectory
    hfov_deg: float
    principal_offset: tuple[float, float]

    def intrinsics(self, size: tuple[int, int]) -> np.ndarray:
        """(3, 3) float64 K of a (width, height) image."""
        return scan_intrinsics(size, self.hfov_deg, self.principal_offset)


def _streams(seed: int) -> list[np.random.Generator]:
    if int(seed) < 0:
        raise ValueError(f"seed must be non-negative, got {seed}")
    return [np.random.default_rng(s) for s in np.random.SeedSequence(int(seed)).spawn(7)]


def scene_layout(seed: int) -> SceneLayout:
    """Room, objects and camera path of scene ``seed`` (independent of image size and frames)."""
    rng_room, rng_cam, rng_layout = _streams(seed)[:3]
    room = make_room(rng_room)
    hfov = float(rng_cam.uniform(*HFOV_RANGE_DEG))
    offset = rng_cam.uniform(-2, 2, 2)
    dense = np.linspace(0.0, 1.0, 400)
    objects: tuple[PlacedObject, ...] = ()
    for _attempt in range(20):
        trajectory = sample_trajectory(rng_cam, room.size)
        objects = furnish(room, trajectory.positions(dense)[:, :2], rng_layout)
        if len(objects) >= MIN_OBJECTS:
            break
    return SceneLayout(room, objects, trajectory, hfov, (float(offset[0]), float(offset[1])))


def generate_scene(
    seed: int,
    frames: int = DEFAULT_FRAMES,
    size: tuple[int, int] = DEFAULT_SIZE,
    *,
    scene_points: int = DEFAULT_SCENE_POINTS,
    shadows: bool = True,
    style: str = "classic",
) -> GeneratedScene:
    """Generate one scene in memory, deterministically from ``seed`` (a non-negative int).

    frames: number of frames along the camera path; size: (width, height) pixels;
    scene_points: number of surface samples; shadows: cast shadow rays (for the first light;
    the broad style for its key light); style: one of STYLES (the same seed gives unrelated
    scenes in different styles).
    """
    if frames < 1:
        raise ValueError(f"frames must be at least 1, got {frames}")
    if scene_points < 0:
        raise ValueError(f"scene_points must be non-negative, got {scene_points}")
    width, height = check_size(size)
    if check_style(style) == "broad":
        return generate_broad_scene(
            seed, frames, (width, height), scene_points=scene_points, shadows=shadows
        )
    layout = scene_layout(seed)
    room, objects, trajectory = layout.room, layout.objects, layout.trajectory
    K = layout.intrinsics((width, height))
    rng_tex, rng_light, rng_noise, rng_pts = _streams(seed)[3:]
    geom = build_geometry(room, objects)
    textures = make_texture_bank(rng_tex)
    lighting = sample_lighting(rng_light, room)
    if not shadows:
        lighting = replace(lighting, shadows=False)
    poses = trajectory.poses(frame_progress(frames))
    camera = CameraModel.create(K, (width, height))
    noise = noise_buffer(rng_noise, camera)
    labels = {o.id: o.label for o in objects}
    min_pixels = min_visible_pixels((width, height))
    out_frames = []
    masks = np.zeros((frames, height, width), dtype=np.int16)
    for i, pose in enumerate(poses):
        view = render_frame(geom, textures, lighting, camera, pose, rng_noise, noise)
        masks[i] = view.instance
        out_frames.append(make_frame(i, K, pose, (width, height), view, labels, min_pixels))
    points = (
        sample_surface(geom.vertices, geom.faces, scene_points, rng_pts)
        if scene_points
        else np.zeros((0, 3), dtype=np.float32)
    )
    return GeneratedScene(
        seed=int(seed),
        room=room,
        objects=objects,
        annotations=annotations_of(objects),
        frames=tuple(out_frames),
        instance_masks=masks,
        scene_points=points,
        trajectory=trajectory,
    )


@dataclass(frozen=True)
class _Job:
    out: Path
    split: str
    scene_id: str
    seed: int
    frames: int
    size: tuple[int, int]
    style: str = "classic"


@dataclass(frozen=True)
class _Done:
    split: str
    scene_id: str
    labels: tuple[str, ...]
    boxes2d: int
    seconds: float


def _run_job(job: _Job) -> _Done:
    start = time.perf_counter()
    scene = generate_scene(job.seed, job.frames, job.size, style=job.style)
    root = job.out / job.split / job.scene_id
    if root.exists():
        shutil.rmtree(root)  # no stale frames from an earlier, longer run
    scene.write(root, job.scene_id)
    return _Done(
        split=job.split,
        scene_id=job.scene_id,
        labels=tuple(o.label for o in scene.annotations),
        boxes2d=sum(len(f.boxes2d or ()) for f in scene.frames),
        seconds=time.perf_counter() - start,
    )


def generate_dataset(
    out: Path,
    scenes: int,
    seed: int,
    frames: int = DEFAULT_FRAMES,
    size: tuple[int, int] = DEFAULT_SIZE,
    val_fraction: float = 0.2,
    workers: int = 2,
    progress: bool = True,
    style: str = "classic",
) -> DatasetSummary:
    """Generate ``scenes`` scenes into ``out/train/<id>/`` and ``out/val/<id>/``.

    The last ``round(scenes * val_fraction)`` scene ids go to val. Scene ids are
    ``synth_000000`` upwards across both splits; scene ``i`` of a split is seeded by
    ``scene_seed(seed, split, i)``. ``out/splits.json`` lists the ids of each split and the
    generator's settings (seed, frames, size, style). workers: processes (1 = in this
    process); progress: a tqdm bar on stderr; style: one of STYLES.
    """
    out = Path(out)
    if scenes < 1:
        raise ValueError(f"scenes must be at least 1, got {scenes}")
    if seed < 0:
        raise ValueError(f"seed must be non-negative, got {seed}")
    if frames < 1:
        raise ValueError(f"frames must be at least 1, got {frames}")
    if not 0.0 <= val_fraction < 1.0:
        raise ValueError(f"val_fraction must lie in [0, 1), got {val_fraction}")
    if workers < 1:
        raise ValueError(f"workers must be at least 1, got {workers}")
    size = check_size(size)
    style = check_style(style)
    n_val = int(round(scenes * val_fraction))
    n_train = scenes - n_val
    jobs = [
        _Job(out, "train", f"synth_{i:06d}", scene_seed(seed, "train", i), frames, size, style)
        for i in range(n_train)
    ] + [
        _Job(out, "val", f"synth_{n_train + j:06d}", scene_seed(seed, "val", j), frames, size,
             style)
        for j in range(n_val)
    ]
    return _run_jobs(out, jobs, (), (), seed, frames, size, workers, progress, style)


def _run_jobs(out: Path, jobs: list[_Job], train_before: Sequence[str],
              val_before: Sequence[str], seed: int, frames: int, size: tuple[int, int],
              workers: int, progress: bool, style: str) -> DatasetSummary:
    """Render ``jobs`` into ``out`` and write ``out/splits.json``: the ids of each split that
    were there before, then the new ones. The summary counts the new scenes only."""
    out.mkdir(parents=True, exist_ok=True)
    from tqdm import tqdm

    start = time.perf_counter()
    done: list[_Done] = []
    with tqdm(total=len(jobs), unit="scene", desc="synth", disable=not progress) as bar:
        for d in process_map(_run_job, jobs, workers, ordered=False):
            done.append(d)
            bar.update(1)
    seconds = time.perf_counter() - start
    train = tuple(j.scene_id for j in jobs if j.split == "train")
    val = tuple(j.scene_id for j in jobs if j.split == "val")
    counts = Counter(label for d in done for label in d.labels)
    splits = {
        "train": [*train_before, *train],
        "val": [*val_before, *val],
        "generator": "synth",
        "seed": seed,
        "frames": frames,
        "size": list(size),
        "style": style,
    }
    tmp = out / f".splits.json.{os.getpid()}"
    tmp.write_text(json.dumps(splits, indent=1))
    tmp.replace(out / "splits.json")
    from synth.shapes import CLASSES

    return DatasetSummary(
        out=out,
        train=train,
        val=val,
        frames=frames,
        size=size,
        seed=seed,
        workers=workers,
        seconds=seconds,
        objects_per_class={c: counts.get(c, 0) for c in CLASSES},
        boxes2d=sum(d.boxes2d for d in done),
        style=style,
    )


def extend_dataset(out: Path, scenes: int, workers: int = 2,
                   progress: bool = True) -> DatasetSummary:
    """Add ``scenes`` train scenes to the dataset that :func:`generate_dataset` wrote at ``out``.

    The seed, frame count, image size and style come from ``out/splits.json`` (a dataset
    written before styles existed is ``classic``); the k-th new scene is
    train scene ``n + k`` of that seed (``n`` the train scenes already there), so extending is
    deterministic, and its id continues after the highest id in either split. The val split
    is left as it is, which keeps every figure measured on it comparable.
    """
    out = Path(out)
    path = out / "splits.json"
    if scenes < 1:
        raise ValueError(f"scenes must be at least 1, got {scenes}")
    if workers < 1:
        raise ValueError(f"workers must be at least 1, got {workers}")
    try:
        meta = json.loads(path.read_text())
    except FileNotFoundError:
        raise ValueError(f"{path}: no such file (extend a dataset that `scatterdet synth` "
                         "wrote)") from None
    except json.JSONDecodeError as exc:
        raise ValueError(f"{path}: not valid JSON ({exc})") from None
    if not isinstance(meta, dict) or meta.get("generator") != "synth":
        raise ValueError(f"{path}: field 'generator' is not 'synth': only a dataset this "
                         "generator wrote can be extended")
    for key in ("seed", "frames"):
        if not isinstance(meta.get(key), int) or isinstance(meta.get(key), bool):
            raise ValueError(f"{path}: field {key!r} must be an integer, got {meta.get(key)!r}")
    ids: dict[str, list[str]] = {}
    for split in SPLITS:
        v = meta.get(split)
        if not isinstance(v, list) or not all(isinstance(x, str) for x in v):
            raise ValueError(f"{path}: field {split!r} must be a list of scene ids")
        ids[split] = v
    size_v = meta.get("size")
    if not isinstance(size_v, list) or len(size_v) != 2:
        raise ValueError(f"{path}: field 'size' must be [width, height], got {size_v!r}")
    size = check_size((size_v[0], size_v[1]))
    style = meta.get("style", "classic")
    if style not in STYLES:
        raise ValueError(f"{path}: field 'style' must be one of {', '.join(STYLES)}, "
                         f"got {style!r}")
    seed, frames = int(meta["seed"]), int(meta["frames"])
    numbers = [int(x[len("synth_"):]) for x in ids["train"] + ids["val"]
               if x.startswith("synth_") and x[len("synth_"):].isdigit()]
    first_id = max(numbers, default=-1) + 1
    n = len(ids["train"])
    jobs = [_Job(out, "train", f"synth_{first_id + k:06d}", scene_seed(seed, "train", n + k),
                 frames, size, style) for k in range(scenes)]
    return _run_jobs(out, jobs, ids["train"], ids["val"], seed, frames, size, workers, progress,
                     style)
