"""onnxruntime's intra-op spinning on and off, side by side: ``Detector.detect`` of the same
scene with two detectors, alternating, on one machine in one process.

    .venv/bin/python scripts/spin_ab.py [--bundle models/scatterdet-synth] [--scene DIR]
        [--rounds 9] [--threads 2] [--json OUT.json]

Without --scene it generates the benchmark's first scene (synth seed 7100, 50 frames of
320x240). Prints per setting the p50 of every pipeline step, the total and the glue (all but
the four ONNX stages), and the ratio off / on of the totals.
"""

from __future__ import annotations

import argparse
import json
import tempfile
from pathlib import Path

import numpy as np


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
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
        dets = {name: Detector(args.bundle, threads=args.threads, intra_op_spinning=on)
                for name, on in (("spinning on", True), ("spinning off", False))}
        for det in dets.values():  # warm-up: arenas, compiled glue
            det.detect(scene)
        runs: dict[str, list[dict[str, float]]] = {name: [] for name in dets}
        for _ in range(args.rounds):
            for name, det in dets.items():
                runs[name].append(det.detect(scene).timings)
    table: dict[str, dict[str, float]] = {}
    for name, ts in runs.items():
        steps = [k for k in ts[0] if k != "meshes"]
        row = {k: float(np.median([t[k] for t in ts])) for k in steps}
        row["glue"] = float(np.median([t["total"] - sum(t[s] for s in STAGES) for t in ts]))
        table[name] = row
    names = list(table)
    print(f"{'step':24s}" + "".join(f"{n:>16s}" for n in names))
    for k in table[names[0]]:
        print(f"{k:24s}" + "".join(f"{table[n][k]:16.1f}" for n in names))
    ratio = table["spinning on"]["total"] / table["spinning off"]["total"]
    print(f"total on / off = {ratio:.3f} (> 1: off is faster), {args.rounds} rounds, "
          f"{args.threads} threads")
    if args.json:
        args.json.write_text(json.dumps({"p50_ms": table, "rounds": args.rounds,
                                         "threads": args.threads, "on_over_off": ratio},
                                        indent=1) + "\n")


if __name__ == "__main__":
    main()
