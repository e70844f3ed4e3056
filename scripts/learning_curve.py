"""The learning curve of a training run: every snapshot in RUN/snapshots/ (written every
``snapshot_every`` steps, ``train.config.TrainConfig``) evaluated on the val split, against
the run's training hours.

    .venv/bin/python scripts/learning_curve.py RUN [--data data/synth --limit N --frames 50
        --threads 1 --fuse-iou F --also-fused F --plot docs/img/learning_curve.png
        --table docs/learning_curve.json]

Evaluations are appended to RUN/curve.jsonl as they finish, so the script can run beside the
training (at low priority) and be re-run to pick up new snapshots; each row holds the stage,
step, stage hours, mAP@0.25 and @0.5 (ground-truth 2D boxes), and chair AP.

A run started (``init``) from another run's final weights continues that run's curve:
``--continues TABLE`` (the earlier run's ``--table`` output) puts its rows first and shifts this
run's hours and steps by the earlier run's last row, so the curve is one line of total hours.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from safetensors import safe_open


def _meta(path: Path) -> dict[str, str]:
    with safe_open(str(path), framework="numpy") as f:
        return dict(f.metadata() or {})


def evaluate_snapshots(run: Path, data: Path, limit: int | None, frames: int,
                       threads: int, stage: str | None = None,
                       fuse_iou: float | None = None, refine: bool = True) -> list[dict]:
    """fuse_iou: decode with this centre fusion instead of the snapshot's own (0 = plain NMS,
    as every point of the earlier curves); a snapshot's row is kept per fusion setting.
    refine: False leaves out the multi-view refinement of a snapshot whose config has it (the
    decoding of the curve's points before it); a run's curve.jsonl holds one kind."""
    import dataclasses

    from export.eval_torch import load_detector
    from sdk.evaluate import evaluate, scene_dirs

    curve_path = run / "curve.jsonl"
    done = {}
    if curve_path.exists():
        for line in curve_path.read_text().splitlines():
            rec = json.loads(line)
            done[(rec["snapshot"], rec.get("fuse_iou", 0.0))] = rec
    scenes = scene_dirs(data, "val", limit)
    pattern = f"{stage}_*.safetensors" if stage else "*.safetensors"
    wanted = set()
    for snap in sorted((run / "snapshots").glob(pattern)):
        if fuse_iou is not None and (snap.name, float(fuse_iou)) in done:
            wanted.add((snap.name, float(fuse_iou)))  # evaluated before: no need to load it
            continue
        meta = _meta(snap)
        det = load_detector(str(snap), threads)
        pipe = det.pipeline
        glue = pipe.glue if refine else dataclasses.replace(pipe.glue, refine=None)
        if fuse_iou is not None:
            glue = dataclasses.replace(glue, fuse_iou=float(fuse_iou))
        if glue != pipe.glue:
            det.pipeline = pipe.with_glue(glue)
        key = (snap.name, det.pipeline.glue.fuse_iou)
        wanted.add(key)
        if key in done:
            continue
        ev = evaluate(det, scenes, max_frames=frames, progress=False)
        rep = ev.report.to_dict()
        rec = {"snapshot": snap.name, "stage": meta.get("stage"), "step": int(meta["step"]),
               "stage_hours": float(meta["stage_seconds"]) / 3600.0, "scenes": len(scenes),
               "map25": rep["mean"]["ap@0.25"], "map50": rep["mean"]["ap@0.5"],
               "chair_ap25": rep["classes"]["chair"]["ap@0.25"],
               "chair_ap50": rep["classes"]["chair"]["ap@0.5"],
               "fuse_iou": key[1], "refine": det.pipeline.glue.refine is not None}
        with curve_path.open("a") as f:
            f.write(json.dumps(rec) + "\n")
        print(json.dumps(rec), flush=True)
        done[key] = rec
    rows = [r for k, r in done.items() if k in wanted]
    return sorted(rows, key=lambda r: (r["stage"] or "", r["step"]))


def continued(rows: list[dict], table: Path) -> list[dict]:
    """The earlier run's rows, then ``rows`` shifted by its last row's hours and steps."""
    prev = json.loads(table.read_text())
    before = [dict(r, run=r.get("run", prev["run"])) for r in prev["rows"]]  # nested runs kept
    last = before[-1]
    return before + [dict(r, step=r["step"] + last["step"],
                          stage_hours=r["stage_hours"] + last["stage_hours"]) for r in rows]


def plot(rows: list[dict], out: Path, title: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6, 3.6), dpi=110)
    hours = [r["stage_hours"] for r in rows]
    ax.plot(hours, [r["map25"] for r in rows], "o-", label="mAP@0.25")
    ax.plot(hours, [r["map50"] for r in rows], "s-", label="mAP@0.5")
    ax.plot(hours, [r["chair_ap50"] for r in rows], "^--", label="chair AP@0.5", alpha=0.7)
    fused = [r for r in rows if "map25_fused" in r]
    if fused:  # the same snapshots decoded with centre fusion, where measured
        fh = [r["stage_hours"] for r in fused]
        ax.plot(fh, [r["map25_fused"] for r in fused], "o-", color="C0", mfc="none", alpha=0.6,
                label=f"mAP@0.25, centre fusion {fused[-1]['fuse_iou_fused']:g}")
        ax.plot(fh, [r["map50_fused"] for r in fused], "s-", color="C1", mfc="none", alpha=0.6,
                label="mAP@0.5, centre fusion")
    turns = [(a, b) for a, b in zip(rows, rows[1:]) if a.get("run") != b.get("run")]
    for k, (a, b) in enumerate(turns):  # where a continued run takes over, labels staggered
        ax.axvline(a["stage_hours"], color="grey", ls="--", lw=1)
        ax.annotate(f" {b.get('label') or b['run']}", (a["stage_hours"], 0.95 - 0.06 * k),
                    fontsize=7, color="grey")
    ax.axhline(0.50, color="C0", ls=":", lw=1, label="floor mAP@0.25 (0.50)")
    ax.axhline(0.25, color="C1", ls=":", lw=1, label="floor mAP@0.5 (0.25)")
    ax.set_xlabel("detection-stage training hours (this machine)")
    ax.set_ylabel("val AP")
    ax.set_ylim(0, 1)
    ax.grid(alpha=0.3)
    ax.legend(loc="upper left", bbox_to_anchor=(0.0, 0.93 - 0.06 * len(turns)),
              fontsize=7, ncol=2)  # below the labels
    ax.set_title(title, fontsize=9)
    fig.tight_layout()
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("run", type=Path)
    ap.add_argument("--data", type=Path, default=Path("data/synth"))
    ap.add_argument("--limit", type=int)
    ap.add_argument("--frames", type=int, default=50)
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--plot", type=Path)
    ap.add_argument("--table", type=Path, help="write the rows as JSON here")
    ap.add_argument("--label", help="the continued run's note in the picture (default its path)")
    ap.add_argument("--stage", help="only this stage's snapshots (e.g. detect)")
    ap.add_argument("--continues", type=Path, metavar="TABLE",
                    help="the --table of the run this one started from")
    ap.add_argument("--fuse-iou", type=float, metavar="F",
                    help="decode with this centre fusion (0 = plain NMS) instead of the "
                    "snapshot's own")
    ap.add_argument("--also-fused", type=float, metavar="F",
                    help="evaluate every snapshot with centre fusion F too and draw it beside")
    ap.add_argument("--no-refine", action="store_true",
                    help="leave out the multi-view refinement (as the earlier curves decoded)")
    args = ap.parse_args()
    refine = not args.no_refine
    rows = evaluate_snapshots(args.run, args.data, args.limit, args.frames, args.threads,
                              args.stage, args.fuse_iou, refine)
    if args.also_fused is not None:
        fused = {r["snapshot"]: r for r in evaluate_snapshots(
            args.run, args.data, args.limit, args.frames, args.threads, args.stage,
            args.also_fused, refine)}
        rows = [dict(r, map25_fused=fused[r["snapshot"]]["map25"],
                     map50_fused=fused[r["snapshot"]]["map50"],
                     fuse_iou_fused=args.also_fused) for r in rows]
    if args.continues:
        rows = [dict(r, run=str(args.run), label=args.label) for r in rows]
        rows = continued(rows, args.continues)
    if args.table:
        args.table.parent.mkdir(parents=True, exist_ok=True)
        args.table.write_text(json.dumps({"run": str(args.run), "rows": rows}, indent=2))
    if args.plot and rows:
        plot(rows, args.plot, f"{args.run.name}: val ({rows[-1]['scenes']} scenes, "
             f"{args.frames} keyframes, GT 2D boxes)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
