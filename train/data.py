"""Training data: scene directories (the contract) cached at network resolution, and the
samples the three stages draw from them, with the 2D-box augmentation the deployed model
needs to cope with a real 2D detector (jitter, drops, spurious boxes) or none at all.
"""

from __future__ import annotations

import json
import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from tqdm import tqdm

from runtime.boxes import move_boxes, rotation_z
from runtime.keyframes import select_keyframes
from runtime.parallel import process_map
from runtime.preprocess import depth_on_color_grid, images_to_tensor, resize_image, scale_boxes
from runtime.scene import CLASSES, read_scene, scale_intrinsics
from train.config import ModelConfig

CACHE_VERSION = 1
SCENE_POINTS = 40000


@dataclass(frozen=True)
class CachedScene:
    """One scene at network resolution.

    images: (N, h, w, 3) uint8 RGB at the network size; depth: (N, h/s, w/s) float32 metres
    at feature resolution; K: (3, 3) of the network image; poses: (N, 4, 4) camera-to-world;
    boxes: per frame (M_f, 4) float32 network pixels, labels per frame (M_f,) int64;
    gt_boxes: (M, 7); gt_labels: (M,); surface: (S, 3) float32 ground-truth surface samples.
    """

    scene_id: str
    images: np.ndarray
    depth: np.ndarray
    K: np.ndarray
    poses: np.ndarray
    boxes: tuple[np.ndarray, ...]
    labels: tuple[np.ndarray, ...]
    gt_boxes: np.ndarray
    gt_labels: np.ndarray
    surface: np.ndarray

    @property
    def num_frames(self) -> int:
        return int(self.images.shape[0])


def _cache_one(args: tuple[str, str, tuple[int, int], int]) -> str:
    scene_dir, out, size, stride = args
    scene = read_scene(scene_dir)
    fw, fh = size[0] // stride, size[1] // stride
    images, depth, poses, boxes, labels = [], [], [], [], []
    K = None
    for f in scene.frames:
        img = f.color()
        images.append(resize_image(img, size))
        d = f.depth_m()
        if d is None:
            raise ValueError(f"{scene_dir}: frame {f.frame_id} has no depth; training needs it")
        depth.append(depth_on_color_grid(d, f.depth_K, f.K, f.image_size, (fw, fh)))
        sx, sy = size[0] / f.image_size[0], size[1] / f.image_size[1]
        K = scale_intrinsics(f.K, sx, sy)
        poses.append(f.pose)
        b = f.boxes2d or ()
        boxes.append(scale_boxes(np.array([x.bbox for x in b]).reshape(-1, 4), sx, sy))
        labels.append(np.array([x.class_id for x in b], dtype=np.int64))
    gt_boxes, gt_labels = scene.gt_boxes()
    pts = scene.scene_points()
    pts = np.zeros((0, 3), np.float32) if pts is None else pts
    if len(pts) > SCENE_POINTS:
        pts = pts[np.random.default_rng(0).choice(len(pts), SCENE_POINTS, replace=False)]
    counts = np.array([len(b) for b in boxes], dtype=np.int64)
    np.savez(
        out,
        version=CACHE_VERSION,
        scene_id=scene.scene_id,
        images=np.stack(images),
        depth=np.stack(depth).astype(np.float16),
        K=K,
        poses=np.stack(poses),
        boxes=np.concatenate(boxes).astype(np.float32),
        labels=np.concatenate(labels),
        counts=counts,
        gt_boxes=gt_boxes,
        gt_labels=gt_labels,
        surface=pts.astype(np.float32),
    )
    return out


def build_cache(data: Path, split: str, cfg: ModelConfig, workers: int = 2) -> Path:
    """Cache every scene of ``data/<split>`` at the model's image size; returns the cache dir.

    Reuses what is there when the size matches (a ``cache.json`` records it).
    """
    src = data / split
    if not src.is_dir():
        raise ValueError(f"{src}: no such split (run `scatterdet synth --out {data}` first)")
    dst = data / "cache" / f"{split}_{cfg.image_size[0]}x{cfg.image_size[1]}"
    dst.mkdir(parents=True, exist_ok=True)
    scenes = sorted(p for p in src.iterdir() if p.is_dir())
    todo = [(str(p), str(dst / f"{p.name}.npz"), cfg.image_size, cfg.feature_stride)
            for p in scenes if not (dst / f"{p.name}.npz").exists()]
    if todo:
        for _ in tqdm(process_map(_cache_one, todo, workers), total=len(todo),
                      desc=f"cache {split}", unit="scene"):
            pass
    (dst / "cache.json").write_text(json.dumps({"version": CACHE_VERSION,
                                                "scenes": [p.name for p in scenes]}))
    return dst


def load_cached(path: Path) -> CachedScene:
    z = np.load(path)
    if int(z["version"]) != CACHE_VERSION:
        raise ValueError(f"{path}: cache version {int(z['version'])}, expected {CACHE_VERSION}")
    counts = z["counts"]
    splits = np.cumsum(counts)[:-1]
    return CachedScene(
        scene_id=str(z["scene_id"]),
        images=z["images"],
        depth=z["depth"].astype(np.float32),
        K=z["K"],
        poses=z["poses"],
        boxes=tuple(np.split(z["boxes"], splits)),
        labels=tuple(np.split(z["labels"], splits)),
        gt_boxes=z["gt_boxes"],
        gt_labels=z["gt_labels"],
        surface=z["surface"],
    )


def load_split(cache_dir: Path) -> list[CachedScene]:
    files = sorted(cache_dir.glob("*.npz"))
    if not files:
        raise ValueError(f"{cache_dir}: no cached scenes")
    return [load_cached(p) for p in tqdm(files, desc=f"load {cache_dir.name}", unit="scene")]


def class_mean_sizes(scenes: Sequence[CachedScene]) -> tuple[tuple[float, float, float], ...]:
    """Mean (dx, dy, dz) per class over the scenes' ground truth (VoteNet's size anchors)."""
    boxes = np.concatenate([s.gt_boxes for s in scenes]).reshape(-1, 7)
    labels = np.concatenate([s.gt_labels for s in scenes])
    out = []
    from train.config import DEFAULT_MEAN_SIZES

    for c in range(len(CLASSES)):
        sel = boxes[labels == c, 3:6]
        out.append(tuple(float(v) for v in sel.mean(0)) if len(sel) else DEFAULT_MEAN_SIZES[c])
    return tuple(out)  # type: ignore[return-value]


@dataclass(frozen=True)
class Sample:
    """One training sample: F keyframes of a scene, augmented.

    images: (F, 3, h, w) float32 in [0, 1]; depth: (F, h/s, w/s) metres; K: (3, 3) network
    image; poses: (F, 4, 4); boxes/labels: per frame, network pixels, or None (no 2D boxes);
    gt_boxes: (M, 7); gt_labels: (M,); surface: (S, 3); frames: (F,) int64 indices of the
    keyframes in the scene (empty for stage-1 batches).
    """

    images: np.ndarray
    depth: np.ndarray
    K: np.ndarray
    poses: np.ndarray
    boxes: tuple[np.ndarray, ...] | None
    labels: tuple[np.ndarray, ...] | None
    gt_boxes: np.ndarray
    gt_labels: np.ndarray
    surface: np.ndarray
    frames: np.ndarray = field(default_factory=lambda: np.zeros(0, np.int64))


def augment_boxes(
    boxes: np.ndarray, labels: np.ndarray, size: tuple[int, int], rng: np.random.Generator,
    jitter: float, drop: float, spurious: float, num_classes: int,
) -> tuple[np.ndarray, np.ndarray]:
    """Make ground-truth 2D boxes look like a 2D detector's: jitter each side by up to
    ``jitter`` of the box size, drop each with probability ``drop``, add Poisson(spurious)
    random boxes of random classes. boxes: (M, 4) pixels of an image of ``size`` (w, h)."""
    w, h = size
    keep = rng.random(len(boxes)) >= drop
    b = boxes[keep].astype(np.float32).copy()
    lab = labels[keep].copy()
    if len(b):
        bw = (b[:, 2] - b[:, 0])[:, None]
        bh = (b[:, 3] - b[:, 1])[:, None]
        scale = np.concatenate([bw, bh, bw, bh], axis=1)
        b += rng.uniform(-jitter, jitter, b.shape).astype(np.float32) * scale
    n_spur = rng.poisson(spurious)
    if n_spur:
        x0 = rng.uniform(0, w * 0.8, n_spur)
        y0 = rng.uniform(0, h * 0.8, n_spur)
        bw = rng.uniform(0.1, 0.4, n_spur) * w
        bh = rng.uniform(0.1, 0.4, n_spur) * h
        sp = np.stack([x0, y0, x0 + bw, y0 + bh], axis=1).astype(np.float32)
        b = np.concatenate([b, sp])
        lab = np.concatenate([lab, rng.integers(0, num_classes, n_spur)])
    b[:, [0, 2]] = np.clip(b[:, [0, 2]], 0, w)
    b[:, [1, 3]] = np.clip(b[:, [1, 3]], 0, h)
    ok = (b[:, 2] - b[:, 0] >= 1) & (b[:, 3] - b[:, 1] >= 1)
    return b[ok], lab[ok]


def world_augmentation(rng: np.random.Generator, rotation: float, flip: bool) -> np.ndarray:
    """A random (4, 4) motion of the world: a mirror of the y axis with probability 1/2 (when
    ``flip``), a turn about +z uniform in +-``rotation`` radians, a horizontal shift of up to
    1 m. Gravity stays along z. The mirror makes the matrix improper (det -1): points,
    geometry vectors and boxes move under it alike (``train.feature_bank``), camera poses do
    not stay rigid, so :func:`make_sample` asks for no mirror."""
    M = np.eye(4)
    if flip and rng.random() < 0.5:
        M[1, 1] = -1.0
    angle = float(rng.uniform(-rotation, rotation)) if rotation > 0 else 0.0
    turn = rotation_z(angle)
    turn[:2, 3] = rng.uniform(-1.0, 1.0, 2)
    return turn @ M


def make_sample(
    scene: CachedScene, num_frames: int, rng: np.random.Generator, *, cfg: ModelConfig,
    no_box_fraction: float = 0.0, jitter: float = 0.0, drop: float = 0.0,
    spurious: float = 0.0, rotation: float = math.pi,
) -> Sample:
    """Draw keyframes by the paper's rule (frames with boxes, enough ego-motion) from a random
    subset of the scene's frames, then augment boxes and turn the world frame
    (:func:`world_augmentation` without its mirror, which would leave no rigid camera pose;
    ``rotation=0`` leaves the world as it is)."""
    n = scene.num_frames
    pool = np.sort(rng.choice(n, size=max(min(n, int(round(n * 0.8))), 1), replace=False))
    has_boxes = np.array([len(scene.boxes[i]) > 0 for i in pool])
    keys = pool[select_keyframes(scene.poses[pool], has_boxes, num_frames)]
    poses = scene.poses[keys].astype(np.float64)
    gt_boxes = scene.gt_boxes.astype(np.float64).copy()
    surface = scene.surface
    if rotation > 0:
        M = world_augmentation(rng, rotation, False)
        poses = np.einsum("ij,njk->nik", M, poses)
        gt_boxes = move_boxes(gt_boxes, M)
        surface = (surface @ M[:3, :3].T + M[:3, 3]).astype(np.float32)
    size = (scene.images.shape[2], scene.images.shape[1])
    boxes: tuple[np.ndarray, ...] | None
    labels: tuple[np.ndarray, ...] | None
    if rng.random() < no_box_fraction:
        boxes, labels = None, None
    else:
        pairs = [augment_boxes(scene.boxes[i], scene.labels[i], size, rng, jitter, drop,
                               spurious, cfg.num_classes) for i in keys]
        boxes = tuple(p[0] for p in pairs)
        labels = tuple(p[1] for p in pairs)
    images = images_to_tensor(scene.images[keys])
    return Sample(images=images, depth=scene.depth[keys], K=scene.K, poses=poses, boxes=boxes,
                  labels=labels, gt_boxes=gt_boxes, gt_labels=scene.gt_labels.copy(),
                  surface=surface, frames=np.asarray(keys, np.int64))


def photometric(image: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """A random change of look that leaves the geometry alone, for the image stage's training:
    brightness, contrast, saturation and per-channel gain (lights and materials), then with
    probability 1/3 each a Gaussian blur (focus, motion) and sensor noise.

    image: (H, W, 3) uint8 RGB -> (H, W, 3) uint8.
    """
    import cv2

    x = image.astype(np.float32)
    mean = x.mean()
    x = (x - mean) * rng.uniform(0.7, 1.3) + mean * rng.uniform(0.7, 1.3)  # contrast, brightness
    grey = x.mean(axis=2, keepdims=True)
    x = grey + (x - grey) * rng.uniform(0.6, 1.4)  # saturation
    x = x * rng.uniform(0.9, 1.1, size=3).astype(np.float32)  # white balance
    if rng.random() < 1 / 3:
        x = cv2.GaussianBlur(x, (0, 0), sigmaX=float(rng.uniform(0.4, 1.2)))
    if rng.random() < 1 / 3:
        x = x + rng.normal(0.0, rng.uniform(2.0, 8.0), size=x.shape).astype(np.float32)
    return np.clip(x, 0, 255).astype(np.uint8)
