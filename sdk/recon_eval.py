"""Reconstruction quality as the paper measures it (Sec. 4.1, Table 4), torch-free.

For every detection whose 3D IoU with some ground-truth box of its scene exceeds 0.25 (the
paper keeps "those boxes that has IoU > 0.25 with any ground-truth box"; here the box with the
highest IoU is its match, and the match's class is the row it counts in), 2048 points are
sampled from the detection's reconstructed mesh (world frame, placed by the detected box) and
2048 from the ground-truth object mesh (``meshes/<id>.ply``), and the Chamfer distance and
F-score of the contract (``runtime.metrics``: squared distances, F-score threshold
d = 0.004 m^2) are averaged per class. A matched detection whose decoded shape has no surface
counts as F-score 0 and is left out of the Chamfer mean (column ``empty``).

A diagnostic beside it (``gt_box``): the same reconstructed shape moved from the detected box
into its matched ground-truth box (unit box frame of one, world frame of the other), which
leaves only the shape code's error.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import trimesh

from runtime.boxes import box_iou_3d
from runtime.meshing import sample_mesh_points, unit_to_world, world_to_unit
from runtime.metrics import chamfer_distance, f_score
from runtime.scene import Scene
from sdk.detector import DetectionResult

IOU_THRESHOLD = 0.25
POINTS = 2048
F_SCORE_THRESHOLD = 0.004
"""The paper's d, on the squared distance (m^2)."""

PAPER_TABLE4 = {"chair": {"cd": 0.0100, "f_score": 74.33}}
"""The paper's Table 4 (ScanNet v2 val, Scan2CAD chairs with Total3D's meshes)."""


@dataclass(frozen=True)
class ClassRecon:
    """One class: matched detections, those with an empty mesh, mean CD (m^2) and F-score
    (%) (None without any matched detection)."""

    matched: int = 0
    empty: int = 0
    cd: float | None = None
    f_score: float | None = None


@dataclass(frozen=True)
class ReconReport:
    """Per class (all of ``classes``, in order) and over all matched detections."""

    classes: tuple[str, ...]
    per_class: dict[str, ClassRecon]
    overall: ClassRecon
    settings: dict[str, Any] = field(default_factory=dict)
    gt_box: dict[str, ClassRecon] = field(default_factory=dict)
    """The diagnostic: per class and "all", the shapes placed by the matched GT boxes."""

    def to_dict(self) -> dict[str, Any]:
        def row(r: ClassRecon) -> dict[str, Any]:
            return {"matched": r.matched, "empty": r.empty, "cd": r.cd, "f_score": r.f_score}

        return {"settings": dict(self.settings),
                "classes": {c: row(self.per_class[c]) for c in self.classes},
                "all": row(self.overall),
                "shape_in_gt_box": {c: row(r) for c, r in self.gt_box.items()}}

    def to_markdown(self, paper: bool = True) -> str:
        """The Table-4-shaped table: category, CD, F-score (and the matched count), with the
        paper's figures beside ours where it has them."""
        head = "| category | CD | F-score | matched (empty) | CD, GT box | F-score, GT box |"
        sep = "| --- | --- | --- | --- | --- | --- |"
        if paper:
            head += " paper CD | paper F-score |"
            sep += " --- | --- |"
        rows = [head, sep]
        for name, r in (*((c, self.per_class[c]) for c in self.classes), ("all", self.overall)):
            cd = "-" if r.cd is None else f"{r.cd:.4f}"
            fs = "-" if r.f_score is None else f"{r.f_score:.2f}"
            g = self.gt_box.get(name, ClassRecon())
            gcd = "-" if g.cd is None else f"{g.cd:.4f}"
            gfs = "-" if g.f_score is None else f"{g.f_score:.2f}"
            line = f"| {name} | {cd} | {fs} | {r.matched} ({r.empty}) | {gcd} | {gfs} |"
            if paper:
                p = PAPER_TABLE4.get(name)
                line += (f" {p['cd']:.4f} | {p['f_score']:.2f} |" if p else " - | - |")
            rows.append(line)
        return "\n".join(rows)


def _summary(cds: list[float], fss: list[float], empty: int) -> ClassRecon:
    n = len(fss)
    return ClassRecon(matched=n, empty=empty,
                      cd=float(np.mean(cds)) if cds else None,
                      f_score=float(np.mean(fss)) if n else None)


def evaluate_reconstruction(results: Sequence[DetectionResult], scenes: Sequence[Scene],
                            classes: Sequence[str], *, iou_threshold: float = IOU_THRESHOLD,
                            points: int = POINTS, threshold: float = F_SCORE_THRESHOLD,
                            seed: int = 0) -> ReconReport:
    """Score the meshes of ``results`` (from ``detect(..., meshes=True)``) against the
    ground-truth meshes of ``scenes`` (same order; each needs annotation.json and meshes/).

    Raises ValueError when a result has no meshes, or a matched object has no mesh file.
    """
    if len(results) != len(scenes):
        raise ValueError(f"{len(results)} results for {len(scenes)} scenes")
    cds: dict[str, list[float]] = {c: [] for c in classes}
    fss: dict[str, list[float]] = {c: [] for c in classes}
    empty: dict[str, int] = {c: 0 for c in classes}
    gcds: dict[str, list[float]] = {c: [] for c in classes}
    gfss: dict[str, list[float]] = {c: [] for c in classes}
    gt_cache: dict[tuple[str, int], np.ndarray] = {}
    for res, scene in zip(results, scenes):
        if res.meshes is None:
            raise ValueError(f"scene {scene.scene_id}: the result has no meshes (detect with "
                             "meshes=True)")
        objects = scene.objects or ()
        if not objects or not res.detections:
            continue
        gt_boxes, gt_labels = scene.gt_boxes()
        iou = box_iou_3d(res.boxes, gt_boxes)  # (N, M)
        best = iou.argmax(axis=1)
        for i in range(len(res.detections)):
            j = int(best[i])
            if iou[i, j] <= iou_threshold:
                continue
            obj = objects[j]
            name = classes[int(gt_labels[j])]
            mesh = res.meshes.get(i)
            if mesh is None or len(mesh.faces) == 0:
                empty[name] += 1
                fss[name].append(0.0)
                gfss[name].append(0.0)
                continue
            key = (scene.scene_id, obj.id)
            if key not in gt_cache:
                path = scene.mesh_paths.get(obj.id)
                if path is None:
                    raise ValueError(f"scene {scene.scene_id}: object {obj.id} has no mesh "
                                     f"(meshes/{obj.id}.ply)")
                gt_mesh: Any = trimesh.load(path, process=False, force="mesh")
                gt_cache[key] = sample_mesh_points(gt_mesh, points, seed=seed)
            pred = sample_mesh_points(mesh, points, seed=seed)
            cds[name].append(chamfer_distance(pred, gt_cache[key]))
            fss[name].append(f_score(pred, gt_cache[key], threshold))
            moved = unit_to_world(world_to_unit(pred, res.detections[i].box), gt_boxes[j])
            gcds[name].append(chamfer_distance(moved, gt_cache[key]))
            gfss[name].append(f_score(moved, gt_cache[key], threshold))
    per_class = {c: _summary(cds[c], fss[c], empty[c]) for c in classes}
    overall = _summary([v for c in classes for v in cds[c]],
                       [v for c in classes for v in fss[c]], sum(empty.values()))
    gt_box = {c: _summary(gcds[c], gfss[c], empty[c]) for c in classes}
    gt_box["all"] = _summary([v for c in classes for v in gcds[c]],
                             [v for c in classes for v in gfss[c]], sum(empty.values()))
    settings = {"iou_threshold": iou_threshold, "points": points,
                "f_score_threshold": threshold, "seed": seed,
                "frame": "world, metres; predicted mesh placed by the detected box"}
    return ReconReport(classes=tuple(classes), per_class=per_class, overall=overall,
                       settings=settings, gt_box=gt_box)
