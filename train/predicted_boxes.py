"""The 2D boxes a bundle's 2D detector finds on the training scenes, for stage 3 to learn on.

Ground-truth 2D boxes degraded at random (``train.data.augment_boxes``) are not what the 3D
stages see when a user gives images alone: the bundle's 2D detector misses objects, confuses
classes that look alike (table and cabinet, monitor and bookshelf), and finds boxes on
structure and clutter, and its errors agree across the views of one object. This module runs
the detector on every frame of a cached split, exactly as ``sdk.Detector.detect`` runs it on
keyframes (the same graph, decoding and threshold), and stores one file per scene; the feature
bank then makes some of each scene's draws with these boxes (``TrainConfig.bank_predicted_draws``).

  python -m train.predicted_boxes BUNDLE --data data/synth --out runs/pred2d [--split train]
"""

from __future__ import annotations

import argparse
import dataclasses
from collections.abc import Sequence
from pathlib import Path

import numpy as np
from tqdm import tqdm

from runtime.preprocess import images_to_tensor
from train.data import CachedScene

PREDICTED_VERSION = 1


def predict_scene(detector: object, scene: CachedScene, score_threshold: float | None = None,
                  chunk: int = 25) -> tuple[list[np.ndarray], list[np.ndarray],
                                            list[np.ndarray]]:
    """Per frame of ``scene``: the bundle's 2D boxes (M, 4) float32 network pixels, labels
    (M,) int64 and scores (M,) float32. ``detector``: an ``sdk.Detector`` whose bundle has
    the ``detector2d`` stage; ``score_threshold``: default the bundle's."""
    pipe = detector.pipeline  # type: ignore[attr-defined]
    boxes: list[np.ndarray] = []
    labels: list[np.ndarray] = []
    scores: list[np.ndarray] = []
    for s in range(0, scene.num_frames, chunk):
        images = images_to_tensor(scene.images[s:s + chunk])
        found, _ = pipe.detect_boxes2d(images, pipe.encode([images]),
                                       score_threshold=score_threshold)
        for fb in found:
            boxes.append(fb.boxes.astype(np.float32).reshape(-1, 4))
            labels.append(fb.labels.astype(np.int64).reshape(-1))
            scores.append(fb.scores.astype(np.float32).reshape(-1))
    return boxes, labels, scores


def save_predicted(path: Path, boxes: Sequence[np.ndarray], labels: Sequence[np.ndarray],
                   scores: Sequence[np.ndarray], threshold: float) -> None:
    tmp = path.with_name(path.name + ".tmp.npz")
    np.savez(tmp, version=np.array(PREDICTED_VERSION), threshold=np.array(threshold),
             counts=np.array([len(b) for b in boxes], np.int64),
             boxes=np.concatenate([np.zeros((0, 4), np.float32), *boxes]),
             labels=np.concatenate([np.zeros(0, np.int64), *labels]),
             scores=np.concatenate([np.zeros(0, np.float32), *scores]))
    tmp.replace(path)


def with_predicted(scene: CachedScene, folder: Path) -> CachedScene:
    """``scene`` with its 2D boxes replaced by the predicted ones stored in ``folder``.
    ValueError naming the file when they are missing or do not fit the scene."""
    path = folder / f"{scene.scene_id}.npz"
    if not path.is_file():
        raise ValueError(f"{path}: no predicted 2D boxes for scene {scene.scene_id} (run "
                         f"`python -m train.predicted_boxes BUNDLE --out {folder}`)")
    with np.load(path) as z:
        if int(z["version"]) != PREDICTED_VERSION:
            raise ValueError(f"{path}: field 'version' is {int(z['version'])}, this code "
                             f"reads {PREDICTED_VERSION}")
        counts = z["counts"]
        if len(counts) != scene.num_frames:
            raise ValueError(f"{path}: field 'counts' has {len(counts)} frames, the scene "
                             f"{scene.num_frames}")
        ends = np.cumsum(counts)[:-1]
        boxes = tuple(np.split(z["boxes"].astype(np.float32), ends))
        labels = tuple(np.split(z["labels"].astype(np.int64), ends))
    return dataclasses.replace(scene, boxes=boxes, labels=labels)


def predict_split(bundle: Path, cache_dir: Path, folder: Path,
                  score_threshold: float | None = None, progress: bool = True,
                  shard: tuple[int, int] = (0, 1), threads: int | None = None) -> int:
    """Predicted 2D boxes of every scene cached in ``cache_dir`` (``train.data.build_cache``;
    ``shard=(k, n)``: the scenes ``i % n == k``, each read only when its turn comes) into
    ``folder``, one .npz per scene; scenes already there are kept. Returns how many were
    computed."""
    from sdk.detector import Detector
    from train.data import load_cached

    det = Detector(bundle, threads=threads)
    if not det.pipeline.has_detector2d:
        raise ValueError(f"{bundle}: the bundle has no 'detector2d' stage")
    thr = (det.pipeline.detector2d.score_threshold  # type: ignore[union-attr]
           if score_threshold is None else float(score_threshold))
    folder.mkdir(parents=True, exist_ok=True)
    done = 0
    files = sorted(cache_dir.glob("*.npz"))
    for i, file in enumerate(tqdm(files, desc="2D boxes", unit="scene", disable=not progress)):
        path = folder / file.name
        if i % shard[1] != shard[0] or path.exists():
            continue
        save_predicted(path, *predict_scene(det, load_cached(file), thr), threshold=thr)
        done += 1
    return done


def main(argv: Sequence[str] | None = None) -> None:
    import subprocess
    import sys

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("bundle", type=Path, help="a bundle with the detector2d stage")
    ap.add_argument("--data", type=Path, default=Path("data/synth"))
    ap.add_argument("--split", default="train")
    ap.add_argument("--out", type=Path, required=True, help="folder of per-scene .npz files")
    ap.add_argument("--threshold", type=float, default=None,
                    help="least score of a box kept (default: the bundle's)")
    ap.add_argument("--workers", type=int, default=2, help="processes side by side")
    ap.add_argument("--shard", default="", help=argparse.SUPPRESS)  # K/N: one worker
    args = ap.parse_args(argv)

    from runtime.bundle import load_bundle
    from train.config import ModelConfig
    from train.data import build_cache

    size = tuple(load_bundle(args.bundle).glue.image_size)
    cache = build_cache(args.data, args.split,
                        dataclasses.replace(ModelConfig(), image_size=size))
    if not args.shard and args.workers > 1:
        extra = ["--threshold", str(args.threshold)] if args.threshold is not None else []
        procs = [subprocess.Popen([sys.executable, "-m", "train.predicted_boxes",
                                   str(args.bundle), "--data", str(args.data), "--split",
                                   args.split, "--out", str(args.out), "--shard",
                                   f"{k}/{args.workers}", *extra])
                 for k in range(args.workers)]
        codes = [p.wait() for p in procs]
        if any(codes):
            sys.exit(f"predicted_boxes: worker exit codes {codes}")
        return
    k, n = (int(x) for x in args.shard.split("/")) if args.shard else (0, 1)
    predict_split(args.bundle, cache, args.out, args.threshold, progress=k == 0,
                  shard=(k, n), threads=1 if n > 1 else None)


if __name__ == "__main__":
    main()
