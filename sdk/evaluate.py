"""Evaluation of a Detector on scene directories: the paper's Table 2 (per-class AP and recall
at 3D IoU 0.25 and 0.5, VOC 11-point) with the torch-free metrics of ``runtime.metrics``."""

from __future__ import annotations

import dataclasses
import time
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from tqdm import tqdm

from runtime.metrics import (
    DepthErrors,
    DetectionReport,
    SceneDetections,
    SceneGroundTruth,
    best_f1_threshold,
    evaluate_detections,
)
from runtime.preprocess import depth_on_color_grid
from runtime.scene import Frame, Scene, read_scene, turn_scene
from sdk.detector import DetectionResult, Detector


@dataclass(frozen=True)
class Evaluation:
    """report: the metrics; results: one DetectionResult per scene, in order; scenes: ids;
    stage_ms: the median milliseconds of each pipeline step over the scenes; depth: the
    predicted depth's errors on the keyframes' depth frames (``DepthErrors.summary``), pixels 0
    when the scenes have no depth; best_f1: the score threshold of the best F1 at IoU 0.25
    over these scenes (``runtime.metrics.best_f1_threshold``)."""

    report: DetectionReport
    results: tuple[DetectionResult, ...]
    scenes: tuple[str, ...]
    stage_ms: dict[str, float]
    depth: dict[str, float | int | None]
    best_f1: dict[str, float] | None = None


def scene_dirs(data: Path, split: str = "val", limit: int | None = None) -> list[Path]:
    root = data / split if (data / split).is_dir() else data
    dirs = sorted(p for p in root.iterdir() if (p / "color").is_dir())
    if not dirs:
        raise ValueError(f"{root}: no scene directories (with a color/ folder)")
    return dirs[:limit] if limit else dirs


def evaluate(
    detector: Detector,
    scenes: Sequence[Path],
    *,
    max_frames: int = 50,
    use_2d_boxes: bool = True,
    oracle_depth: bool = False,
    progress: bool = True,
    meshes: bool = False,
    world_yaw: float | None = None,
    refine: bool = True,
    seed: int = 0,
    images_only: bool = False,
) -> Evaluation:
    """Run ``detector`` on every scene (which must have annotation.json) and score it;
    ``meshes`` also decodes every detection's mesh (for ``sdk.recon_eval``); ``world_yaw``
    (radians) evaluates every scene in a world frame turned by that angle about z (and shifted
    by a scene-dependent offset of up to 2 m), ground truth turned with it
    (``runtime.scene.turn_scene``); ``refine`` False leaves out the bundle's multi-view
    refinement (``Detector.detect``); ``seed`` seeds every scene's point sampling
    (``Detector.detect``); ``images_only`` drops the scenes' 2D boxes, as a scan without
    ``boxes2d/`` comes: the detector's own 2D detector (``Detector(detector2d=...)``) finds
    them, or whole images are scattered."""
    preds: list[SceneDetections] = []
    gts: list[SceneGroundTruth] = []
    results: list[DetectionResult] = []
    ids: list[str] = []
    depth = DepthErrors()
    for path in tqdm(scenes, desc="eval", unit="scene", disable=not progress):
        scene = read_scene(path)
        if scene.objects is None:
            raise ValueError(f"{path}: no annotation.json, nothing to evaluate against")
        if images_only:
            scene = without_boxes2d(scene)
        if world_yaw is not None:
            shift = np.random.default_rng(len(ids)).uniform(-2.0, 2.0, 3) * [1.0, 1.0, 0.0]
            scene = turn_scene(scene, world_yaw, shift)
        res = detector.detect(scene, use_2d_boxes=use_2d_boxes, max_frames=max_frames,
                              score_threshold=detector.candidate_threshold,
                              oracle_depth=oracle_depth, refine=refine, seed=seed,
                              **({"meshes": True} if meshes else {}))
        boxes, labels = scene.gt_boxes()
        preds.append(SceneDetections(res.boxes, res.labels, res.scores))
        gts.append(SceneGroundTruth(boxes, labels))
        results.append(res)
        ids.append(scene.scene_id)
        _add_depth(depth, res)
    report = evaluate_detections(preds, gts, detector.classes)
    best_f1 = best_f1_threshold(preds, gts, 0.25) if preds else None
    keys = list(results[0].timings) if results else []
    stage_ms = {k: float(np.median([r.timings.get(k, 0.0) for r in results])) for k in keys}
    return Evaluation(report=report, results=tuple(results), scenes=tuple(ids),
                      stage_ms=stage_ms, depth=depth.summary(), best_f1=best_f1)


def without_boxes2d(scene: Scene) -> Scene:
    """The scene as it would come without ``boxes2d/``: every frame's 2D boxes dropped."""
    return dataclasses.replace(scene, frames=tuple(dataclasses.replace(f, boxes2d=None)
                                                   for f in scene.frames))


def evaluate_detector2d(detector: Detector, scenes: Sequence[Path], *, max_frames: int = 50,
                        score_threshold: float = 0.02, max_per_frame: int = 32,
                        progress: bool = True) -> dict[str, Any]:
    """The bundle's 2D detector alone on the scenes' keyframes, against their 2D boxes: VOC AP
    per class at 2D IoU 0.5 and 0.75 (``runtime.metrics.evaluate_boxes2d``), in network
    pixels, with the median milliseconds of the stage per scene."""
    from runtime.metrics import evaluate_boxes2d

    pipe = detector.pipeline
    preds: list[Any] = []
    gts: list[tuple[np.ndarray, np.ndarray]] = []
    ms: list[float] = []
    for path in tqdm(scenes, desc="eval 2D", unit="scene", disable=not progress):
        net = detector.prepare(read_scene(path), max_frames=max_frames)
        if net.boxes is None or net.labels is None:
            raise ValueError(f"{path}: no boxes2d/, nothing to score a 2D detector against")
        found, took = pipe.detect_boxes2d(net.images, pipe.encode([net.images]),
                                          score_threshold=score_threshold,
                                          max_per_frame=max_per_frame)
        ms.append(took)
        for fb, b, lab in zip(found, net.boxes, net.labels):
            if b is None or lab is None:
                continue
            preds.append(fb)
            gts.append((b, lab))
    rep = evaluate_boxes2d(preds, gts, detector.classes, iou_thresholds=(0.5, 0.75))
    r50, r75 = rep.results
    return {"mAP@0.5": r50.mean_ap, "mAP@0.75": r75.mean_ap, "recall@0.5": r50.mean_recall,
            "per_class_ap@0.5": dict(zip(detector.classes, r50.ap)),
            "num_ground_truth": dict(zip(detector.classes, rep.num_ground_truth)),
            "frames": len(preds), "scenes": len(scenes),
            "median_ms_per_scene": float(np.median(ms)) if ms else None}


def _add_depth(errors: DepthErrors, result: DetectionResult) -> None:
    """Add a result's predicted keyframe depth against the frames' depth (where they have it),
    both at the network's feature resolution."""
    if result.depth is not None:
        add_frame_depth(errors, result.depth, result.frames)


def add_frame_depth(errors: DepthErrors, depth: np.ndarray, frames: Sequence[Frame]) -> int:
    """Add (F, h, w) predicted depth against the F frames' own depth (where they have it),
    resized to the prediction's (feature) resolution; returns the number of frames added."""
    size = (depth.shape[2], depth.shape[1])
    added = 0
    for pred, frame in zip(depth, frames):
        gt = frame.depth_m()
        if gt is not None:
            errors.add(pred, depth_on_color_grid(gt, frame.depth_K, frame.K, frame.image_size,
                                                 size))
            added += 1
    return added


@dataclass(frozen=True)
class DepthEvaluation:
    """The predicted depth alone against the scenes' depth frames (``evaluate_depth``).

    depth: pooled over every scored keyframe (``DepthErrors.summary``: AbsRel, RMSE, MAE,
    delta<1.25 and the median scale ratio depth-frame / predicted); per_scene: (scene id, its
    own summary) in order; frames: keyframes scored; without_depth: keyframes that had no
    depth frame; image_encoder_ms: the median milliseconds of the image stage per scene;
    multiview_depth_ms: those of the plane sweep (None: the monocular depth was scored)."""

    depth: dict[str, float | int | None]
    per_scene: tuple[tuple[str, dict[str, float | int | None]], ...]
    frames: int
    without_depth: int
    image_encoder_ms: float
    multiview_depth_ms: float | None = None


def evaluate_depth(detector: Detector, scenes: Sequence[Path], *, max_frames: int = 50,
                   progress: bool = True) -> DepthEvaluation:
    """Score the detector's predicted depth on the keyframes of scenes that have depth frames
    (sensor depth, no annotation needed: real scans), at the network's feature resolution; the
    keyframes are those of whole-image detection. A scene none of whose keyframes has depth
    is refused, by name."""
    pooled = DepthErrors()
    rows: list[tuple[str, dict[str, float | int | None]]] = []
    frames = without = 0
    ms: list[float] = []
    sweep_ms: list[float] = []
    for path in tqdm(scenes, desc="eval depth", unit="scene", disable=not progress):
        scene = read_scene(path)
        net = detector.prepare(scene, use_2d_boxes=False, max_frames=max_frames)
        encoded = detector.pipeline.encode([net.images])
        ms.append(encoded.timings["image_encoder"])
        t0 = time.perf_counter()
        depth = detector.pipeline.refine_depth(encoded.outputs["depth"], net.images, net.K_net,
                                               net.poses)
        sweep_ms.append((time.perf_counter() - t0) * 1e3)
        own = DepthErrors()
        added = add_frame_depth(own, depth, net.frames)
        if own.pixels == 0:
            raise ValueError(f"{path}: none of its {len(net.frames)} keyframes has a depth "
                             "frame with a measurement (depth/<id>.png) to score against")
        pooled.merge(own)
        frames += added
        without += len(net.frames) - added
        rows.append((scene.scene_id, own.summary()))
    return DepthEvaluation(depth=pooled.summary(), per_scene=tuple(rows), frames=frames,
                           without_depth=without,
                           image_encoder_ms=float(np.median(ms)) if ms else 0.0,
                           multiview_depth_ms=(float(np.median(sweep_ms))
                                               if detector.pipeline.multiview_depth is not None
                                               and sweep_ms else None))
