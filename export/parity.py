"""End-to-end parity of two detectors on the same scenes, and what a bundle scores: the rules
``scatterdet export`` holds an exported bundle to (``export.checkpoint_export``) and the glue
replay reuses (``export.replay``).

End-to-end parity (manifest ``parity.end_to_end``): the ONNX ``sdk.Detector`` on the freshly
written bundle and the eager-PyTorch Detector (``TorchStageRunner`` over the same model) run
``sdk.evaluate.evaluate`` on the same first N scenes of the split, with the same keyframes and
the same scattering seed (``Detector.detect``'s default, 0). Per scene, detections are matched
one to one (same label, 3D IoU >= :data:`MATCH_IOU`, greedily by IoU). An unmatched detection is
*excused* only by a near-tie (scores within :data:`SCORE_TIE` = 1e-4, which the stages' 1e-4
parity allows to fall either way):

* threshold tie: its score is within SCORE_TIE of the score threshold, so its counterpart may
  sit just under the threshold on the other side;
* rank tie: a side kept ``max_detections`` boxes and this score is within SCORE_TIE of that
  side's lowest kept score (the cut may fall either side of it);
* NMS tie: an unmatched detection of the other side with the same label overlaps it
  (3D IoU >= nms_iou - 0.01) with a score within SCORE_TIE (the two swapped NMS survivors);
* label tie: an unmatched detection of the other side has the same box (IoU >= MATCH_IOU)
  and a score within SCORE_TIE (two class probabilities tied for the argmax).

Because the glue is discontinuous (KNN dedup at distance r, farthest point sampling, NMS), a
1e-6 difference can send the two free-running detectors down different paths on a few scenes;
``--min-matched-fraction`` below 1 reports those scenes instead of failing on them. The export
also runs the **glue replay** (``export.replay``, manifest ``parity.glue_replay``): the PyTorch
stages on the ONNX run's own glue decisions, every scene, whose boxes must match the ONNX
boxes by the rule above on every scene, whatever ``--min-matched-fraction`` says.

Genuine ties are rare, and a box that moved while its score stayed put looks like an NMS
tie, so the excuses are budgeted: at most ``max(EXCUSE_MIN, EXCUSE_FRACTION x detections)``
(2, or 5% of both sides' detections) per scene. The export fails when any detection is
unmatched and not excused, when a scene needs more excuses than its budget, or when mAP@0.25
or mAP@0.5 of the two differ by more than :data:`MAP_TOLERANCE` (0.005).

:func:`metrics_section` is the manifest's ``metrics`` record of an evaluation (mAP and recall
at 0.25 / 0.5, the full per-class report, the settings and median stage milliseconds).

Imports nothing heavy at import time (numpy and the runtime are imported where used).
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

MATCH_IOU = 0.9
"""3D IoU at which an ONNX detection and a PyTorch detection of the same label are the same."""

SCORE_TIE = 1e-4
"""Scores this close may legitimately fall on either side of a threshold, cut or NMS order."""

EXCUSE_MIN = 2
EXCUSE_FRACTION = 0.05
"""Per scene, at most max(EXCUSE_MIN, EXCUSE_FRACTION x (detections of both sides)) unmatched
detections may be excused by a near-tie."""

MAP_TOLERANCE = 0.005

IOU_THRESHOLDS = (0.25, 0.5)

# mAP keys of the manifest's metrics / parity sections, by IoU threshold
MAP_KEYS = {0.25: "mAP@0.25", 0.5: "mAP@0.5"}


class ExportParityError(RuntimeError):
    """An exported bundle does not reproduce its reference end to end (see the module doc);
    ``report`` is the parity record and ``path`` where the failed bundle was left."""

    def __init__(self, message: str, report: dict[str, Any] | None = None,
                 path: Path | None = None) -> None:
        super().__init__(message)
        self.report = report or {}
        self.path = path



def match_scene(a: Any, b: Any, *, score_threshold: float, max_detections: int, nms_iou: float,
                iou: float = MATCH_IOU, tie: float = SCORE_TIE) -> dict[str, Any]:
    """Match two detection sets of one scene (anything with ``boxes`` (N, 7), ``labels`` (N,),
    ``scores`` (N,), e.g. ``sdk.DetectionResult``); see the module doc for the rule.

    Returns counts ("a", "b", "matched", "unmatched_a", "unmatched_b", "excused_a",
    "excused_b") and "unexcused": one record (side, label, score, box) per unmatched
    detection that no near-tie explains.
    """
    import numpy as np

    from runtime.boxes import box_iou_3d

    sides = []
    for d in (a, b):
        sides.append((np.asarray(d.boxes, np.float64).reshape(-1, 7),
                      np.asarray(d.labels, np.int64).reshape(-1),
                      np.asarray(d.scores, np.float64).reshape(-1)))
    (ba, la, sa), (bb, lb, sb) = sides
    ious = box_iou_3d(ba, bb) if len(ba) and len(bb) else np.zeros((len(ba), len(bb)))
    same = la[:, None] == lb[None, :]
    pairs = np.argwhere(same & (ious >= iou))
    pairs = pairs[np.argsort(-ious[pairs[:, 0], pairs[:, 1]], kind="stable")]
    ma = np.zeros(len(ba), bool)
    mb = np.zeros(len(bb), bool)
    for i, j in pairs:
        if not ma[i] and not mb[j]:
            ma[i] = mb[j] = True
    ua, ub = np.flatnonzero(~ma), np.flatnonzero(~mb)
    full = [len(s) >= max_detections and len(s) > 0 for s in (sa, sb)]
    floor = [float(s.min()) if len(s) else np.inf for s in (sa, sb)]

    def excused(score: float, overlaps: np.ndarray, boxes_same: np.ndarray,
                other_scores: np.ndarray) -> bool:
        if abs(score - score_threshold) <= tie:
            return True
        if any(f and abs(score - m) <= tie for f, m in zip(full, floor)):
            return True
        close = np.abs(other_scores - score) <= tie
        return bool(np.any(close & (overlaps | boxes_same)))

    unexcused = []
    counts = {"excused_a": 0, "excused_b": 0}
    for side, idx, other in (("a", ua, ub), ("b", ub, ua)):
        for k in idx:
            if side == "a":
                row, lab_same = ious[k, other], same[k, other]
                score, lab, box = sa[k], la[k], ba[k]
                other_scores = sb[other]
            else:
                row, lab_same = ious[other, k], same[other, k]
                score, lab, box = sb[k], lb[k], bb[k]
                other_scores = sa[other]
            nms_swap = lab_same & (row >= nms_iou - 0.01)
            label_tie = ~lab_same & (row >= iou)
            if excused(float(score), nms_swap, label_tie, other_scores):
                counts[f"excused_{side}"] += 1
            else:
                unexcused.append({"side": side, "label": int(lab), "score": float(score),
                                  "box": [round(float(v), 4) for v in box]})
    return {"a": len(ba), "b": len(bb), "matched": int(ma.sum()), "unmatched_a": len(ua),
            "unmatched_b": len(ub), **counts, "unexcused": unexcused}


def mean_ap(report: Any, t: float) -> float | None:
    v = report.at(t).mean_ap
    return None if v is None else float(v)


def end_to_end_parity(ev_a: Any, ev_b: Any, *, score_threshold: float, max_detections: int,
                      nms_iou: float, names: tuple[str, str] = ("a", "b"),
                      map_tolerance: float = MAP_TOLERANCE, iou: float = MATCH_IOU,
                      tie: float = SCORE_TIE, require_matches: bool = True,
                      min_matched_fraction: float = 1.0) -> dict[str, Any]:
    """Compare two ``sdk.evaluate.Evaluation`` of the same scenes: per-scene matching
    (:func:`match_scene`) and mAP@0.25 / mAP@0.5 of each.

    passed: no unexcused unmatched detection (when ``require_matches``) and every mAP
    difference within ``map_tolerance``; failures: why not, in words.
    min_matched_fraction < 1 turns the per-scene box rule into a report ("diverged" scenes)
    and gates on the share of all detections matched instead: farthest point sampling and
    NMS are discontinuous, so a 1e-6 difference in a vote can pick another proposal set.
    """
    import math

    na, nb = names
    if tuple(ev_a.scenes) != tuple(ev_b.scenes):
        raise ValueError(f"the evaluations cover different scenes: {ev_a.scenes} vs "
                         f"{ev_b.scenes}")
    per_scene = {}
    totals = {na: 0, nb: 0, "matched": 0, f"unmatched_{na}": 0, f"unmatched_{nb}": 0,
              f"excused_{na}": 0, f"excused_{nb}": 0, "unexcused": 0}
    failures: list[str] = []
    diverged: list[str] = []
    for sid, ra, rb in zip(ev_a.scenes, ev_a.results, ev_b.results):
        m = match_scene(ra, rb, score_threshold=score_threshold, max_detections=max_detections,
                        nms_iou=nms_iou, iou=iou, tie=tie)
        rec = {na: m["a"], nb: m["b"], "matched": m["matched"],
               f"unmatched_{na}": m["unmatched_a"], f"unmatched_{nb}": m["unmatched_b"],
               f"excused_{na}": m["excused_a"], f"excused_{nb}": m["excused_b"],
               "unexcused": [{**u, "side": na if u["side"] == "a" else nb}
                             for u in m["unexcused"]],
               "points": [int(len(ra.points)), int(len(rb.points))]}
        per_scene[sid] = rec
        for k in totals:
            totals[k] += len(rec[k]) if k == "unexcused" else rec[k]
        n_excused = m["excused_a"] + m["excused_b"]
        rec["excuse_budget"] = budget = max(EXCUSE_MIN,
                                            math.floor(EXCUSE_FRACTION * (m["a"] + m["b"])))
        pts = "" if rec["points"][0] == rec["points"][1] else (
            f", scattered points differ: {rec['points'][0]} vs {rec['points'][1]}")
        sink = failures if min_matched_fraction >= 1.0 else diverged
        if require_matches and rec["unexcused"]:
            sink.append(f"scene {sid}: {len(rec['unexcused'])} detection(s) unmatched "
                        f"beyond score ties ({rec[na]} {na} vs {rec[nb]} {nb}, "
                        f"{rec['matched']} matched{pts})")
        elif require_matches and n_excused > budget:
            sink.append(f"scene {sid}: {n_excused} unmatched detections excused as score "
                        f"ties, more than the budget of {budget} ({rec[na]} {na} vs "
                        f"{rec[nb]} {nb}, {rec['matched']} matched{pts})")
    maps: dict[str, Any] = {}
    for t, key in MAP_KEYS.items():
        va, vb = mean_ap(ev_a.report, t), mean_ap(ev_b.report, t)
        delta = None if va is None or vb is None else va - vb
        maps[key] = {na: va, nb: vb, "delta": delta}
        if (va is None) != (vb is None):
            failures.append(f"{key}: {na} {va} vs {nb} {vb}")
        elif delta is not None and abs(delta) > map_tolerance:
            failures.append(f"{key} differs by {delta:+.4f} ({na} {va:.4f}, {nb} {vb:.4f}; "
                            f"tolerance {map_tolerance})")
    total = totals[na] + totals[nb]
    matched_fraction = 1.0 if total == 0 else 2 * totals["matched"] / total
    if require_matches and min_matched_fraction < 1.0 and matched_fraction < min_matched_fraction:
        failures.append(f"{matched_fraction:.4f} of all detections matched, fewer than "
                        f"{min_matched_fraction}")
    return {
        "compared": f"{na} vs {nb}",
        "rule": (f"per scene, detections of the same label with 3D IoU >= {iou} are matched "
                 f"one to one; an unmatched detection is excused only by a score tie "
                 f"(within {tie}) at the score threshold ({score_threshold}), at the "
                 f"max_detections cut ({max_detections}), with an overlapping NMS survivor "
                 f"of the other side (IoU >= {nms_iou - 0.01:g}) or with a same-box detection "
                 f"of another label, at most max({EXCUSE_MIN}, {EXCUSE_FRACTION} x "
                 f"detections) per scene; mAPs must agree within {map_tolerance}"),
        "match_iou": iou,
        "score_tie": tie,
        "map_tolerance": map_tolerance,
        "require_matches": require_matches,
        "scenes": list(ev_a.scenes),
        "per_scene": per_scene,
        "totals": totals,
        "matched_fraction": matched_fraction,
        "min_matched_fraction": min_matched_fraction,
        "map": maps,
        "passed": not failures,
        "failures": failures,
        "diverged_scenes": diverged,
    }


def brief(parity: dict[str, Any]) -> dict[str, Any]:
    return {"passed": parity["passed"], "totals": parity["totals"],
            "matched_fraction": parity["matched_fraction"], "map": parity["map"]}



def metrics_section(ev: Any, settings: dict[str, Any], run_metrics: Any,
                     source: str) -> dict[str, Any]:
    report = ev.report
    rec: dict[str, Any] = {"source": source}
    for t, key in MAP_KEYS.items():
        rec[key] = mean_ap(report, t)
        r = report.at(t).mean_recall
        rec[key.replace("mAP", "recall")] = None if r is None else float(r)
    rec["evaluation"] = settings
    rec["report"] = report.to_dict()
    rec["median_stage_ms"] = {k: round(float(v), 3) for k, v in ev.stage_ms.items()}
    rec["training_run"] = run_metrics
    return rec

