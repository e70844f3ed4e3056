"""`scatterdet eval MODEL`: the paper's Table 2 on a split of scene directories; with
``--recon`` also its Table 4 (reconstruction, ``sdk.recon_eval``) for all nine classes.

MODEL is a bundle directory (onnxruntime, torch-free) or a training checkpoint
(``.safetensors`` with its run's ``config.json`` beside it; eager PyTorch). Scenes without
``annotation.json`` (real scans with sensor depth) are scored on depth alone, as with
``--depth-only``.
"""

from __future__ import annotations

import argparse
import json
import math
from pathlib import Path
from typing import Any


def add_parser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("eval", help="score a bundle or checkpoint on a split (paper Table 2)")
    p.add_argument("model", help="bundle directory, or a .safetensors checkpoint of a run")
    p.add_argument("--data", default="data/synth", help="dataset root (with val/) or split dir")
    p.add_argument("--split", default="val")
    p.add_argument("--limit", type=int, help="evaluate only the first N scenes")
    p.add_argument("--frames", type=int, default=50, help="keyframes per scene (default 50)")
    p.add_argument("--no-2d-boxes", action="store_true", help="scatter whole images")
    p.add_argument("--images-only", action="store_true",
                   help="drop the scenes' 2D boxes, as a scan without boxes2d/ comes: the "
                   "bundle's 2D detector finds them (and its own 2D AP is scored too)")
    p.add_argument("--no-refine", action="store_true",
                   help="leave out the multi-view refinement of the detections (the boxes as "
                        "the detection head decoded them)")
    p.add_argument("--oracle-depth", action="store_true",
                   help="scatter from the scenes' depth frames (an upper bound)")
    p.add_argument("--monocular-depth", action="store_true",
                   help="scatter the image stage's own depth: leave out the bundle's plane "
                   "sweep over the keyframes' posed neighbours (runtime.mvdepth)")
    p.add_argument("--threads", type=int, help="intra-op threads")
    p.add_argument("--turn-world", type=float, metavar="DEGREES",
                   help="evaluate every scene in a world frame turned by this yaw about z "
                   "(and shifted), ground truth turned with it")
    p.add_argument("--recon", action="store_true",
                   help="also score the reconstructed meshes (paper Table 4; needs a model "
                   "with the reconstruction branch and scenes with meshes/)")
    p.add_argument("--depth-only", action="store_true",
                   help="score the predicted depth alone against the scenes' depth frames "
                   "(AbsRel, RMSE, delta<1.25, median scale); the default when no scene has "
                   "annotation.json")
    p.add_argument("--out", help="folder for metrics.json and metrics.md (and recon.json, "
                   "recon.md with --recon)")
    p.set_defaults(run=run, load_detector=load_detector)


def load_detector(model: str, threads: int | None = None):
    """A Detector for a bundle directory (``scatterdet eval`` runs
    ``export.eval_torch.load_detector``, which loads training checkpoints too)."""
    from sdk.detector import Detector

    path = Path(model)
    if path.is_dir() and (path / "manifest.json").exists():
        return Detector(path, threads=threads)
    raise ValueError(f"{model}: not a bundle directory (no manifest.json)")


def run(args: argparse.Namespace) -> int:
    from sdk.evaluate import evaluate, scene_dirs

    detector = args.load_detector(args.model, args.threads)
    if args.monocular_depth:
        detector.pipeline = detector.pipeline.with_multiview_depth(None)
    sweep = detector.pipeline.multiview_depth
    args.multiview_depth = None if sweep is None else sweep.to_mapping()
    if args.recon and not detector.has_reconstruction:
        raise ValueError(f"{args.model}: --recon needs a model with the reconstruction branch "
                         "(train the recon stage and export it)")
    scenes = scene_dirs(Path(args.data), args.split, args.limit)
    if args.depth_only or not any((p / "annotation.json").is_file() for p in scenes):
        return run_depth(args, detector, scenes)
    if args.images_only and args.no_2d_boxes:
        raise ValueError("--images-only and --no-2d-boxes exclude each other: --no-2d-boxes "
                         "already scatters whole images")
    ev = evaluate(detector, scenes, max_frames=args.frames, use_2d_boxes=not args.no_2d_boxes,
                  oracle_depth=args.oracle_depth, meshes=args.recon, refine=not args.no_refine,
                  world_yaw=None if args.turn_world is None else math.radians(args.turn_world),
                  images_only=args.images_only)
    sources = sorted({r.box_source for r in ev.results})
    table = ev.report.to_markdown()
    table += f"\n\n2D boxes: {', '.join(sources)}"
    ap2d = None
    if args.images_only and detector.pipeline.has_detector2d:
        from sdk.evaluate import evaluate_detector2d

        ap2d = evaluate_detector2d(detector, scenes, max_frames=args.frames)
        per = ", ".join(f"{c} {a:.3f}" for c, a in ap2d["per_class_ap@0.5"].items()
                        if a is not None)
        table += (f"\n\nthe 2D detector on the keyframes ({ap2d['frames']} frames): "
                  f"mAP@0.5 {ap2d['mAP@0.5']:.3f}, mAP@0.75 {ap2d['mAP@0.75']:.3f}, recall@0.5 "
                  f"{ap2d['recall@0.5']:.3f}; AP@0.5 {per}")
    if ev.depth["pixels"]:
        d = ev.depth
        table += (f"\n\ndepth on the keyframes ({d['pixels']} pixels at feature resolution): "
                  f"AbsRel {d['abs_rel']:.3f}, RMSE {d['rmse']:.3f} m, MAE {d['mae']:.3f} m, "
                  f"delta<1.25 {d['delta1']:.3f}, scale (depth / predicted, median) "
                  f"{d['scale']:.3f}")
    print(table)
    recon = None
    if args.recon:
        from runtime.scene import read_scene
        from sdk.recon_eval import evaluate_reconstruction

        recon = evaluate_reconstruction(ev.results, [read_scene(p) for p in scenes],
                                        detector.classes)
        print("\nreconstruction (paper Table 4; IoU > 0.25, 2048 points, d = 0.004 m^2):")
        print(recon.to_markdown())
    timing = ", ".join(f"{k} {v:.0f}" for k, v in ev.stage_ms.items())
    print(f"\nmedian ms per scene: {timing}")
    if args.out:
        out = Path(args.out)
        out.mkdir(parents=True, exist_ok=True)
        record = {"model": str(args.model), "data": str(args.data), "split": args.split,
                  "scenes": len(scenes), "frames": args.frames,
                  "use_2d_boxes": not args.no_2d_boxes, "images_only": args.images_only,
                  "box_sources": sources, "detector2d_ap": ap2d,
                  "oracle_depth": args.oracle_depth,
                  "multiview_depth": args.multiview_depth,
                  "refine": not args.no_refine,
                  "turn_world_degrees": args.turn_world,
                  "metrics": ev.report.to_dict(), "depth": ev.depth,
                  "median_stage_ms": ev.stage_ms}
        (out / "metrics.json").write_text(json.dumps(record, indent=2))
        (out / "metrics.md").write_text(table + "\n")
        print(f"wrote {out / 'metrics.json'} and {out / 'metrics.md'}")
        if recon is not None:
            (out / "recon.json").write_text(json.dumps(
                {"model": str(args.model), "data": str(args.data), "split": args.split,
                 "scenes": len(scenes), "frames": args.frames, **recon.to_dict()}, indent=2))
            (out / "recon.md").write_text(recon.to_markdown() + "\n")
            print(f"wrote {out / 'recon.json'} and {out / 'recon.md'}")
    return 0


DETECTION_ONLY = ("no_2d_boxes", "images_only", "no_refine", "oracle_depth", "turn_world",
                  "recon")
"""Options that have no meaning for depth alone."""


def run_depth(args: argparse.Namespace, detector: Any, scenes: list[Path]) -> int:
    """``scatterdet eval --depth-only`` (or scenes without annotation): the predicted depth
    against the scenes' depth frames, pooled and per scene."""
    from sdk.evaluate import evaluate_depth

    given = [f"--{k.replace('_', '-')}" for k in DETECTION_ONLY
             if getattr(args, k) not in (None, False)]
    if given:
        why = "--depth-only" if args.depth_only else "scenes without annotation.json"
        raise ValueError(f"{', '.join(given)}: detection options, but {why} scores depth "
                         "alone")
    ev = evaluate_depth(detector, scenes, max_frames=args.frames)
    lines = [f"depth alone ({len(scenes)} scenes, {ev.frames} keyframes at feature resolution"
             + (f"; {ev.without_depth} keyframes without a depth frame left out"
                if ev.without_depth else "") + ")", "",
             "| scene | pixels | AbsRel | RMSE (m) | MAE (m) | delta<1.25 | scale (depth / "
             "predicted, median) |", "| --- | --- | --- | --- | --- | --- | --- |"]
    for name, d in (*ev.per_scene, ("all", ev.depth)):
        lines.append(f"| {name} | {d['pixels']} | {d['abs_rel']:.3f} | {d['rmse']:.3f} | "
                     f"{d['mae']:.3f} | {d['delta1']:.3f} | {d['scale']:.3f} |")
    table = "\n".join(lines)
    print(table)
    sweep_ms = ("" if ev.multiview_depth_ms is None
                else f", multiview_depth {ev.multiview_depth_ms:.0f}")
    print(f"\nmedian ms per scene: image_encoder {ev.image_encoder_ms:.0f}{sweep_ms}")
    if args.out:
        out = Path(args.out)
        out.mkdir(parents=True, exist_ok=True)
        record = {"model": str(args.model), "data": str(args.data), "split": args.split,
                  "scenes": len(scenes), "frames": args.frames, "depth_only": True,
                  "keyframes_scored": ev.frames, "keyframes_without_depth": ev.without_depth,
                  "multiview_depth": args.multiview_depth,
                  "depth": ev.depth, "per_scene": dict(ev.per_scene),
                  "median_stage_ms": {"image_encoder": ev.image_encoder_ms,
                                      **({} if ev.multiview_depth_ms is None else
                                         {"multiview_depth": ev.multiview_depth_ms})}}
        (out / "metrics.json").write_text(json.dumps(record, indent=2))
        (out / "metrics.md").write_text(table + "\n")
        print(f"wrote {out / 'metrics.json'} and {out / 'metrics.md'}")
    return 0
