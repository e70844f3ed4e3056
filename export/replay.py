"""Glue-replay parity: the PyTorch stages run on the ONNX run's own glue decisions.

The free-running end-to-end check (``export.parity.end_to_end_parity``) runs the ONNX and the
PyTorch detector side by side, each with its own glue. The glue holds discontinuous steps: the
KNN dedup keeps or drops a point at distance r, farthest point sampling picks the farthest of
near-equal distances, NMS suppresses at an IoU threshold. A 1e-6 difference in a depth or a vote
can tip one of them and send the two runs down different, equally valid paths (a few scenes in
sixty do), which says nothing about whether the exported graphs compute what the model does.

This check removes that freedom. :class:`ReplayRunner` runs the ONNX stage and then the PyTorch
stage on the very same discrete glue outputs (scattered points, KNN graph, voxel index maps,
FPS centres and ball-query groups), feeding each PyTorch stage the continuous outputs of the
previous PyTorch stage, so the PyTorch chain differs from the ONNX one only by the graphs'
arithmetic. Its final proposals go through the same ``select_detections`` and the boxes of both
chains must match one to one (``export.parity.match_scene``'s rule, near-ties excused and
budgeted) on every scene. Per-stage errors over every scene are recorded as well.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import replace
from typing import Any

import numpy as np

from export.parity import EXCUSE_FRACTION, EXCUSE_MIN, MATCH_IOU, SCORE_TIE, match_scene
from runtime.boxes import move_boxes
from runtime.glue import RawDetections, select_detections
from runtime.pipeline import StageDispatch, StageRunner, join_chunks

# for each stage, the inputs that come from an earlier stage's outputs: (stage, output)
CHAINED: dict[str, dict[str, tuple[str, str]]] = {
    "point_features": {"features": ("image_encoder", "features"),
                       "surface_features": ("image_encoder", "surface_features")},
    "backbone": {"point_features": ("point_features", "point_features")},
    "proposal": {"vote_xyz": ("backbone", "vote_xyz"),
                 "vote_features": ("backbone", "vote_features")},
}


def _empty(num_classes: int) -> RawDetections:
    return RawDetections(boxes=np.zeros((0, 7), np.float32), labels=np.zeros(0, np.int64),
                         scores=np.zeros(0, np.float32),
                         class_probs=np.zeros((0, num_classes), np.float32),
                         proposal=np.zeros(0, np.int64))


class ReplayRunner(StageDispatch):
    """Returns ``primary``'s outputs (the pipeline goes on with them) after running
    ``reference`` on the same glue inputs with its own chained continuous inputs. Image
    encoder runs in a row are the chunks of one pipeline run's frames (``Pipeline.encode``).

    results: one RawDetections per pipeline run (scene) from the reference's proposals, in
    order; errors: per stage and output, the largest max_abs and max_rel (max|a - b| /
    max(max|b|, 1e-6)) over all runs.
    """

    def __init__(self, primary: StageRunner, reference: StageRunner, glue: Any,
                 num_classes: int) -> None:
        self.primary = primary
        self.reference = reference
        self.glue = glue
        self.num_classes = num_classes
        self.results: list[RawDetections] = []
        self.errors: dict[str, dict[str, dict[str, float]]] = {}
        self._ref: dict[str, Mapping[str, np.ndarray]] = {}

    def _run(self, stage: str, inputs: Mapping[str, np.ndarray]) -> dict[str, np.ndarray]:
        out = dict(getattr(self.primary, stage)(**inputs))
        chunk = self._continues_encoding(stage)
        if stage == "image_encoder" and not chunk:  # a new pipeline run begins
            self._ref = {}
            self.results.append(_empty(self.num_classes))
        feed = dict(inputs)
        for name, (src, key) in CHAINED.get(stage, {}).items():
            chained = np.asarray(self._ref[src][key])
            own = np.asarray(inputs[name])
            if chained.ndim == 2 and own.ndim == 2 and chained.shape[1] < own.shape[1]:
                # the backbone's input is the point features, then the glue's point geometry
                chained = np.concatenate([chained, own[:, chained.shape[1]:]], axis=1)
            feed[name] = chained
        ref = {k: np.asarray(v) for k, v in getattr(self.reference, stage)(**feed).items()}
        self._record(stage, out, ref)
        if chunk:  # the encoder runs on the frames in chunks (Pipeline.encode): join them
            ref = join_chunks([self._ref[stage], ref])
        self._ref[stage] = ref
        if stage == "proposal":
            self.results[-1] = select_detections(ref["center"], ref["size"], ref["yaw"],
                                                 ref["objectness"], ref["class_probs"],
                                                 self.glue)
        return out

    def _record(self, stage: str, out: Mapping[str, np.ndarray],
                ref: Mapping[str, np.ndarray]) -> None:
        rec = self.errors.setdefault(stage, {})
        for key, b in ref.items():
            a = np.asarray(out[key])
            if a.size == 0:
                continue
            diff = np.abs(a.astype(np.float64) - b.astype(np.float64))
            max_abs = float(diff.max())
            max_rel = max_abs / max(float(np.abs(b).max()), 1e-6)
            r = rec.setdefault(key, {"max_abs": 0.0, "max_rel": 0.0})
            r["max_abs"] = max(r["max_abs"], max_abs)
            r["max_rel"] = max(r["max_rel"], max_rel)


def replay_parity(scenes: list[str], primary: list[Any], replayed: list[RawDetections], *,
                  score_threshold: float, max_detections: int, nms_iou: float,
                  names: tuple[str, str] = ("onnx", "torch"),
                  errors: Mapping[str, Any] | None = None) -> dict[str, Any]:
    """Match ``primary`` (the ONNX run's per-scene detections) against ``replayed`` (the
    reference chain's, on the same glue) scene by scene; passed only when every detection is
    matched or excused within each scene's budget."""
    if not (len(scenes) == len(primary) == len(replayed)):
        raise ValueError(f"replay parity: {len(scenes)} scenes, {len(primary)} primary and "
                         f"{len(replayed)} replayed results")
    na, nb = names
    per_scene: dict[str, Any] = {}
    totals = {na: 0, nb: 0, "matched": 0, "excused": 0, "unexcused": 0}
    failures: list[str] = []
    for sid, a, b in zip(scenes, primary, replayed):
        motion = getattr(a, "frame_motion", None)
        if motion is not None and len(b.boxes):  # the replayed boxes are in the 3D stages' frame
            b = replace(b, boxes=move_boxes(b.boxes, np.linalg.inv(motion)))
        m = match_scene(a, b, score_threshold=score_threshold, max_detections=max_detections,
                        nms_iou=nms_iou)
        excused = m["excused_a"] + m["excused_b"]
        budget = max(EXCUSE_MIN, math.floor(EXCUSE_FRACTION * (m["a"] + m["b"])))
        rec = {na: m["a"], nb: m["b"], "matched": m["matched"], "excused": excused,
               "unexcused": len(m["unexcused"])}
        per_scene[sid] = rec
        for k in totals:
            totals[k] += rec[k]
        if m["unexcused"]:
            failures.append(f"scene {sid}: {len(m['unexcused'])} detection(s) unmatched on "
                            f"the same glue ({m['a']} {na} vs {m['b']} {nb}, "
                            f"{m['matched']} matched)")
        elif excused > budget:
            failures.append(f"scene {sid}: {excused} near-tie excuses, more than the budget "
                            f"of {budget}")
    total = totals[na] + totals[nb]
    return {
        "compared": f"{na} vs {nb} on {na}'s glue decisions",
        "rule": (f"per scene, detections of the same label with 3D IoU >= {MATCH_IOU} match one "
                 f"to one; only score near-ties (within {SCORE_TIE}) are excused, at most "
                 f"max({EXCUSE_MIN}, {EXCUSE_FRACTION} x detections) per scene; every scene "
                 "must pass"),
        "scenes": len(scenes),
        "per_scene": per_scene,
        "totals": totals,
        "matched_fraction": 1.0 if total == 0 else 2 * totals["matched"] / total,
        "stage_errors": dict(errors or {}),
        "passed": not failures,
        "failures": failures,
    }
