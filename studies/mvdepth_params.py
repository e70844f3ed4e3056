"""Which plane-sweep setting (``runtime.mvdepth``) to ship: depth errors and time of the
runtime's sweep under several parameter sets, against the monocular depth, on sets of scenes
that have depth frames.

    .venv/bin/python studies/mvdepth_params.py models/scatterdet-synth \\
        --set val=data/synth/val:16 --set probe=runs/broad_probe/train:12 \\
        --set real=../shared/real/redkitchen_150_199 \\
        --variant 'n2h8w={"neighbours": 2, "hypotheses": 8, "scale_range": [0.7, 1.4]}' \\
        [--variant NAME=JSON ...] [--threads 2] [--out runs/mvdepth_params.json]

A set is ``NAME=DIR[:N]``: DIR's first N scene folders with ``depth/`` (or DIR itself when it
is a scene). Every scene's keyframes (``Detector.prepare``, at most 50) go through the
bundle's image encoder once; its depth is scored (``runtime.metrics.DepthErrors``: AbsRel,
RMSE, delta < 1.25, the median scale ratio; each frame's depth read once and carried onto the
feature grid as ``sdk.evaluate.add_frame_depth`` carries it) as it is, and after
``runtime.mvdepth.multiview_depth`` with each variant's ``MultiViewDepthParams``, with the
share of cells the sweep decided and its median milliseconds per scene. Where the scenes have
2D boxes, AbsRel is also given over the cells inside them alone: the pixels that box mode
scatters. The bundle's own ``multiview_depth`` section is not used: each row is its variant
alone.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

os.environ.setdefault("OMP_NUM_THREADS", "1")

import numpy as np  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from runtime.metrics import DepthErrors  # noqa: E402
from runtime.mvdepth import MultiViewDepthParams, multiview_depth  # noqa: E402
from runtime.preprocess import depth_on_color_grid  # noqa: E402
from runtime.scene import read_scene  # noqa: E402
from sdk.detector import Detector  # noqa: E402


def frame_references(net, depth_shape: tuple[int, int, int]
                     ) -> list[tuple[int, np.ndarray, np.ndarray | None]]:
    """Per keyframe of ``net`` (``Detector.prepare``'s) that has a depth frame: its index, that
    depth on the (h, w) grid of ``depth_shape`` (F, h, w), and the same with the cells outside
    the frame's 2D boxes zeroed (None: no boxes). Read once a scene, scored for every variant."""
    f, h, w = depth_shape
    stride = net.images.shape[2] // h
    refs = []
    for i, frame in enumerate(net.frames):
        gt = frame.depth_m()
        if gt is None:
            continue
        ref = depth_on_color_grid(gt, frame.depth_K, frame.K, frame.image_size, (w, h))
        boxes = None if net.boxes is None else net.boxes[i]
        boxed = None
        if boxes is not None:
            inside = np.zeros((h, w), bool)
            for x0, y0, x1, y1 in np.asarray(boxes, np.float64).reshape(-1, 4) / stride:
                inside[int(max(y0, 0)):int(np.ceil(y1)), int(max(x0, 0)):int(np.ceil(x1))] = True
            boxed = np.where(inside, ref, 0.0)
        refs.append((i, ref, boxed))
    return refs


def add_depth(errors: DepthErrors, in_boxes: DepthErrors, depth: np.ndarray,
              refs: list[tuple[int, np.ndarray, np.ndarray | None]]) -> None:
    """Add (F, h, w) predicted depth against :func:`frame_references`, whole and in boxes."""
    for i, ref, boxed in refs:
        errors.add(depth[i], ref)
        if boxed is not None:
            in_boxes.add(depth[i], boxed)


def scene_set(spec: str) -> tuple[str, list[Path]]:
    """``NAME=DIR[:N]`` -> (name, scene folders)."""
    name, _, where = spec.partition("=")
    folder, _, count = where.partition(":")
    root = Path(folder)
    if (root / "depth").is_dir():
        return name, [root]
    scenes = sorted(p for p in root.iterdir() if (p / "depth").is_dir())
    return name, scenes[:int(count)] if count else scenes


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("bundle", type=Path)
    ap.add_argument("--set", action="append", required=True, dest="sets",
                    help="NAME=DIR[:N], repeatable")
    ap.add_argument("--variant", action="append", required=True, dest="variants",
                    help="NAME=JSON of MultiViewDepthParams fields, repeatable")
    ap.add_argument("--frames", type=int, default=50)
    ap.add_argument("--threads", type=int, default=1, help="the sweep's threads")
    ap.add_argument("--out", type=Path, help="JSON of every row")
    args = ap.parse_args()
    variants = {}
    for spec in args.variants:
        name, _, text = spec.partition("=")
        variants[name] = MultiViewDepthParams.from_mapping(json.loads(text), name)
    detector = Detector(args.bundle, threads=1)
    rows = []
    print("| set | depth | AbsRel | in 2D boxes | RMSE (m) | delta<1.25 | median sensor/pred | "
          "decided | ms / scene |")
    print("| --- | --- | --- | --- | --- | --- | --- | --- | --- |")
    for set_name, scenes in (scene_set(s) for s in args.sets):
        errors = {"monocular": DepthErrors(), **{k: DepthErrors() for k in variants}}
        in_boxes = {k: DepthErrors() for k in errors}
        decided: dict[str, list[float]] = {k: [] for k in variants}
        ms: dict[str, list[float]] = {k: [] for k in variants}
        for path in scenes:
            net = detector.prepare(read_scene(path), max_frames=args.frames)
            mono = detector.pipeline.encode([net.images]).outputs["depth"]
            refs = frame_references(net, mono.shape)
            add_depth(errors["monocular"], in_boxes["monocular"], mono, refs)
            for name, params in variants.items():
                t0 = time.perf_counter()
                out = multiview_depth(mono, net.images, net.K_net, net.poses, params,
                                      args.threads)
                ms[name].append((time.perf_counter() - t0) * 1e3)
                add_depth(errors[name], in_boxes[name], out.depth, refs)
                decided[name].append(float(out.confident.mean()))
        for name, err in errors.items():
            s = err.summary()
            box = in_boxes[name].summary()["abs_rel"]
            share = float(np.mean(decided[name])) if name in decided else None
            t = float(np.median(ms[name])) if name in ms else None
            rows.append({"set": set_name, "scenes": len(scenes), "depth": name, **s,
                         "abs_rel_in_boxes": box,
                         "decided": share, "ms_per_scene": t,
                         "params": variants[name].to_mapping() if name in variants else None})
            print(f"| {set_name} ({len(scenes)}) | {name} | {s['abs_rel']:.4f} | "
                  f"{'' if box is None else f'{box:.4f}'} | "
                  f"{s['rmse']:.3f} | {s['delta1']:.3f} | {s['scale']:.3f} | "
                  f"{'' if share is None else f'{share:.2f}'} | "
                  f"{'' if t is None else f'{t:.0f}'} |", flush=True)
    if args.out:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(json.dumps({"bundle": str(args.bundle), "rows": rows}, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
