"""Which decoding of the bundle's 2D detector serves the 3D detection best? Images only (the
scenes' boxes2d/ dropped), val mAP for a grid of the 2D detector's score thresholds, boxes per
frame, with and without the multi-view refinement, all on one bundle's ONNX graphs.

    .venv/bin/python studies/detector2d_sweep.py models/scatterdet-synth \\
        --thresholds 0.2,0.3,0.4,0.5 [--max-per-frame 16] [--no-refine] [--scenes 60]
"""

from __future__ import annotations

import argparse
import dataclasses
import json
from pathlib import Path

from sdk import Detector
from sdk.evaluate import evaluate, scene_dirs


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("bundle")
    p.add_argument("--data", default="data/synth")
    p.add_argument("--scenes", type=int, default=60)
    p.add_argument("--frames", type=int, default=50)
    p.add_argument("--thresholds", default="0.2,0.3,0.4,0.5")
    p.add_argument("--max-per-frame", default="16", help="comma-separated values")
    p.add_argument("--nms-iou", default="", help="comma-separated values (default the bundle's)")
    p.add_argument("--refine", default="on", help="on, off or on,off")
    p.add_argument("--out", help="write the rows as JSON here")
    args = p.parse_args()
    det = Detector(args.bundle)
    if not det.pipeline.has_detector2d:
        raise SystemExit(f"{args.bundle}: no 2D detector")
    scenes = scene_dirs(Path(args.data), "val", args.scenes)
    base = det.pipeline
    rows = []
    nms = [float(v) for v in args.nms_iou.split(",")] if args.nms_iou else [
        base.detector2d.nms_iou]
    print("| score threshold | boxes / frame | NMS IoU | refine | mAP@0.25 | mAP@0.5 |")
    print("| --- | --- | --- | --- | --- | --- |")
    for refine in args.refine.split(","):
        for top in (int(v) for v in args.max_per_frame.split(",")):
            for iou in nms:
                for thr in (float(v) for v in args.thresholds.split(",")):
                    det.pipeline = base.with_glue(base.glue)
                    det.pipeline.detector2d = dataclasses.replace(
                        base.detector2d, score_threshold=thr, max_per_frame=top, nms_iou=iou)
                    ev = evaluate(det, scenes, max_frames=args.frames, images_only=True,
                                  refine=refine == "on", progress=False)
                    m25, m50 = (ev.report.at(t).mean_ap for t in (0.25, 0.5))
                    rows.append({"score_threshold": thr, "max_per_frame": top, "nms_iou": iou,
                                 "refine": refine, "mAP@0.25": m25, "mAP@0.5": m50})
                    print(f"| {thr:g} | {top} | {iou:g} | {refine} | {m25:.3f} | {m50:.3f} |",
                          flush=True)
    if args.out:
        Path(args.out).write_text(json.dumps({"bundle": args.bundle, "scenes": len(scenes),
                                              "rows": rows}, indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
