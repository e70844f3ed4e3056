"""How does the bundle's 2D detector err, next to the box augmentation the 3D stages trained
on (``TrainConfig.box_jitter / box_drop / box_spurious``)? On val keyframes, at the bundle's
score threshold: the share of ground-truth boxes missed (no prediction of IoU >= 0.5, any
label), the share of matches with the wrong label, the false boxes per frame, and the edge
error of matched boxes as a fraction of the box's side.

    .venv/bin/python studies/detector2d_errors.py models/scatterdet-synth [--scenes 60]
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np

from runtime.boxes2d import box_iou_2d
from runtime.scene import read_scene
from sdk import Detector
from sdk.evaluate import scene_dirs


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("bundle")
    p.add_argument("--data", default="data/synth")
    p.add_argument("--scenes", type=int, default=60)
    p.add_argument("--frames", type=int, default=50)
    p.add_argument("--thresholds", default="", help="default: the bundle's")
    args = p.parse_args()
    det = Detector(args.bundle)
    pipe = det.pipeline
    thresholds = ([float(t) for t in args.thresholds.split(",")] if args.thresholds
                  else [pipe.detector2d.score_threshold])
    nets = []
    for path in scene_dirs(Path(args.data), "val", args.scenes):
        net = det.prepare(read_scene(path), max_frames=args.frames)
        nets.append((net, pipe.encode([net.images])))
    out = {}
    for thr in thresholds:
        gt_n = miss = wrong = false = frames = 0
        edge: list[float] = []
        for net, enc in nets:
            found, _ = pipe.detect_boxes2d(net.images, enc, score_threshold=thr)
            for fb, gb, gl in zip(found, net.boxes, net.labels):
                frames += 1
                gt_n += len(gb)
                iou = box_iou_2d(fb.boxes, gb)  # (P, G)
                taken = np.zeros(len(gb), bool)
                for i in range(len(fb)):  # best first
                    j = int(np.argmax(iou[i])) if len(gb) else -1
                    if j < 0 or iou[i, j] < 0.5 or taken[j]:
                        false += 1
                        continue
                    taken[j] = True
                    wrong += int(fb.labels[i] != gl[j])
                    side = np.array([gb[j, 2] - gb[j, 0], gb[j, 3] - gb[j, 1]] * 2)
                    edge.extend(np.abs(fb.boxes[i] - gb[j]) / np.maximum(side, 1.0))
                miss += int((~taken).sum())
        out[thr] = {"missed": miss / max(gt_n, 1), "wrong_label": wrong / max(gt_n - miss, 1),
                    "false_per_frame": false / max(frames, 1),
                    "edge_error_median": float(np.median(edge)) if edge else None,
                    "edge_error_p90": float(np.percentile(edge, 90)) if edge else None,
                    "frames": frames, "ground_truth": gt_n}
        print(json.dumps({"score_threshold": thr, **out[thr]}))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
