"""Val mAP of a bundle (or a checkpoint, eager) against its point budget P_max, over seeds.

The final random sampling to P_max is the pipeline's only random step, so one 60-scene
figure per budget carries that draw's luck; each budget here is evaluated with every seed
(``sdk.evaluate.evaluate(seed=...)``) and reported with the mean. ``--whole`` scatters whole images
(no 2D boxes) and varies ``glue.no_box_max_points``; otherwise the frames' 2D boxes are used
and ``glue.max_points`` varies. The model's own glue is used otherwise. MODEL is a bundle
directory, or a run's .safetensors (its config.json beside it) run in eager PyTorch.

  .venv/bin/python scripts/point_budget_study.py MODEL --budgets 6000,10000,40000 \\
      [--seeds 0,1,2 --whole --data data/synth --scenes 60 --out runs/point_budget.json]
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import statistics
from pathlib import Path
from typing import Any


def _ints(text: str) -> list[int]:
    try:
        vals = [int(v) for v in text.split(",") if v.strip()]
    except ValueError:
        raise argparse.ArgumentTypeError(
            f"expected comma-separated integers, got {text!r}") from None
    if not vals:
        raise argparse.ArgumentTypeError("expected at least one integer")
    return vals


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("model", type=Path, help="bundle directory or .safetensors checkpoint")
    ap.add_argument("--budgets", type=_ints, required=True, help="P_max values, e.g. 6000,10000")
    ap.add_argument("--seeds", type=_ints, default=[0, 1, 2])
    ap.add_argument("--whole", action="store_true", help="no 2D boxes (no_box_max_points)")
    ap.add_argument("--data", type=Path, default=Path("data/synth"))
    ap.add_argument("--scenes", type=int, default=60)
    ap.add_argument("--frames", type=int, default=50)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--out", type=Path, default=Path("runs/point_budget.json"))
    args = ap.parse_args()
    if any(b < 1 for b in args.budgets):
        ap.error(f"--budgets must be >= 1, got {args.budgets}")

    from sdk.detector import Detector
    from sdk.evaluate import evaluate, scene_dirs

    scenes = scene_dirs(args.data, "val", args.scenes)
    if args.model.suffix == ".safetensors":
        from export.checkpoint import load_torch_detector

        det = load_torch_detector(args.model, args.threads)
    else:
        det = Detector(args.model, threads=args.threads)
    base = det.pipeline
    field = "no_box_max_points" if args.whole else "max_points"
    rows: list[dict[str, Any]] = []
    for budget in args.budgets:
        det.pipeline = base.with_glue(dataclasses.replace(base.glue, **{field: budget}))
        runs = []
        for seed in args.seeds:
            ev = evaluate(det, scenes, max_frames=args.frames, use_2d_boxes=not args.whole,
                          progress=False, seed=seed)
            mean = ev.report.to_dict()["mean"]
            runs.append({"seed": seed, **mean})
            print(f"{field}={budget} seed {seed}: mAP@0.25 {mean['ap@0.25']:.4f} "
                  f"mAP@0.5 {mean['ap@0.5']:.4f}", flush=True)
        rows.append({field: budget, "runs": runs, "mean": {
            k: statistics.fmean(r[k] for r in runs)
            for k in ("ap@0.25", "recall@0.25", "ap@0.5", "recall@0.5")}})
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps({"model": str(args.model), "scenes": len(scenes),
                                    "frames": args.frames, "whole_images": args.whole,
                                    "seeds": args.seeds, "rows": rows}, indent=2))
    print(f"| {field} | " + " | ".join(f"seed {s}" for s in args.seeds) + " | mean mAP@0.25 "
          "| mean mAP@0.5 |")
    print("| --- " * (len(args.seeds) + 3) + "|")
    for row in rows:
        cells = " | ".join(f"{r['ap@0.25']:.3f}" for r in row["runs"])
        print(f"| {row[field]:,} | {cells} | {row['mean']['ap@0.25']:.3f} | "
              f"{row['mean']['ap@0.5']:.3f} |")
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
