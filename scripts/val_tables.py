"""The shipped model's val table from `scatterdet eval --out` runs: per class AP and recall at
IoU 0.25 and 0.5, with and without 2D boxes, on the val scenes as generated and with the world
turned, and the depth errors; written as docs/val_metrics.{md,json} and, with --manifest,
into the bundle's manifest (``metrics.val_settings``).

    .venv/bin/python scripts/val_tables.py NAME=EVAL_DIR ... [--out docs] [--manifest M]

NAME is the column group's title (e.g. "2D boxes", "no 2D boxes", "2D boxes, world +37 deg");
EVAL_DIR holds the metrics.json that `scatterdet eval --out EVAL_DIR` wrote.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from runtime.bundle import write_manifest


def _fmt(v: float | None) -> str:
    return "n/a" if v is None else f"{v:.3f}"


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("runs", nargs="+", help="NAME=EVAL_DIR")
    ap.add_argument("--out", type=Path, default=Path("docs"))
    ap.add_argument("--manifest", type=Path)
    args = ap.parse_args()
    settings = {}
    for item in args.runs:
        name, _, folder = item.partition("=")
        rec = json.loads((Path(folder) / "metrics.json").read_text())
        settings[name] = {k: rec[k] for k in ("scenes", "frames", "use_2d_boxes", "oracle_depth",
                                              "metrics", "depth") if k in rec}
        settings[name]["turn_world_degrees"] = rec.get("turn_world_degrees")
    names = list(settings)
    classes = list(next(iter(settings.values()))["metrics"]["classes"])
    head = "| class | " + " | ".join(f"{n}: AP@0.25 / R@0.25 / AP@0.5 / R@0.5" for n in names)
    lines = [head + " |", "| --- |" + " --- |" * len(names)]
    for c in [*classes, "mean"]:
        cells = []
        for n in names:
            m = settings[n]["metrics"]
            e = m["mean"] if c == "mean" else m["classes"][c]
            cells.append(" / ".join(_fmt(e[k]) for k in ("ap@0.25", "recall@0.25", "ap@0.5",
                                                         "recall@0.5")))
        label = "**mean**" if c == "mean" else c
        lines.append(f"| {label} | " + " | ".join(cells) + " |")
    depth = [f"- {n}: AbsRel {d['abs_rel']:.3f}, RMSE {d['rmse']:.3f} m, delta<1.25 "
             f"{d['delta1']:.3f} ({d['pixels']} pixels)"
             for n in names if (d := settings[n].get("depth")) and d.get("pixels")]
    md = "\n".join(lines) + "\n"
    if depth:
        md += "\ndepth of the keyframes (feature resolution):\n" + "\n".join(depth) + "\n"
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "val_metrics.md").write_text(md)
    (args.out / "val_metrics.json").write_text(json.dumps(settings, indent=2) + "\n")
    if args.manifest:
        man = json.loads(args.manifest.read_text())
        man.setdefault("metrics", {})["val_settings"] = settings
        write_manifest(args.manifest.parent, man, args.manifest.name)
    print(md)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
