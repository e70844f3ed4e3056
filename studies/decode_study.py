"""What the decoding costs: mAP against the NMS overlap threshold and the centre-fusion
overlap, and mAP with parts of each box taken from the ground truth (which part of a box keeps
it under IoU 0.5), from one pass of the network per scene.

    .venv/bin/python studies/decode_study.py BUNDLE [--data data/synth --split val --limit N
        --frames 50 --threads 2 --iou 0.05 0.1 0.15 0.25 0.35 --fuse 0 0.01 0.02 0.05 0.1
        --out runs/decode_study.json]

Every val scene runs once through the bundle with its stage outputs recorded
(``runtime.pipeline.RecordingRunner``); the proposal stage's decoded boxes are then put through
``runtime.glue.select_detections`` again with each ``nms_iou`` in turn (the bundle's candidate
threshold and ``max_detections`` kept), moved back to the world and scored as ``scatterdet
eval`` scores them; the fusion rows do the same with each ``fuse_iou`` (centre fusion, then
the NMS again: ``runtime.glue.select_detections``) at the bundle's ``nms_iou``. The model's
``nms_iou`` and ``fuse_iou`` (``train.config.ModelConfig``) are what an export writes into the
bundle; choose them on val only.

The oracle rows keep the bundle's own detections and replace the heading, the size, both, or
the centre of each one by those of the nearest ground-truth box of its class (centres within
1 m; a detection with none keeps its box): an upper bound of what a better part would give.
"""

from __future__ import annotations

import argparse
import json
from dataclasses import replace
from pathlib import Path

import numpy as np
from tqdm import tqdm


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("bundle", type=Path)
    ap.add_argument("--data", type=Path, default=Path("data/synth"))
    ap.add_argument("--split", default="val")
    ap.add_argument("--limit", type=int, default=None)
    ap.add_argument("--frames", type=int, default=50)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--iou", type=float, nargs="+", default=[0.05, 0.1, 0.15, 0.25, 0.35])
    ap.add_argument("--fuse", type=float, nargs="+", default=[0.0, 0.01, 0.02, 0.05, 0.1])
    ap.add_argument("--out", type=Path, default=None)
    args = ap.parse_args()
    study(args)


ORACLE_PARTS = {"as detected": (), "ground-truth yaw": (6,), "ground-truth size": (3, 4, 5),
                "ground-truth size and yaw": (3, 4, 5, 6), "ground-truth centre": (0, 1, 2)}
"""Oracle rows: the box columns ``[x, y, z, dx, dy, dz, yaw]`` taken from the ground truth."""


def with_ground_truth(boxes: np.ndarray, labels: np.ndarray, gt_boxes: np.ndarray,
                      gt_labels: np.ndarray, columns: tuple[int, ...],
                      reach: float = 1.0) -> np.ndarray:
    """(N, 7) boxes with ``columns`` copied from the nearest ground-truth box of the same label
    whose centre is within ``reach`` metres; the others unchanged."""
    out = np.array(boxes, dtype=np.float64, copy=True)
    if not columns or not len(gt_boxes):
        return out
    for i, (box, label) in enumerate(zip(boxes, labels)):
        same = np.flatnonzero(gt_labels == label)
        if not len(same):
            continue
        dist = np.linalg.norm(gt_boxes[same, :3] - box[:3], axis=1)
        j = int(np.argmin(dist))
        if dist[j] <= reach:
            out[i, list(columns)] = gt_boxes[same[j], list(columns)]
    return out


def study(args: argparse.Namespace) -> None:
    from runtime.boxes import move_boxes
    from runtime.glue import select_detections
    from runtime.metrics import SceneDetections, SceneGroundTruth, evaluate_detections
    from runtime.pipeline import RecordingRunner
    from runtime.scene import read_scene
    from sdk.detector import Detector
    from sdk.evaluate import scene_dirs

    det = Detector(args.bundle, threads=args.threads)
    recorder = RecordingRunner(det.pipeline.runner)
    det.pipeline.runner = recorder
    glue = det.pipeline.glue
    recorded, gts = [], []
    for path in tqdm(scene_dirs(args.data, args.split, args.limit), desc="scenes", unit="scene"):
        scene = read_scene(path)
        res = det.detect(scene, max_frames=args.frames, score_threshold=det.candidate_threshold)
        motion = np.eye(4) if res.frame_motion is None else res.frame_motion
        recorded.append((dict(recorder.outputs["proposal"]), np.linalg.inv(motion)))
        gts.append(SceneGroundTruth(*scene.gt_boxes()))

    def score(preds: list) -> dict:
        report = evaluate_detections(preds, gts, det.classes)
        return {"map25": report.at(0.25).mean_ap, "map50": report.at(0.5).mean_ap,
                "recall25": report.at(0.25).mean_recall,
                "detections_per_scene": float(np.mean([len(p.boxes) for p in preds]))}

    def decode(params) -> list:
        """Every recorded scene's proposals through select_detections, boxes in the world."""
        preds = []
        for prop, back in recorded:
            d = select_detections(prop["center"], prop["size"], prop["yaw"], prop["objectness"],
                                  prop["class_probs"], params)
            preds.append(SceneDetections(move_boxes(d.boxes, back), d.labels, d.scores))
        return preds

    rows = []
    for iou in args.iou:
        rows.append({"nms_iou": iou, **score(decode(replace(glue, nms_iou=float(iou))))})
        print(json.dumps(rows[-1]))
    fusion = []
    for f in args.fuse:
        fusion.append({"fuse_iou": f, **score(decode(replace(glue, fuse_iou=float(f))))})
        print(json.dumps(fusion[-1]))
    own = decode(glue)  # the bundle's own detections
    oracle = []
    for name, columns in ORACLE_PARTS.items():
        preds = [SceneDetections(with_ground_truth(p.boxes, p.labels, g.boxes, g.labels, columns),
                                 p.labels, p.scores) for p, g in zip(own, gts)]
        oracle.append({"boxes": name, **score(preds)})
        print(json.dumps(oracle[-1]))
    if args.out:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(json.dumps({"bundle": str(args.bundle), "split": args.split,
                                        "scenes": len(recorded), "bundle_nms_iou": glue.nms_iou,
                                        "bundle_fuse_iou": glue.fuse_iou, "rows": rows,
                                        "fusion": fusion, "oracle": oracle}, indent=2))


if __name__ == "__main__":
    main()
