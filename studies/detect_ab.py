"""Two settings of ``Detector.detect`` side by side: the same scene through two detectors,
alternating, on one machine in one process.

    .venv/bin/python studies/detect_ab.py {spinning,overlap} [--bundle models/scatterdet-synth]
        [--scene DIR] [--rounds 9] [--threads 2] [--json OUT.json]

spinning: onnxruntime's intra-op threads busy-waiting after a run, on against off.
overlap: ``Pipeline.overlap`` off (every step in turn) against on (the image encoder on
keyframes as the frame pool decodes them, and the point geometry, 3D frame and voxels beside
the point_features stage: ``runtime.pipeline.OVERLAPPED_STEPS``).

Without --scene it generates the benchmark's first scene (synth seed 7100, 50 frames of
320x240). Prints per setting the p50 of every pipeline step, the total and the glue (all but
the four ONNX stages, the total's critical path), and the ratio of the totals (first / second
setting: > 1 means the second is faster).
"""

from __future__ import annotations

import argparse
import json
import tempfile
from pathlib import Path

import numpy as np


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("compare", choices=("spinning", "overlap"))
    ap.add_argument("--bundle", default="models/scatterdet-synth")
    ap.add_argument("--scene", type=Path, default=None)
    ap.add_argument("--rounds", type=int, default=9)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--json", type=Path, default=None)
    args = ap.parse_args()

    from runtime.bundle import STAGES  # the four ONNX stages: the rest is glue
    from sdk import Detector

    with tempfile.TemporaryDirectory(prefix="spin-ab-") as tmp:
        scene = args.scene
        if scene is None:
            from synth.generate import generate_scene

            scene = Path(tmp) / "bench_7100_50f"
            generate_scene(7100, frames=50, size=(320, 240), scene_points=1000).write(
                scene, scene.name)
        if args.compare == "spinning":
            dets = {f"spinning {name}": Detector(args.bundle, threads=args.threads,
                                                 intra_op_spinning=on)
                    for name, on in (("on", True), ("off", False))}
        else:
            dets = {f"overlap {name}": Detector(args.bundle, threads=args.threads)
                    for name in ("off", "on")}
            dets["overlap off"].pipeline.overlap = False
        for det in dets.values():  # warm-up: arenas, compiled glue
            det.detect(scene)
        runs: dict[str, list[dict[str, float]]] = {name: [] for name in dets}
        for _ in range(args.rounds):
            for name, det in dets.items():
                runs[name].append(det.detect(scene).timings)
    table: dict[str, dict[str, float]] = {}
    for name, ts in runs.items():
        steps = list(dict.fromkeys(k for t in ts for k in t if k != "meshes"))
        row = {k: float(np.median([t.get(k, 0.0) for t in ts])) for k in steps}
        row["glue"] = float(np.median([t["total"] - sum(t[s] for s in STAGES) for t in ts]))
        table[name] = row
    names = list(table)
    keys = list(dict.fromkeys(k for n in names for k in table[n]))
    print(f"{'step':24s}" + "".join(f"{n:>16s}" for n in names))
    for k in keys:
        print(f"{k:24s}" + "".join(f"{table[n].get(k, 0.0):16.1f}" for n in names))
    ratio = table[names[0]]["total"] / table[names[1]]["total"]
    print(f"total {names[0]} / {names[1]} = {ratio:.3f} (> 1: {names[1]} is faster), "
          f"{args.rounds} rounds, {args.threads} threads")
    if args.json:
        args.json.write_text(json.dumps({"compare": args.compare, "p50_ms": table,
                                         "rounds": args.rounds, "threads": args.threads,
                                         "first_over_second": ratio}, indent=1) + "\n")


if __name__ == "__main__":
    main()
