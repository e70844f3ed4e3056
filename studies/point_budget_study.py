"""Val mAP of a bundle (or a checkpoint, eager) against its point budget P_max, over seeds.

The final random sampling to P_max is the pipeline's only random step, so one 60-scene
figure per budget carries that draw's luck; each budget here is evaluated with every seed
(``sdk.evaluate.evaluate(seed=...)``) and reported with the mean. ``--whole`` scatters whole images
(no 2D boxes) and varies ``glue.no_box_max_points``; otherwise the frames' 2D boxes are used
and ``glue.max_points`` varies; with ``--whole``, ``--passes`` also varies
``glue.no_box_passes`` (the draws whose detections are merged), every budget with every
count. ``--turn-world DEG`` evaluates in a world frame turned by DEG about z, as `scatterdet
eval --turn-world` does. The model's own glue is used otherwise. MODEL is a bundle directory,
or a run's .safetensors (its config.json beside it) run in eager PyTorch.

  .venv/bin/python studies/point_budget_study.py MODEL --budgets 6000,10000,40000 \\
      [--seeds 0,1,2 --whole --passes 1,4 --turn-world 37 --data data/synth --scenes 60
       --out runs/point_budget.json]
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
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
    ap.add_argument("--passes", type=_ints, help="no_box_passes values (with --whole; default "
                    "the model's own)")
    ap.add_argument("--turn-world", type=float, metavar="DEGREES",
                    help="turn every scene's world frame by this yaw about z")
    ap.add_argument("--data", type=Path, default=Path("data/synth"))
    ap.add_argument("--scenes", type=int, default=60)
    ap.add_argument("--frames", type=int, default=50)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--out", type=Path, default=Path("runs/point_budget.json"))
    args = ap.parse_args()
    if any(b < 1 for b in args.budgets):
        ap.error(f"--budgets must be >= 1, got {args.budgets}")
    if args.passes is not None and (not args.whole or any(not 1 <= k <= 16
                                                          for k in args.passes)):
        ap.error(f"--passes takes values in [1, 16] and needs --whole, got {args.passes}")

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
    counts = args.passes or [base.glue.no_box_passes]
    yaw = None if args.turn_world is None else math.radians(args.turn_world)
    rows: list[dict[str, Any]] = []
    for budget in args.budgets:
        for passes in counts:
            det.pipeline = base.with_glue(dataclasses.replace(
                base.glue, **{field: budget, "no_box_passes": passes}))
            runs = []
            for seed in args.seeds:
                ev = evaluate(det, scenes, max_frames=args.frames, use_2d_boxes=not args.whole,
                              progress=False, seed=seed, world_yaw=yaw)
                mean = ev.report.to_dict()["mean"]
                runs.append({"seed": seed, **mean, "total_ms": ev.stage_ms.get("total")})
                print(f"{field}={budget} passes={passes} seed {seed}: mAP@0.25 "
                      f"{mean['ap@0.25']:.4f} mAP@0.5 {mean['ap@0.5']:.4f}", flush=True)
            rows.append({field: budget, "no_box_passes": passes, "runs": runs, "mean": {
                k: statistics.fmean(r[k] for r in runs)
                for k in ("ap@0.25", "recall@0.25", "ap@0.5", "recall@0.5")},
                "sd_ap@0.25": statistics.pstdev(r["ap@0.25"] for r in runs)})
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps({"model": str(args.model), "scenes": len(scenes),
                                    "frames": args.frames, "whole_images": args.whole,
                                    "turn_world_degrees": args.turn_world,
                                    "seeds": args.seeds, "rows": rows}, indent=2))
    print(f"| {field} | passes | " + " | ".join(f"seed {s}" for s in args.seeds)
          + " | mean mAP@0.25 | mean mAP@0.5 |")
    print("| --- " * (len(args.seeds) + 4) + "|")
    for row in rows:
        cells = " | ".join(f"{r['ap@0.25']:.3f}" for r in row["runs"])
        print(f"| {row[field]:,} | {row['no_box_passes']} | {cells} | "
              f"{row['mean']['ap@0.25']:.3f} | {row['mean']['ap@0.5']:.3f} |")
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
