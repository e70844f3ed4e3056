"""p50 of ``Detector.detect`` on one scene, and of its glue (all but the four ONNX stages), as
one JSON line (with the median of every timed step): what comparing two checkouts of the code
side by side needs.

    .venv/bin/python studies/detect_p50.py SCENE [--bundle models/scatterdet-synth]
        [--rounds 7] [--threads 2]

Run from a checkout with ``PYTHONPATH`` set to it, alternating with another checkout, e.g.
the previous commit in a ``git worktree`` (each with its own ``models/``): the line names the
``runtime`` package it imported, so a wrong path shows.
"""

from __future__ import annotations

import argparse
import json

import numpy as np


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("scene")
    ap.add_argument("--bundle", default="models/scatterdet-synth")
    ap.add_argument("--rounds", type=int, default=7)
    ap.add_argument("--threads", type=int, default=2)
    args = ap.parse_args()

    import runtime
    from runtime.bundle import STAGES  # the four ONNX stages: the rest is glue
    from sdk import Detector

    det = Detector(args.bundle, threads=args.threads)
    for _ in range(2):  # warm-up: arenas, compiled glue
        det.detect(args.scene)
    runs = [det.detect(args.scene) for _ in range(args.rounds)]
    ts = [r.timings for r in runs]
    print(json.dumps({
        "runtime": runtime.__file__, "rounds": args.rounds,
        "total_ms": float(np.median([t["total"] for t in ts])),
        "glue_ms": float(np.median([t["total"] - sum(t[k] for k in STAGES) for t in ts])),
        "detections": len(runs[-1].detections),
        "steps_ms": {k: round(float(np.median([t.get(k, 0.0) for t in ts])), 2)
                     for k in ts[-1] if k != "total"}}))


if __name__ == "__main__":
    main()
