"""Why the 3D stages find less on another look: every ground-truth object sorted by what the
bundle's detections do with it, on sets of scenes side by side.

    .venv/bin/python studies/look_gap.py models/scatterdet-synth \\
        --set val=data/synth/val:36 --set probe6=runs/broad_probe6/train:36 \\
        [--oracle-depth] [--images-only] [--threshold 0.05] [--out runs/look_gap.json]

Each scene runs through ``Detector.detect`` (its own 2D boxes unless ``--images-only``; the
scene's rendered depth with ``--oracle-depth``) and keeps the detections over
``--threshold``. Each ground-truth object then falls in the first of:

- **found**: a detection of its class overlaps it at 3D IoU >= 0.25;
- **other class**: a detection of another class does;
- **misplaced**: a detection centre lies within 0.3 m of its centre, but none overlaps at 0.25
  (the box's size, height or turn is off);
- **missed**: no detection centre within 0.3 m.

Printed per set: the shares, and for the found ones the median IoU and the median absolute
log ratio of detected to true volume; per class the shares of found and missed. Where the
scene has the objects' meshes and rendered depth, each object's **seen** share is the part of
its mesh vertices that some keyframe sees unoccluded (inside the image, within 5 cm of the
rendered depth there); printed are the objects seen below 10% and the median seen share of
each kind.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from runtime.boxes import box_iou_3d  # noqa: E402
from runtime.scene import Scene, read_scene  # noqa: E402
from sdk.detector import Detector  # noqa: E402
from sdk.evaluate import without_boxes2d  # noqa: E402
from studies.mvdepth_params import scene_set  # noqa: E402

KINDS = ("found", "other class", "misplaced", "missed")


def seen_shares(scene: Scene, frames: int) -> list[float | None]:
    """Per ground-truth object the share of its mesh vertices that some keyframe (the first
    ``frames``, evenly spaced) sees unoccluded; None where the scene has no mesh or depth."""
    import trimesh

    chosen = scene.frames[:: max(1, len(scene.frames) // frames)][:frames]
    depths = [fr.depth_m() for fr in chosen]  # read once, for every object
    if any(d is None for d in depths):
        return [None] * len(scene.objects or ())
    views = [(fr.pose, fr.depth_intrinsics(d.shape), d) for fr, d in zip(chosen, depths)]
    out: list[float | None] = []
    for obj in scene.objects or ():
        path = scene.mesh_paths.get(obj.id)
        if path is None:
            out.append(None)
            continue
        verts = np.asarray(trimesh.load(path, process=False).vertices, np.float64)
        seen = np.zeros(len(verts), bool)
        for pose, K, depth in views:
            cam = (verts - pose[:3, 3]) @ pose[:3, :3]  # world -> camera
            z = cam[:, 2]
            with np.errstate(divide="ignore", invalid="ignore"):
                uv = (cam @ K.T)[:, :2] / z[:, None]
                u = np.floor(uv[:, 0])
                v = np.floor(uv[:, 1])
            h, w = depth.shape
            ok = (z > 0.05) & (u >= 0) & (u < w) & (v >= 0) & (v < h)
            d = np.zeros(len(verts))
            d[ok] = depth[v[ok].astype(np.int64), u[ok].astype(np.int64)]
            seen |= ok & (d > 0) & (z <= d + 0.05)
        out.append(float(seen.mean()) if len(verts) else None)
    return out


def sort_objects(gt_boxes: np.ndarray, gt_labels: list[str], det_boxes: np.ndarray,
                 det_labels: list[str]) -> list[dict[str, object]]:
    """One row per ground-truth object: its kind (KINDS), its class, and for found ones the
    IoU and |log(detected / true volume)| of its best same-class detection."""
    rows: list[dict[str, object]] = []
    iou = (box_iou_3d(gt_boxes, det_boxes) if len(gt_boxes) and len(det_boxes)
           else np.zeros((len(gt_boxes), len(det_boxes))))
    same = np.array([[g == d for d in det_labels] for g in gt_labels], bool).reshape(iou.shape)
    for i, label in enumerate(gt_labels):
        row: dict[str, object] = {"label": label}
        best_same = np.where(same[i], iou[i], 0.0)
        if best_same.size and best_same.max() >= 0.25:
            j = int(best_same.argmax())
            vol = np.prod(det_boxes[j, 3:6]) / max(np.prod(gt_boxes[i, 3:6]), 1e-9)
            row.update(kind="found", iou=float(best_same[j]), log_volume=float(abs(np.log(vol))))
        elif iou[i].size and iou[i].max() >= 0.25:
            row["kind"] = "other class"
        elif len(det_boxes) and np.linalg.norm(det_boxes[:, :3] - gt_boxes[i, :3],
                                               axis=1).min() <= 0.3:
            row["kind"] = "misplaced"
        else:
            row["kind"] = "missed"
        rows.append(row)
    return rows


def summarize(rows: list[dict[str, object]]) -> dict[str, object]:
    n = max(len(rows), 1)
    found = [r for r in rows if r["kind"] == "found"]
    classes = sorted({str(r["label"]) for r in rows})
    per_class = {}
    for c in classes:
        rc = [r for r in rows if r["label"] == c]
        per_class[c] = {"objects": len(rc),
                        "found": sum(r["kind"] == "found" for r in rc) / len(rc),
                        "missed": sum(r["kind"] == "missed" for r in rc) / len(rc)}
    seen = [r for r in rows if r.get("seen") is not None]
    by_kind = {k: [float(r["seen"]) for r in seen if r["kind"] == k] for k in KINDS}  # type: ignore[arg-type]
    return {"objects": len(rows),
            "seen_below_10pct": (sum(float(r["seen"]) < 0.1 for r in seen) / len(seen)  # type: ignore[arg-type]
                                 if seen else None),
            "median_seen": {k: float(np.median(v)) if v else None for k, v in by_kind.items()},
            **{k: sum(r["kind"] == k for r in rows) / n for k in KINDS},
            "found_median_iou": float(np.median([r["iou"] for r in found])) if found else None,
            "found_median_abs_log_volume": (float(np.median([r["log_volume"] for r in found]))
                                            if found else None),
            "per_class": per_class}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("bundle", type=Path)
    ap.add_argument("--set", action="append", required=True, metavar="NAME=DIR[:N]")
    ap.add_argument("--oracle-depth", action="store_true")
    ap.add_argument("--images-only", action="store_true")
    ap.add_argument("--threshold", type=float, default=0.05)
    ap.add_argument("--frames", type=int, default=50)
    ap.add_argument("--out", type=Path)
    args = ap.parse_args()
    det = Detector(args.bundle)
    report: dict[str, object] = {"bundle": str(args.bundle), "oracle_depth": args.oracle_depth,
                                 "images_only": args.images_only,
                                 "threshold": args.threshold, "sets": {}}
    for spec in args.set:
        name, scenes = scene_set(spec)
        rows: list[dict[str, object]] = []
        for path in scenes:
            scene = read_scene(path)
            if scene.objects is None:
                raise SystemExit(f"{path}: no annotation.json to score against")
            given = without_boxes2d(scene) if args.images_only else scene
            res = det.detect(given, max_frames=args.frames, oracle_depth=args.oracle_depth,
                             score_threshold=args.threshold)
            objs = scene.objects
            gt = np.array([[*o.center, *o.size, o.yaw] for o in objs], np.float64).reshape(-1, 7)
            dets = np.array([d.box for d in res.detections], np.float64).reshape(-1, 7)
            sorted_rows = sort_objects(gt, [o.label for o in objs], dets,
                                       [d.label for d in res.detections])
            for row, share in zip(sorted_rows, seen_shares(scene, args.frames)):
                row["seen"] = share
            rows += sorted_rows
        s = summarize(rows)
        report["sets"][name] = s  # type: ignore[index]
        print(f"{name} ({len(scenes)} scenes, {s['objects']} objects): "
              + ", ".join(f"{k} {s[k]:.3f}" for k in KINDS)
              + f"; found: median IoU {s['found_median_iou']}, median |log volume ratio| "
              f"{s['found_median_abs_log_volume']}; seen below 10%: {s['seen_below_10pct']}, "
              f"median seen share by kind {s['median_seen']}", flush=True)
        for c, v in s["per_class"].items():  # type: ignore[union-attr]
            print(f"    {c}: {v['objects']} objects, found {v['found']:.2f}, "
                  f"missed {v['missed']:.2f}")
    if args.out:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(json.dumps(report, indent=2))
        print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
