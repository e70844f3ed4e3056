"""JPEG frames two ways: what the runtime does (``runtime.scene.read_color``: full decode, then
``runtime.preprocess.resize_image``'s area filter to the network's size) and libjpeg's scaled
decode (OpenCV's ``IMREAD_REDUCED_COLOR_k``, which drops DCT coefficients to decode at 1/k
size, then the same resize for what is left). It prints the per-frame time of each (best of N,
interleaved, one thread: the detector decodes one frame per pool thread), how far apart the
network inputs are (mean, 99th percentile, largest absolute difference in grey levels).

    .venv/bin/python studies/jpeg_decode_study.py models/scatterdet-synth data/synth \
        [--frames 200] [--repeats 5] [--limit N]
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import cv2
import numpy as np

import runtime.scene as scene_mod
from runtime.preprocess import resize_image
from sdk import Detector
from sdk.evaluate import scene_dirs

REDUCED = {2: cv2.IMREAD_REDUCED_COLOR_2, 4: cv2.IMREAD_REDUCED_COLOR_4,
           8: cv2.IMREAD_REDUCED_COLOR_8}


def reduction(width: int, height: int, size: tuple[int, int]) -> int:
    """The largest libjpeg scale 1/k (k in 2, 4, 8) that keeps the image at least ``size``;
    1 when none does."""
    ks = [k for k in REDUCED if width // k >= size[0] and height // k >= size[1]]
    return max(ks, default=1)


def runtime_path(data: np.ndarray, size: tuple[int, int]) -> np.ndarray:
    img = scene_mod.decode_color(data)
    assert img is not None
    return resize_image(img, size)


def scaled_path(data: np.ndarray, size: tuple[int, int], k: int) -> np.ndarray:
    img = cv2.cvtColor(cv2.imdecode(data, REDUCED[k]), cv2.COLOR_BGR2RGB)
    return resize_image(img, size)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("bundle")
    ap.add_argument("data", type=Path, help="dataset root (with val/) or a split folder")
    ap.add_argument("--frames", type=int, default=200, help="JPEG frames timed")
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--limit", type=int, default=None, help="val scenes to take frames from")
    ap.add_argument("--threads", type=int, default=2)
    args = ap.parse_args()
    det = Detector(args.bundle, threads=args.threads)
    size = tuple(det.pipeline.glue.image_size)
    dirs = scene_dirs(args.data, "val", args.limit)
    files = [p for d in dirs for p in sorted((d / "color").glob("*.jpg"))][: args.frames]
    if not files:
        raise SystemExit(f"{args.data}: no JPEG colour frames in val")
    blobs = [np.fromfile(p, np.uint8) for p in files]
    first = scene_mod.decode_color(blobs[0])
    assert first is not None
    k = reduction(first.shape[1], first.shape[0], size)
    if k == 1:
        raise SystemExit(f"frames of {first.shape[1]}x{first.shape[0]} cannot be decoded "
                         f"scaled for a network size of {size[0]}x{size[1]}")
    cv2.setNumThreads(1)
    best = {"runtime": np.inf, "scaled": np.inf}
    for _ in range(args.repeats):
        for name, fn in (("runtime", lambda b: runtime_path(b, size)),
                         ("scaled", lambda b: scaled_path(b, size, k))):
            t0 = time.perf_counter()
            for b in blobs:
                fn(b)
            best[name] = min(best[name], (time.perf_counter() - t0) / len(blobs) * 1e3)
    diffs = np.concatenate([
        np.abs(runtime_path(b, size).astype(np.int16) - scaled_path(b, size, k)).ravel()
        for b in blobs])
    record: dict[str, object] = {
        "frames": len(blobs), "source_size": [first.shape[1], first.shape[0]],
        "network_size": list(size), "reduction": k,
        "ms_per_frame": {n: round(v, 4) for n, v in best.items()},
        "speedup": round(best["runtime"] / best["scaled"], 3),
        "abs_diff": {"mean": round(float(diffs.mean()), 4),
                     "p99": float(np.percentile(diffs, 99)), "max": int(diffs.max())},
    }
    print(json.dumps(record, indent=2))

if __name__ == "__main__":
    main()
