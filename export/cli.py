"""`scatterdet export CKPT --out BUNDLE`: a training checkpoint to a verified ONNX bundle.

The command loads the checkpoint (its run's ``config.json`` beside it), exports the four
stages with :func:`export.bundle.export_bundle` (per-stage parity against PyTorch on dummy
inputs and on the first val scene's real stage inputs), then holds the whole detector equal
end to end and records what the bundle scores::

    scatterdet export runs/ps_main/model.safetensors --out models/scatterdet-synth \\
        [--data data/synth --split val --parity-scenes 10 --frames 50] [--quantize]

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
or mAP@0.5 of the two differ by more than :data:`MAP_TOLERANCE` (0.005). It is written into
``<out>.partial/`` and renamed to ``<out>`` only once everything passed; a failed export
is left, for inspection, as ``<out>.failed/`` whose manifest is renamed
``manifest.failed.json`` (with ``"status": "failed"`` and the parity report), so that
``load_bundle`` refuses it and a previous bundle at ``<out>`` is untouched.

The manifest's ``metrics`` are the ONNX run's val scores (mAP and recall at 0.25 / 0.5, the
full per-class report), the exact evaluation settings (dataset, split, scene ids, keyframes,
seed) and the median milliseconds of every pipeline step; ``metrics.training_run`` holds the
run's own ``metrics.json`` when it has one.

``--quantize`` also writes ``<out>-int8/``: dynamic INT8 weights (onnxruntime
``quantize_dynamic``, QInt8) for the stages it makes faster. Every stage is quantised as a
candidate (MatMul weights, with Gemm rewritten as MatMul + Add, which dynamic quantisation does
not cover; Conv weights as ConvInteger), fp32 and int8 are timed side by side in this process
on the first scene's real stage inputs (interleaved runs, median), and a stage is kept in int8
when it is at least :data:`MIN_SPEEDUP` times faster (or when named by ``--quantize-stages``).
The int8 bundle is the same manifest format (stage files and sha256 recomputed) with a
``quantization`` section: stages, per-stage speed and error against fp32, and the end-to-end
parity against the fp32 bundle (matched boxes, mAP deltas). It fails like the fp32 export
when its mAP falls more than ``--int8-map-tolerance`` below fp32's. Measured on 2 cores with
a training job alongside (random weights of the default 160x120 config, one synth val scene,
50 keyframes): ConvInteger makes the image encoder about 5x slower, point_features (gathers
and GridSample) gains nothing, the backbone 0.96-1.14x, the proposal head 1.0-1.56x (1.3x at
one thread); per-channel scales changed neither speed nor error consistently (off by default).

``--no-scene-stage-parity`` skips export_bundle's per-stage check on the first scene's real
inputs: its max-error rule fails on a single depth pixel whose ordinal logit sits at 0 and
flips a bin (0.12 m, max_rel 0.034; seen on 1 of 60,000 pixels of a real scene); the
end-to-end check still runs.

This module imports only argparse / json / pathlib at import time (``scatterdet --help`` stays
torch-free); everything else is imported where it is used.
"""

from __future__ import annotations

import argparse
import json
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
"""Largest |mAP_onnx - mAP_torch| (at 0.25 and at 0.5) an export accepts."""

INT8_MAP_TOLERANCE = 0.01
"""Default largest mAP drop of the int8 bundle below the fp32 bundle (at 0.25 and 0.5)."""

MIN_SPEEDUP = 1.1
"""fp32 / int8 median time a stage must reach to be kept in int8 (automatic selection)."""

QUANT_OP_TYPES = ("MatMul", "Conv")
"""Operators whose constant weights dynamic quantisation turns into int8 (Gemm is rewritten
as MatMul + Add first)."""

IOU_THRESHOLDS = (0.25, 0.5)

# mAP keys of the manifest's metrics / parity sections, by IoU threshold
_MAP_KEYS = {0.25: "mAP@0.25", 0.5: "mAP@0.5"}


class ExportParityError(RuntimeError):
    """An exported bundle does not reproduce its reference end to end (see the module doc);
    ``report`` is the parity record and ``path`` where the failed bundle was left."""

    def __init__(self, message: str, report: dict[str, Any] | None = None,
                 path: Path | None = None) -> None:
        super().__init__(message)
        self.report = report or {}
        self.path = path


# --------------------------------------------------------------------------------------------
# Command line


def add_parser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("export", help="export a checkpoint to a verified ONNX bundle")
    p.add_argument("checkpoint", help="a run's .safetensors (its config.json beside it), or "
                   "the run directory (model.safetensors)")
    p.add_argument("--out", required=True, help="bundle directory to write")
    p.add_argument("--data", default="data/synth", help="dataset root (with val/) or split dir")
    p.add_argument("--split", default="val")
    p.add_argument("--parity-scenes", type=int, default=10,
                   help="scenes of the split for end-to-end parity and metrics (default 10)")
    p.add_argument("--frames", type=int, default=50,
                   help="keyframes per scene: evaluation and the bundle's default (50)")
    p.add_argument("--quantize", action="store_true",
                   help="also write <out>-int8/ with dynamic INT8 weights where they help")
    p.add_argument("--quantize-stages",
                   help="comma-separated stages to quantise (default: those measured faster)")
    p.add_argument("--per-channel", action="store_true",
                   help="per-channel int8 weight scales (measured: no faster, no more "
                   "accurate on this model; off by default)")
    p.add_argument("--int8-map-tolerance", type=float, default=INT8_MAP_TOLERANCE,
                   help=f"largest mAP drop of int8 below fp32 (default {INT8_MAP_TOLERANCE})")
    p.add_argument("--no-scene-stage-parity", action="store_true",
                   help="skip the per-stage check on the first scene's real stage inputs (its "
                   "max-error rule trips on a single depth-bin flip); end-to-end still runs")
    p.add_argument("--min-matched-fraction", type=float, default=1.0,
                   help="end-to-end box rule: 1.0 (default) fails on any unmatched detection "
                        "in any scene; below 1 the per-scene divergences are reported and the "
                        "share of all detections matched must reach this value (mAPs are "
                        "gated either way)")
    p.add_argument("--model-version", help="version recorded in the bundle (default: the "
                   "code's version)")
    p.add_argument("--threads", type=int, help="intra-op threads (onnxruntime and torch)")
    p.add_argument("--timing-repeats", type=int, default=7,
                   help="timed runs per stage and precision for --quantize (default 7)")
    p.set_defaults(run=run)


def run(args: argparse.Namespace) -> int:
    import sys

    stages = None
    if args.quantize_stages:
        stages = [s.strip() for s in args.quantize_stages.split(",") if s.strip()]
    try:
        summary = export_checkpoint(
            args.checkpoint, args.out, data=args.data, split=args.split,
            parity_scenes=args.parity_scenes, frames=args.frames, quantize=args.quantize,
            quantize_stages=stages, per_channel=args.per_channel,
            int8_map_tolerance=args.int8_map_tolerance,
            model_version=args.model_version, threads=args.threads,
            timing_repeats=args.timing_repeats,
            scene_stage_parity=not args.no_scene_stage_parity,
            min_matched_fraction=args.min_matched_fraction)
    except ExportParityError as e:
        print(f"scatterdet export: FAILED: {e}", file=sys.stderr)
        return 1
    except RuntimeError as e:  # a stage that does not export or is off PyTorch per stage
        from export.onnx_export import ExportError, ParityError

        if not isinstance(e, (ExportError, ParityError)):
            raise
        print(f"scatterdet export: FAILED: {e}\n(the stages were left in "
              f"{Path(args.out).name}.failed/, without a manifest)", file=sys.stderr)
        return 1
    print(json.dumps(summary, indent=1))
    return 0


# --------------------------------------------------------------------------------------------
# The export


def export_checkpoint(
    checkpoint: str | Path,
    out: str | Path,
    *,
    data: str | Path = "data/synth",
    split: str = "val",
    parity_scenes: int = 10,
    frames: int = 50,
    quantize: bool = False,
    quantize_stages: list[str] | None = None,
    per_channel: bool = False,
    int8_map_tolerance: float = INT8_MAP_TOLERANCE,
    model_version: str | None = None,
    threads: int | None = None,
    timing_repeats: int = 7,
    scene_stage_parity: bool = True,
    min_matched_fraction: float = 1.0,
    progress: bool = True,
) -> dict[str, Any]:
    """Export ``checkpoint`` to the bundle ``out`` (and ``<out>-int8`` with ``quantize``),
    verified end to end on the first ``parity_scenes`` scenes of ``data``/``split``.

    Returns a summary (paths, parity, metrics, int8 speed). Raises ValueError for bad
    arguments, ``export.onnx_export.ParityError`` / ``ExportError`` when a stage does not
    export, and :class:`ExportParityError` when a bundle fails its end-to-end check (the
    bundle is then left as ``<out>.failed`` without a valid manifest).
    """
    from export.checkpoint import load_model, run_config
    from sdk.evaluate import scene_dirs

    ckpt = Path(checkpoint)
    if ckpt.is_dir():
        ckpt = ckpt / "model.safetensors"
    if not ckpt.is_file():
        raise ValueError(f"{checkpoint}: no such checkpoint")
    if parity_scenes < 1:
        raise ValueError(f"--parity-scenes must be >= 1, got {parity_scenes}")
    if frames < 1:
        raise ValueError(f"--frames must be >= 1, got {frames}")
    if timing_repeats < 1:
        raise ValueError(f"--timing-repeats must be >= 1, got {timing_repeats}")
    out = Path(out)
    int8_out = out.with_name(out.name + "-int8")
    for target in (out, int8_out) if quantize else (out,):
        _check_target(target)
    if quantize_stages is not None:
        _check_stages(quantize_stages)

    train_cfg = run_config(ckpt)
    model = load_model(ckpt)
    data = Path(data)
    scenes = scene_dirs(data, split, parity_scenes)
    data_info = _data_info(data, split, scenes, train_cfg.data)
    metrics_path = ckpt.parent / "metrics.json"
    run_metrics = json.loads(metrics_path.read_text()) if metrics_path.is_file() else None
    settings = _eval_settings(data, split, scenes, frames)

    from export.bundle import export_bundle
    from runtime.bundle import load_bundle
    from sdk.detector import Detector
    from sdk.evaluate import evaluate

    staging = _fresh(out.with_name(out.name + ".partial"))
    with _SetAside(staging, out):
        scene = parity_inputs(model, scenes[0], frames) if scene_stage_parity else None
        manifest = export_bundle(
            model, staging, train_config=train_cfg.to_dict(), data_info=data_info,
            metrics=run_metrics, parity_scene=scene, model_version=model_version,
            keyframes=frames)
        manifest["parity"]["scene_stage_check"] = (
            f"first scene {scenes[0].name}" if scene_stage_parity else "skipped (asked)")

        ev_onnx = evaluate(Detector(load_bundle(staging), threads=threads), scenes,
                           max_frames=frames, progress=progress)
        ev_torch = evaluate(torch_detector(model, threads), scenes, max_frames=frames,
                            progress=progress)
        glue = model.glue
        e2e = end_to_end_parity(ev_onnx, ev_torch, score_threshold=glue.score_threshold,
                                max_detections=glue.max_detections, nms_iou=glue.nms_iou,
                                names=("onnx", "torch"),
                                min_matched_fraction=min_matched_fraction)
        e2e["torch_median_stage_ms"] = dict(ev_torch.stage_ms)
        manifest["parity"]["end_to_end"] = e2e
        replay = glue_replay_parity(model, staging, scenes, frames, threads, progress)
        manifest["parity"]["glue_replay"] = replay
        manifest["metrics"] = _metrics_section(ev_onnx, settings, run_metrics, "onnx fp32 bundle")
        if ev_onnx.best_f1 is not None:  # what Detector.detect shows by default
            manifest["decode"]["default_score_threshold"] = round(ev_onnx.best_f1["threshold"], 4)
            manifest["decode"]["default_score_threshold_choice"] = {
                "rule": "best F1 at 3D IoU 0.25 over all classes", "split": split,
                "scenes": len(scenes), **ev_onnx.best_f1}
        failures = e2e["failures"] + replay["failures"]
        if failures:
            failed = _fail(staging, out, manifest)
            raise ExportParityError(
                f"{out}: the ONNX bundle does not reproduce PyTorch end to end "
                f"({'; '.join(failures)}); left as {failed}", e2e, failed)
        _write_manifest(staging, manifest)
        load_bundle(staging)  # what was written must load
        _promote(staging, out)

    summary: dict[str, Any] = {
        "bundle": str(out),
        "end_to_end": _brief(e2e),
        "glue_replay": {k: replay[k] for k in ("passed", "totals", "matched_fraction")},
        "metrics": {k: manifest["metrics"][k] for k in _MAP_KEYS.values()},
        "median_stage_ms": manifest["metrics"]["median_stage_ms"],
    }
    if quantize:
        q = quantize_bundle(out, int8_out, scenes, settings, stages=quantize_stages,
                            per_channel=per_channel, map_tolerance=int8_map_tolerance,
                            threads=threads, repeats=timing_repeats, reference=ev_onnx,
                            progress=progress)
        summary["int8"] = q
    return summary


def glue_replay_parity(model: Any, bundle_dir: Path, scenes: list[Path], frames: int,
                       threads: int | None, progress: bool) -> dict[str, Any]:
    """The bundle's stages and the eager model on the ONNX run's own glue decisions, every
    scene (``export.replay``). The ONNX stages run again here rather than inside the
    evaluation whose timings go into the manifest, which the PyTorch calls would inflate."""
    from export.replay import ReplayRunner, replay_parity
    from export.torch_runner import TorchStageRunner
    from runtime.bundle import load_bundle
    from runtime.pipeline import OnnxStageRunner
    from sdk.detector import Detector
    from sdk.evaluate import evaluate

    glue = model.glue
    runner = ReplayRunner(OnnxStageRunner(load_bundle(bundle_dir), threads=threads),
                          TorchStageRunner(model, threads), glue, len(model.cfg.classes))
    detector = Detector.from_runner(runner, glue, model.cfg.classes,
                                    {"name": "scatterdet", "version": "replay"})
    ev = evaluate(detector, scenes, max_frames=frames, progress=progress)
    return replay_parity(list(ev.scenes), list(ev.results), runner.results,
                         score_threshold=glue.score_threshold,
                         max_detections=glue.max_detections, nms_iou=glue.nms_iou,
                         errors=runner.errors)


def torch_detector(model: Any, threads: int | None = None) -> Any:
    """An ``sdk.Detector`` running ``model`` in eager PyTorch (the parity reference)."""
    from export.torch_runner import TorchStageRunner
    from sdk.detector import Detector

    return Detector.from_runner(TorchStageRunner(model, threads), model.glue, model.cfg.classes,
                                {"name": "scatterdet", "version": "torch"})


class _Captured(Exception):
    def __init__(self, bound: Any) -> None:
        super().__init__("captured")
        self.bound = bound


class _CapturePipeline:
    """Stands in for a Detector's pipeline: keeps the arguments ``Detector.detect`` passes
    to ``Pipeline.run`` and stops there (nothing is computed)."""

    def __init__(self, inner: Any) -> None:
        self.glue = inner.glue
        self.num_classes = inner.num_classes
        self.runner = inner.runner

    def run(self, *args: Any, **kwargs: Any) -> Any:
        import inspect

        from runtime.pipeline import Pipeline

        bound = inspect.signature(Pipeline.run).bind(self, *args, **kwargs)
        bound.apply_defaults()
        raise _Captured(bound.arguments)


def parity_inputs(model: Any, scene_dir: Path, frames: int) -> Any:
    """The network inputs ``sdk.Detector.detect`` builds for a scene directory (keyframes,
    resizing, 2D boxes scaled to network pixels), as the Sample-like object
    ``export.bundle.scene_stage_inputs`` takes: images (F, 3, H, W) float32, K (F, 3, 3),
    poses (F, 4, 4), boxes / labels per frame (or None)."""
    from types import SimpleNamespace

    det = torch_detector(model)
    det.pipeline = _CapturePipeline(det.pipeline)
    try:
        det.detect(scene_dir, max_frames=frames)
    except _Captured as c:
        a = c.bound
        return SimpleNamespace(images=a["images"], K=a["K_net"], poses=a["poses"],
                               boxes=a["boxes"], labels=a["labels"])
    raise RuntimeError("Detector.detect did not call Pipeline.run")


# --------------------------------------------------------------------------------------------
# End-to-end parity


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


def _mean_ap(report: Any, t: float) -> float | None:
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
    for t, key in _MAP_KEYS.items():
        va, vb = _mean_ap(ev_a.report, t), _mean_ap(ev_b.report, t)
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


def _brief(parity: dict[str, Any]) -> dict[str, Any]:
    return {"passed": parity["passed"], "totals": parity["totals"],
            "matched_fraction": parity["matched_fraction"], "map": parity["map"]}


def _eval_settings(data: Path, split: str, scenes: list[Path], frames: int) -> dict[str, Any]:
    return {"evaluator": "sdk.evaluate.evaluate", "data": str(data), "split": split,
            "scenes": [p.name for p in scenes], "frames": frames, "seed": 0,
            "use_2d_boxes": True, "oracle_depth": False, "iou_thresholds": list(IOU_THRESHOLDS),
            "seed_note": "Detector.detect's scattering seed (evaluate passes none)"}


def _metrics_section(ev: Any, settings: dict[str, Any], run_metrics: Any,
                     source: str) -> dict[str, Any]:
    report = ev.report
    rec: dict[str, Any] = {"source": source}
    for t, key in _MAP_KEYS.items():
        rec[key] = _mean_ap(report, t)
        r = report.at(t).mean_recall
        rec[key.replace("mAP", "recall")] = None if r is None else float(r)
    rec["evaluation"] = settings
    rec["report"] = report.to_dict()
    rec["median_stage_ms"] = {k: round(float(v), 3) for k, v in ev.stage_ms.items()}
    rec["training_run"] = run_metrics
    return rec


def _data_info(data: Path, split: str, scenes: list[Path], train_data: str) -> dict[str, Any]:
    """Where the weights and the checks come from: the dataset, its split, the scene ids
    used, and the synthetic generator's seed (``<data>/splits.json``) when there is one."""
    info: dict[str, Any] = {"dataset": str(data), "split": split,
                            "scenes": [p.name for p in scenes], "train_data": train_data}
    splits = data / "splits.json"
    if splits.is_file():
        s = json.loads(splits.read_text())
        info["splits_file"] = str(splits)
        info["generator"] = s.get("generator")
        info["generator_seed"] = s.get("seed")
        info["generator_frames"] = s.get("frames")
        info["generator_size"] = s.get("size")
        info["split_sizes"] = {k: len(v) for k, v in s.items() if isinstance(v, list)
                               and k not in ("size",)}
    return info


# --------------------------------------------------------------------------------------------
# Bundle directories: staged, promoted on success, set aside on failure


def _check_target(out: Path) -> None:
    """``out`` may be absent, empty, or a bundle (replaced only after a passing export)."""
    if out.exists() and (not out.is_dir() or (
            any(out.iterdir()) and not (out / "manifest.json").is_file())):
        raise ValueError(f"{out} exists and is not a bundle directory; refusing to overwrite it")


def _fresh(path: Path) -> Path:
    import shutil

    if path.exists():
        shutil.rmtree(path)
    path.mkdir(parents=True)
    return path


def _write_manifest(root: Path, manifest: dict[str, Any], name: str = "manifest.json") -> None:
    from export.bundle import _jsonable

    tmp = root / (name + ".tmp")
    tmp.write_text(json.dumps(_jsonable(manifest), indent=2, allow_nan=False) + "\n",
                   encoding="utf-8")
    tmp.replace(root / name)


def _promote(staging: Path, out: Path) -> None:
    import shutil

    if out.exists():
        shutil.rmtree(out)
    staging.replace(out)
    failed = out.with_name(out.name + ".failed")
    if failed.exists():
        shutil.rmtree(failed)


class _SetAside:
    """``with _SetAside(staging, out):`` an error inside (other than a failed parity check,
    which sets the bundle aside itself) moves the staging directory to ``<out>.failed``."""

    def __init__(self, staging: Path, out: Path) -> None:
        self.staging, self.out = staging, out

    def __enter__(self) -> None:
        return None

    def __exit__(self, kind: Any, exc: Any, tb: Any) -> None:
        if kind is not None and not issubclass(kind, ExportParityError) and \
                self.staging.exists():
            _fail(self.staging, self.out, None)


def _fail(staging: Path, out: Path, manifest: dict[str, Any] | None) -> Path:
    """Set a bundle that failed its check aside as ``<out>.failed`` with no manifest.json
    (the manifest it would have had, if any, as manifest.failed.json)."""
    import shutil

    (staging / "manifest.json").unlink(missing_ok=True)
    if manifest is not None:
        _write_manifest(staging, {**manifest, "status": "failed"}, "manifest.failed.json")
    failed = out.with_name(out.name + ".failed")
    if failed.exists():
        shutil.rmtree(failed)
    staging.replace(failed)
    return failed


# --------------------------------------------------------------------------------------------
# INT8


def _check_stages(stages: list[str]) -> None:
    from runtime.bundle import STAGES

    bad = [s for s in stages if s not in STAGES]
    if bad:
        raise ValueError(f"--quantize-stages: unknown stage(s) {bad}; stages are {list(STAGES)}")


def gemm_as_matmul(model: Any) -> int:
    """Rewrite every ``Gemm(A, B, C)`` with constant B (alpha = 1, no transA, beta = 1) as
    ``MatMul(A, B') + C`` in place (B' = B transposed when transB), so that dynamic
    quantisation, which covers MatMul but not Gemm, reaches the Linear layers.
    Returns the number of nodes rewritten."""
    import numpy as np
    import onnx
    from onnx import helper, numpy_helper

    graph = model.graph
    inits = {t.name: t for t in graph.initializer}
    new_nodes, count = [], 0
    for node in graph.node:
        attrs = {a.name: helper.get_attribute_value(a) for a in node.attribute}
        ok = (node.op_type == "Gemm" and node.input[1] in inits
              and attrs.get("transA", 0) == 0 and float(attrs.get("alpha", 1.0)) == 1.0
              and float(attrs.get("beta", 1.0)) == 1.0)
        if not ok:
            new_nodes.append(node)
            continue
        w = numpy_helper.to_array(inits[node.input[1]])
        if attrs.get("transB", 0):
            w = w.T
        wname = f"{node.input[1]}__matmul_{count}"
        graph.initializer.append(numpy_helper.from_array(np.ascontiguousarray(w), wname))
        has_c = len(node.input) > 2 and node.input[2] != ""
        mm_out = f"{node.output[0]}__matmul" if has_c else node.output[0]
        base = node.name or f"gemm_{count}"
        new_nodes.append(helper.make_node("MatMul", [node.input[0], wname], [mm_out],
                                          name=f"{base}__matmul"))
        if has_c:
            new_nodes.append(helper.make_node("Add", [mm_out, node.input[2]], [node.output[0]],
                                              name=f"{base}__bias"))
        count += 1
    del graph.node[:]
    graph.node.extend(new_nodes)
    used = {i for n in graph.node for i in n.input}
    keep = [t for t in graph.initializer if t.name in used]
    del graph.initializer[:]
    graph.initializer.extend(keep)
    onnx.checker.check_model(model)
    return count


def quantize_stage(src: Path, dst: Path, *, per_channel: bool = False,
                   op_types: tuple[str, ...] = QUANT_OP_TYPES) -> dict[str, Any]:
    """Dynamic INT8 (QInt8 weights, uint8 activations quantised at run time) of one stage
    file; the metadata_props are carried over. Returns what was done (op counts)."""
    import logging
    import tempfile
    from collections import Counter

    import onnx
    from onnxruntime.quantization import QuantType, quantize_dynamic

    model = onnx.load(str(src))
    rewritten = gemm_as_matmul(model)
    meta = {p.key: p.value for p in model.metadata_props}
    before = Counter(n.op_type for n in model.graph.node)
    log = logging.getLogger()
    level = log.level
    log.setLevel(logging.ERROR)  # quantize_dynamic logs advice about pre-processing
    try:
        with tempfile.TemporaryDirectory() as tmp:
            mid = Path(tmp) / "fp32.onnx"
            onnx.save(model, str(mid))
            quantize_dynamic(mid, dst, op_types_to_quantize=list(op_types),
                             per_channel=per_channel, weight_type=QuantType.QInt8)
    finally:
        log.setLevel(level)
    q = onnx.load(str(dst))
    after = Counter(n.op_type for n in q.graph.node)
    meta.update({"quantization": f"dynamic-int8 (QInt8{', per-channel' if per_channel else ''})"})
    _set_meta(q, meta)
    onnx.save(q, str(dst))
    onnx.checker.check_model(str(dst))
    return {"gemm_rewritten": rewritten,
            "quantized_ops": {op: before[op] for op in op_types if before[op]},
            "integer_ops": {k: v for k, v in after.items() if "Integer" in k or "Quant" in k}}


def _set_meta(model: Any, meta: dict[str, str]) -> None:
    del model.metadata_props[:]
    for k, v in meta.items():
        model.metadata_props.add(key=str(k), value=str(v))


def time_stages(paths: dict[str, Path], feed: dict[str, Any], repeats: int,
                threads: int | None = None) -> dict[str, list[float]]:
    """Milliseconds of each graph on the same inputs, the graphs' runs interleaved (one
    warm-up each) so that load on the machine hits them alike. paths: {variant: file}."""
    import time

    from export.onnx_export import ort_session

    sessions = {k: ort_session(p, threads) for k, p in paths.items()}
    names = {k: [o.name for o in s.get_outputs()] for k, s in sessions.items()}
    for k, s in sessions.items():
        s.run(names[k], feed)
    times: dict[str, list[float]] = {k: [] for k in sessions}
    for _ in range(repeats):
        for k, s in sessions.items():
            t0 = time.perf_counter()
            s.run(names[k], feed)
            times[k].append((time.perf_counter() - t0) * 1e3)
    return times


def quantize_bundle(
    src: Path,
    out: Path,
    scenes: list[Path],
    settings: dict[str, Any],
    *,
    stages: list[str] | None = None,
    per_channel: bool = False,
    min_speedup: float = MIN_SPEEDUP,
    map_tolerance: float = INT8_MAP_TOLERANCE,
    threads: int | None = None,
    repeats: int = 7,
    reference: Any = None,
    progress: bool = True,
) -> dict[str, Any]:
    """Write the int8 twin of the verified fp32 bundle ``src`` as ``out`` (see the module
    doc); ``reference``: the fp32 bundle's Evaluation on ``scenes`` (recomputed when None).
    Returns a summary (stages, speed, parity, metrics). Raises :class:`ExportParityError` (bundle
    left as ``<out>.failed``) when int8 loses more than ``map_tolerance`` mAP."""
    import copy
    import shutil
    import statistics

    import numpy as np
    import onnx

    from export.onnx_export import compare_outputs, ort_session
    from runtime.bundle import file_sha256, load_bundle
    from runtime.pipeline import OnnxStageRunner, RecordingRunner
    from sdk.detector import Detector
    from sdk.evaluate import evaluate

    fp32 = load_bundle(src)
    frames = int(settings["frames"])
    if reference is None:
        reference = evaluate(Detector(fp32, threads=threads), scenes, max_frames=frames,
                             progress=progress)
    # the first scene's real stage inputs, as the runtime feeds them
    rec = RecordingRunner(OnnxStageRunner(fp32, threads=threads))
    Detector.from_runner(rec, fp32.glue, fp32.classes).detect(scenes[0], max_frames=frames)

    staging = _fresh(out.with_name(out.name + ".partial"))
    with _SetAside(staging, out):
        speed: dict[str, Any] = {}
        chosen: list[str] = []
        stage_parity: dict[str, Any] = {}
        for stage in fp32.stages:
            src_file = fp32.stage_path(stage)
            cand = staging / f"{stage}.int8.onnx"
            info = quantize_stage(src_file, cand, per_channel=per_channel)
            feed = rec.inputs.get(stage)
            entry: dict[str, Any] = {"ops": info}
            if info["integer_ops"] and feed is not None:
                t = time_stages({"fp32": src_file, "int8": cand}, feed, repeats, threads)
                f_ms, i_ms = statistics.median(t["fp32"]), statistics.median(t["int8"])
                # the median of the interleaved pairs' ratios cancels drifts in the machine's load
                ratio = statistics.median(f / max(i, 1e-9) for f, i in zip(t["fp32"], t["int8"]))
                ref = rec.outputs[stage]
                got = dict(zip(ref, ort_session(cand, threads).run(list(ref), feed)))
                err = compare_outputs(stage, "scene", {}, got, ref)
                entry.update({"fp32_ms": round(f_ms, 3), "int8_ms": round(i_ms, 3),
                              "speedup": round(ratio, 3), "repeats": repeats,
                              "max_rel_vs_fp32": err.max_rel, "max_abs_vs_fp32": err.max_abs,
                              "outputs_vs_fp32": {o.name: o.max_rel for o in err.outputs}})
                stage_parity[stage] = {
                    "exporter": fp32.manifest["parity"]["stages"].get(stage, {}).get("exporter"),
                    "reference": "the fp32 bundle's stage (int8 weights are not held to rtol)",
                    "rtol": None, "max_abs": err.max_abs, "max_rel": err.max_rel,
                    "cases": [err.to_dict()]}
            elif not info["integer_ops"]:
                entry["skipped"] = "no MatMul / Conv with constant weights"
            else:
                entry["skipped"] = "the scene did not reach this stage; not timed"
            if stages is not None:
                take = stage in stages and bool(info["integer_ops"])
            else:
                take = entry.get("speedup", 0.0) >= min_speedup
            entry["quantized"] = take
            speed[stage] = entry
            final = staging / f"{stage}.onnx"
            if take:
                cand.replace(final)
                chosen.append(stage)
            else:
                cand.unlink()
                shutil.copyfile(src_file, final)

        manifest = copy.deepcopy(fp32.manifest)
        version = f"{fp32.model_version}-int8"
        manifest["model"] = {**manifest.get("model", {}), "version": version}
        for stage in fp32.stages:
            path = staging / f"{stage}.onnx"
            g = onnx.load(str(path))
            meta = {p.key: p.value for p in g.metadata_props}
            meta["model_version"] = version
            _set_meta(g, meta)
            onnx.save(g, str(path))
            manifest["stages"][stage]["sha256"] = file_sha256(path)
            manifest["stages"][stage]["quantized"] = stage in chosen
            if stage in chosen:
                manifest["parity"]["stages"][stage] = stage_parity.get(stage, {})
        _write_manifest(staging, manifest)  # provisional, to load and evaluate

        ev = evaluate(Detector(load_bundle(staging), threads=threads), scenes, max_frames=frames,
                      progress=progress)
        glue = fp32.glue
        e2e = end_to_end_parity(ev, reference, score_threshold=glue.score_threshold,
                                max_detections=glue.max_detections, nms_iou=glue.nms_iou,
                                names=("int8", "fp32"), map_tolerance=np.inf,
                                require_matches=False)
        failures = []
        for key, m in e2e["map"].items():
            if m["delta"] is not None and m["delta"] < -map_tolerance:
                failures.append(f"{key} drops by {-m['delta']:.4f} (int8 {m['int8']:.4f}, fp32 "
                                f"{m['fp32']:.4f}; tolerance {map_tolerance})")
        e2e.update({"map_tolerance": map_tolerance, "passed": not failures, "failures": failures,
                    "rule": "matched boxes are reported, not required (int8 moves boxes); int8 mAP "
                            f"may fall at most {map_tolerance} below fp32 at 0.25 and 0.5"})
        section = {
            "method": "onnxruntime.quantization.quantize_dynamic",
            "weight_type": "QInt8",
            "activations": "uint8, quantised at run time",
            "per_channel": per_channel,
            "op_types": list(QUANT_OP_TYPES),
            "gemm_as_matmul": True,
            "selection": ("explicit (--quantize-stages)" if stages is not None else
                          f"automatic: median fp32 / int8 time ratio >= {min_speedup}"),
            "stages": chosen,
            "speed": speed,
            "speed_note": (f"each stage's fp32 and int8 graphs on the first scene's stage inputs "
                           f"({scenes[0].name}, {frames} keyframes), runs interleaved in one "
                           f"process after a warm-up, median of {repeats}, milliseconds; "
                           f"speedup: the median of the runs' fp32 / int8 ratios"),
            "fp32_bundle": {"path": src.name, "model_version": fp32.model_version,
                            "manifest_sha256": file_sha256(src / "manifest.json")},
            "end_to_end": e2e,
        }
        if not chosen:
            section["note"] = ("no stage ran faster in int8 here: this bundle's graphs are "
                               "the fp32 ones (metadata aside)")
            import warnings

            warnings.warn(f"{out}: {section['note']}", RuntimeWarning, stacklevel=2)
        manifest["quantization"] = section
        manifest["parity"]["end_to_end"] = e2e
        manifest["metrics"] = _metrics_section(ev, settings,
                                               fp32.manifest.get("metrics", {}).get("training_run"),
                                               "onnx int8 bundle")
        if failures:
            failed = _fail(staging, out, manifest)
            raise ExportParityError(
                f"{out}: the int8 bundle loses accuracy against fp32 ({'; '.join(failures)}); "
                f"left as {failed} (the fp32 bundle {src} is fine)", e2e, failed)
        _write_manifest(staging, manifest)
        load_bundle(staging)
        _promote(staging, out)
        keys = ("fp32_ms", "int8_ms", "speedup", "quantized")
        return {"bundle": str(out), "stages": chosen,
                "speed_ms": {s: {k: v for k, v in e.items() if k in keys}
                             for s, e in speed.items()},
                "end_to_end": _brief(e2e),
                "metrics": {k: manifest["metrics"][k] for k in _MAP_KEYS.values()}}
