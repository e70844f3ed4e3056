"""How noisy a val figure is: the same bundle evaluated with the backbone's frame turned by a
few tenths of a degree more than the canonical yaw, once per offset.

    .venv/bin/python studies/frame_noise.py [--bundle models/scatterdet-synth]
        [--offsets 0 0.1 0.2 0.4 -0.2 -0.4] [--limit N] [--threads 2]

A turn that small changes nothing a detector should care about, but every scene's points land
on other voxels, and the discontinuous glue (farthest point sampling, NMS, fusion) redraws
its boxes; the spread of mAP over the offsets is the smallest difference between two models
(or two glues) that one evaluation of the split can show. Prints one row per offset and the
mean, sample standard deviation and range of mAP@0.25, mAP@0.5 and chair AP@0.5.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--bundle", default="models/scatterdet-synth")
    ap.add_argument("--data", default="data/synth")
    ap.add_argument("--offsets", type=float, nargs="+", default=[0, 0.1, 0.2, 0.4, -0.2, -0.4],
                    help="degrees added to the frame yaw")
    ap.add_argument("--limit", type=int, default=None)
    ap.add_argument("--threads", type=int, default=2)
    args = ap.parse_args()

    import runtime.glue as glue
    from runtime.geometry import frame_yaw
    from sdk.detector import Detector
    from sdk.evaluate import evaluate, scene_dirs

    detector = Detector(args.bundle, threads=args.threads)
    scenes = scene_dirs(Path(args.data), "val", args.limit)
    rows = []
    for offset in args.offsets:
        extra = float(np.radians(offset))
        # backbone_frame reads the yaw through this module's name
        glue.frame_yaw = lambda g, extra=extra: frame_yaw(g) + extra  # type: ignore[assignment]
        report = evaluate(detector, scenes, progress=False).report.to_dict()
        row = {"offset_deg": offset, "map25": report["mean"]["ap@0.25"],
               "map50": report["mean"]["ap@0.5"],
               "chair_ap50": report["classes"]["chair"]["ap@0.5"]}
        rows.append(row)
        print(json.dumps(row), flush=True)
    glue.frame_yaw = frame_yaw
    for key in ("map25", "map50", "chair_ap50"):
        v = np.array([r[key] for r in rows], dtype=float)
        std = v.std(ddof=1) if len(v) > 1 else 0.0
        print(f"{key}: mean {v.mean():.4f}, std {std:.4f}, range {v.min():.4f}-{v.max():.4f} "
              f"over {len(v)} offsets, {len(scenes)} scenes")


if __name__ == "__main__":
    main()
