"""How the NMS overlap threshold changes mAP, from one pass of the network per scene.

    .venv/bin/python scripts/nms_sweep.py BUNDLE [--data data/synth --split val --limit N
        --frames 50 --threads 2 --iou 0.05 0.1 0.15 0.25 0.35 --out runs/nms_sweep.json]

Every val scene runs once through the bundle with its stage outputs recorded
(``runtime.pipeline.RecordingRunner``); the proposal stage's decoded boxes are then put through
``runtime.glue.select_detections`` again with each ``nms_iou`` in turn (the bundle's candidate
threshold and ``max_detections`` kept), moved back to the world and scored as ``scatterdet
eval`` scores them. The model's ``nms_iou`` (``train.config.ModelConfig``) is what an export
writes into the bundle; choose it on val only.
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
    ap.add_argument("--out", type=Path, default=None)
    args = ap.parse_args()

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

    rows = []
    for iou in args.iou:
        params = replace(glue, nms_iou=float(iou))
        preds = []
        for prop, back in recorded:
            d = select_detections(prop["center"], prop["size"], prop["yaw"], prop["objectness"],
                                  prop["class_probs"], params)
            preds.append(SceneDetections(move_boxes(d.boxes, back), d.labels, d.scores))
        report = evaluate_detections(preds, gts, det.classes)
        rows.append({"nms_iou": iou, "map25": report.at(0.25).mean_ap,
                     "map50": report.at(0.5).mean_ap, "recall25": report.at(0.25).mean_recall,
                     "detections_per_scene": float(np.mean([len(p.boxes) for p in preds]))})
        print(json.dumps(rows[-1]))
    if args.out:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(json.dumps({"bundle": str(args.bundle), "split": args.split,
                                        "scenes": len(recorded), "bundle_nms_iou": glue.nms_iou,
                                        "rows": rows}, indent=2))


if __name__ == "__main__":
    main()
