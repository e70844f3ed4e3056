"""Would the multi-view refinement serve the 2D detector's boxes better with settings of its
own? Val mAP for overrides of the bundle's ``RefineParams`` (JSON objects), from images only
(the scenes' boxes2d/ dropped, the bundle's 2D detector finds the boxes) and with the scenes'
own 2D boxes, on one bundle's ONNX graphs. The first row is the bundle as it is.

    .venv/bin/python studies/refine_by_source.py models/scatterdet-synth \\
        '{"rescore": 1.0}' '{"robust_px": 4.0}' '{"rescore": 1.0, "robust_px": 3.0}' \\
        [--modes images_only,given] [--scenes 60] [--out rows.json]
"""

from __future__ import annotations

import argparse
import dataclasses
import json
from pathlib import Path

from sdk import Detector
from sdk.evaluate import evaluate, scene_dirs

MODES = ("images_only", "given")


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("bundle")
    p.add_argument("overrides", nargs="*", help="JSON objects of RefineParams fields")
    p.add_argument("--data", default="data/synth")
    p.add_argument("--scenes", type=int, default=60)
    p.add_argument("--frames", type=int, default=50)
    p.add_argument("--modes", default=",".join(MODES), help="images_only, given or both")
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--out", help="write the rows as JSON here")
    args = p.parse_args()
    modes = args.modes.split(",")
    if not set(modes) <= set(MODES):
        raise SystemExit(f"--modes: one or more of {MODES}, got {args.modes!r}")
    det = Detector(args.bundle, threads=args.threads)
    base = det.pipeline
    glue = base.glue
    if glue.refine is None:
        raise SystemExit(f"{args.bundle}: no multi-view refinement to tune")
    if "images_only" in modes and not base.has_detector2d:
        raise SystemExit(f"{args.bundle}: no 2D detector, so no images-only mode")
    names = {f.name for f in dataclasses.fields(glue.refine)}
    specs = [{}] + [json.loads(o) for o in args.overrides]
    for spec in specs:
        unknown = sorted(set(spec) - names)
        if unknown:
            raise SystemExit(f"{unknown}: not RefineParams fields ({sorted(names)})")
    scenes = scene_dirs(Path(args.data), "val", args.scenes)
    rows = []
    print("| refinement | " + " | ".join(f"{m}: mAP@0.25 / @0.5" for m in modes) + " |")
    print("| --- |" + " --- |" * len(modes))
    for spec in specs:
        det.pipeline = base.with_glue(dataclasses.replace(
            glue, refine=dataclasses.replace(glue.refine, **spec)))
        row: dict = {"refine": spec}
        for mode in modes:
            ev = evaluate(det, scenes, max_frames=args.frames, images_only=mode == "images_only",
                          progress=False)
            row[mode] = {"mAP@0.25": ev.report.at(0.25).mean_ap,
                         "mAP@0.5": ev.report.at(0.5).mean_ap}
        rows.append(row)
        cells = " | ".join(f"{row[m]['mAP@0.25']:.3f} / {row[m]['mAP@0.5']:.3f}" for m in modes)
        print(f"| {json.dumps(spec) if spec else 'the bundle'} | {cells} |", flush=True)
    if args.out:
        Path(args.out).write_text(json.dumps(rows, indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
