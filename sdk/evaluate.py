"""Evaluation of a Detector on scene directories: the paper's Table 2 (per-class AP and recall
at 3D IoU 0.25 and 0.5, VOC 11-point) with the torch-free metrics of ``runtime.metrics``."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from tqdm import tqdm

from runtime.metrics import (
    DetectionReport,
    SceneDetections,
    SceneGroundTruth,
    evaluate_detections,
)
from runtime.scene import read_scene
from sdk.detector import DetectionResult, Detector


@dataclass(frozen=True)
class Evaluation:
    """report: the metrics; results: one DetectionResult per scene, in order; scenes: ids;
    stage_ms: the median milliseconds of each pipeline step over the scenes."""

    report: DetectionReport
    results: tuple[DetectionResult, ...]
    scenes: tuple[str, ...]
    stage_ms: dict[str, float]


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
) -> Evaluation:
    """Run ``detector`` on every scene (which must have annotation.json) and score it;
    ``meshes`` also decodes every detection's mesh (for ``sdk.recon_eval``)."""
    preds, gts, results, ids = [], [], [], []
    for path in tqdm(scenes, desc="eval", unit="scene", disable=not progress):
        scene = read_scene(path)
        if scene.objects is None:
            raise ValueError(f"{path}: no annotation.json, nothing to evaluate against")
        res = detector.detect(scene, use_2d_boxes=use_2d_boxes, max_frames=max_frames,
                              oracle_depth=oracle_depth, **({"meshes": True} if meshes else {}))
        boxes, labels = scene.gt_boxes()
        preds.append(SceneDetections(res.boxes, res.labels, res.scores))
        gts.append(SceneGroundTruth(boxes, labels))
        results.append(res)
        ids.append(scene.scene_id)
    report = evaluate_detections(preds, gts, detector.classes)
    keys = list(results[0].timings) if results else []
    stage_ms = {k: float(np.median([r.timings.get(k, 0.0) for r in results])) for k in keys}
    return Evaluation(report=report, results=tuple(results), scenes=tuple(ids),
                      stage_ms=stage_ms)
