"""What the multi-view 2D-box refinement of the centres (``runtime.refine``) buys on val.

    .venv/bin/python studies/refine_study.py BUNDLE [--data data/synth --split val --limit N
        --frames 50 --threads 2 --cache runs/refine_cache.pkl --out runs/refine_study.json
        --library runs/shape_decoder --hull-points 16 24 48 96 192]

Every scene runs once through the bundle with the refinement off (the candidate threshold, as
``scatterdet eval`` scores); its detections, keyframes (intrinsics, poses, 2D boxes) and ground
truth are cached (``--cache``: a second run reads them), the keyframes brought to the network's
pixels, and each setting of :data:`GRID` is applied to the cached detections as
``runtime.glue.refine_detections`` applies it (fit, then the NMS at 0.25) and scored, beside
the unrefined boxes and the ground-truth-centre oracle of ``studies/decode_study.py``. Also
the median centre error (to the nearest same-class ground-truth box within 1 m). With
``--library`` (a ``scatterdet shape-decoder`` run) each ``--hull-points`` count adds a row with
the class hulls of that many points (``train.shape_library.class_hulls``) in place of the
bundle's.
"""

from __future__ import annotations

import argparse
import json
import pickle
import sys
from dataclasses import replace
from pathlib import Path

import numpy as np
from tqdm import tqdm

GRID = [
    {},
    {"hulls": None},
    {"hulls": None, "keep_size": 0.0},
    {"keep_size": 0.0},
    {"keep_size": 1.0},
    {"flip_classes": (), "quarter_classes": ()},
    {"flip_classes": (0,), "quarter_classes": ()},
    {"flip_classes": tuple(range(9))},
    {"quarter_classes": (0,)},
    {"quarter_classes": tuple(range(9))},
    {"rescore": 0.0},
    {"rescore": 1.0},
    {"rescore": 0.0, "nms": False},
    {"fit_yaw": False},
    {"size_prior": 25.0, "yaw_prior": 25.0},
    {"size_prior": 250.0, "yaw_prior": 250.0},
    {"robust_px": 1.0},
    {"robust_px": 4.0},
    {"min_views": 2},
    {"min_views": 5},
    {"min_iou": 0.3},
    {"max_shift": 0.5},
    {"steps": 8},
    {"rounds": 6},
]
"""Changes to the bundle's :class:`runtime.refine.RefineParams` (network pixels) scored;
``hulls`` None: the box corners instead of the bundle's class hulls; ``nms``: False leaves out
the NMS after the fit (``runtime.glue.refine_detections`` runs it)."""


def collect(args: argparse.Namespace) -> list[dict]:
    from runtime.scene import CLASSES, read_scene
    from sdk.detector import Detector
    from sdk.evaluate import scene_dirs

    det = Detector(args.bundle, threads=args.threads)
    det.pipeline.glue = replace(det.pipeline.glue, refine=None)  # the boxes as detected
    out = []
    for path in tqdm(scene_dirs(args.data, args.split, args.limit), desc="scenes", unit="scene"):
        scene = read_scene(path)
        res = det.detect(scene, max_frames=args.frames, score_threshold=det.candidate_threshold)
        frames = res.frames
        out.append({
            "boxes": res.boxes, "labels": res.labels, "scores": res.scores,
            "K": np.stack([f.K for f in frames]), "poses": np.stack([f.pose for f in frames]),
            "image_size": frames[0].image_size,
            "frame_boxes": [np.array([b.bbox for b in (f.boxes2d or ())]).reshape(-1, 4)
                            for f in frames],
            "frame_labels": [np.array([CLASSES.index(b.label) for b in (f.boxes2d or ())],
                                      dtype=np.int64) for f in frames],
            "gt": scene.gt_boxes(),
        })
    return out


def centre_errors(boxes: np.ndarray, labels: np.ndarray, gt_boxes: np.ndarray,
                  gt_labels: np.ndarray, reach: float = 1.0) -> np.ndarray:
    """Distance of each detection's centre to the nearest same-class ground-truth centre
    within ``reach`` metres (detections with none left out)."""
    errs = []
    for b, lab in zip(boxes, labels):
        g = gt_boxes[gt_labels == lab]
        if not len(g):
            continue
        d = np.linalg.norm(g[:, :3] - b[:3], axis=1).min()
        if d <= reach:
            errs.append(d)
    return np.asarray(errs)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("bundle", type=Path)
    ap.add_argument("--data", type=Path, default=Path("data/synth"))
    ap.add_argument("--split", default="val")
    ap.add_argument("--limit", type=int, default=None)
    ap.add_argument("--frames", type=int, default=50)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--cache", type=Path, default=None)
    ap.add_argument("--out", type=Path, default=None)
    ap.add_argument("--library", type=Path, default=None,
                    help="shape-decoder run whose training objects make the --hull-points rows")
    ap.add_argument("--hull-points", type=int, nargs="*", default=[])
    args = ap.parse_args()
    if args.hull_points and args.library is None:
        ap.error("--hull-points needs --library")

    from runtime.bundle import load_bundle
    from runtime.glue import RawDetections, refine_detections
    from runtime.metrics import SceneDetections, SceneGroundTruth, evaluate_detections
    from runtime.refine import RefineParams, refine_boxes
    from runtime.scene import CLASSES

    sys.path.insert(0, str(Path(__file__).resolve().parent))
    from decode_study import with_ground_truth

    if args.cache is not None and args.cache.exists():
        scenes = pickle.loads(args.cache.read_bytes())
    else:
        scenes = collect(args)
        if args.cache is not None:
            args.cache.parent.mkdir(parents=True, exist_ok=True)
            args.cache.write_bytes(pickle.dumps(scenes))
    gts = [SceneGroundTruth(*s["gt"]) for s in scenes]
    bundle = load_bundle(args.bundle)
    net_w = bundle.glue.image_size[0]  # the pipeline refines in network pixels
    for s in scenes:
        f = net_w / s["image_size"][0]
        if f != 1.0:
            s["K"] = s["K"] * np.array([[f], [f], [1.0]])
            s["frame_boxes"] = [b * f for b in s["frame_boxes"]]
            s["image_size"] = (round(s["image_size"][0] * f), round(s["image_size"][1] * f))

    def score(name: str, boxes: list[np.ndarray], scores: list[np.ndarray] | None = None
              ) -> dict:
        keep = [~np.isnan(b[:, 0]) for b in boxes]  # rows the NMS after the fit dropped
        scores = [s["scores"] for s in scenes] if scores is None else scores
        preds = [SceneDetections(b[k], s["labels"][k], sc[k])
                 for b, k, s, sc in zip(boxes, keep, scenes, scores)]
        rep = evaluate_detections(preds, gts, CLASSES)
        errs = np.concatenate([centre_errors(p.boxes, p.labels, *s["gt"])
                               for p, s in zip(preds, scenes)])
        row = {"setting": name, "map25": round(rep.at(0.25).mean_ap, 4),
               "map50": round(rep.at(0.5).mean_ap, 4),
               "chair25": round(rep.at(0.25).ap[0], 4),
               "chair50": round(rep.at(0.5).ap[0], 4),
               "centre_err_median": round(float(np.median(errs)), 4)}
        print(json.dumps(row), flush=True)
        return row

    rows = [score("as detected", [s["boxes"] for s in scenes]),
            score("ground-truth centre", [with_ground_truth(s["boxes"], s["labels"], *s["gt"],
                                                            (0, 1, 2)) for s in scenes])]
    grid: list[dict] = [dict(c) for c in GRID]
    if args.hull_points:
        from train.shape_library import ShapeLibrary, class_hulls

        lib = ShapeLibrary.load(args.library / "library_train.npz")
        for n in args.hull_points:
            hulls = RefineParams.from_mapping({"hulls": class_hulls(lib, len(CLASSES), n)}).hulls
            grid.append({"hulls": hulls, "label": f"class hulls of {n} points"})
    for change in grid:
        label = change.pop("label", None)
        nms = change.pop("nms", True)
        params = replace(bundle.glue.refine or RefineParams(), **change)
        glue = replace(bundle.glue, refine=params)
        boxes, moved, scores = [], [], []
        for s in scenes:
            b, v, _ = refine_boxes(s["boxes"], s["labels"], s["frame_boxes"], s["frame_labels"],
                                s["K"], s["poses"], s["image_size"], params)
            moved.append(float(np.mean(v > 0)) if len(v) else 0.0)
            if nms:  # as the pipeline runs it; rows it drops are NaN for score()
                n = len(s["boxes"])
                raw = RawDetections(boxes=s["boxes"], labels=s["labels"],
                                    scores=s["scores"].astype(np.float32),
                                    class_probs=np.zeros((n, len(CLASSES)), np.float32),
                                    proposal=np.arange(n))
                kept = refine_detections(raw, s["frame_boxes"], s["frame_labels"], s["K"],
                                         s["poses"], glue)
                b = np.full_like(b, np.nan)
                b[kept.proposal] = kept.boxes
                sc = np.array(s["scores"], dtype=np.float64, copy=True)
                sc[kept.proposal] = kept.scores
            else:
                sc = s["scores"]
            boxes.append(b)
            scores.append(sc)
        if not nms:
            change["nms"] = False
        if label is None:
            label = json.dumps(change) if change else "refined (defaults)"
        row = score(label, boxes, scores)
        row["moved_fraction"] = round(float(np.mean(moved)), 3)
        rows.append(row)
    if args.out:
        args.out.write_text(json.dumps({"bundle": str(args.bundle), "scenes": len(scenes),
                                        "rows": rows}, indent=2))


if __name__ == "__main__":
    main()
