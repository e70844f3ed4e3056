"""The export of ``scatterdet export CKPT --out BUNDLE``: a training checkpoint to a verified
ONNX bundle.

It loads the checkpoint (its run's ``config.json`` beside it), exports the four
stages with :func:`export.bundle.export_bundle` (per-stage parity against PyTorch on dummy
inputs and on the first val scene's real stage inputs), then holds the whole detector equal
end to end and records what the bundle scores::

    scatterdet export runs/ps_main/model.safetensors --out models/scatterdet-synth \\
        [--data data/synth --split val --parity-scenes 10 --frames 50] [--quantize]

Then it holds the bundle equal to the eager model end to end and on the glue replay
(``export.parity``, ``export.replay``), writes it through ``export.staging`` (promoted only when
everything passed) and, with ``quantize``, writes the INT8 twin (``export.quantize``).

The manifest's ``metrics`` are the ONNX run's val scores (mAP and recall at 0.25 / 0.5, the
full per-class report), the exact evaluation settings (dataset, split, scene ids, keyframes,
seed) and the median milliseconds of every pipeline step; ``metrics.training_run`` holds the
run's own ``metrics.json`` when it has one.

``scene_stage_parity=False`` (``--no-scene-stage-parity``) skips export_bundle's per-stage check
on the first scene's real inputs: its max-error rule fails on a single depth pixel whose ordinal
logit sits at 0 and flips a bin (0.12 m, max_rel 0.034; seen on 1 of 60,000 pixels of a real
scene); the end-to-end check still runs.
"""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path
from typing import Any

from export.parity import (
    IOU_THRESHOLDS,
    MAP_KEYS,
    MAP_TOLERANCE,
    brief,
    end_to_end_parity,
    metrics_section,
)
from export.quantize import INT8_MAP_TOLERANCE, check_stages, quantize_bundle
from export.staging import SetAside, check_target, conclude, fresh_dir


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
    map_tolerance: float = MAP_TOLERANCE,
    progress: bool = True,
    no_box_weights: str | Path | None = None,
    no_box_max_points: int = 0,
    no_box_passes: int = 0,
    predicted_weights: str | Path | None = None,
) -> dict[str, Any]:
    """Export ``checkpoint`` to the bundle ``out`` (and ``<out>-int8`` with ``quantize``),
    verified end to end on the first ``parity_scenes`` scenes of ``data``/``split``.

    no_box_weights: the no-box detector's stage-3 weights (``export.no_box``: a float16 file
    of them, or a full checkpoint of a run that trained stage 3 only from ``checkpoint``);
    the bundle then carries it, its end-to-end parity (whole images) and its no-box metrics.
    no_box_max_points: P_max where whole images are scattered (``GlueParams.point_budget``),
    in the bundle's glue and in the eager model it is checked against; 0: the checkpoint's.
    no_box_passes: draws of points there, their detections merged
    (``GlueParams.no_box_passes``), likewise; 0: the checkpoint's.
    predicted_weights: the predicted-box detector's stage-3 weights, the same kind of file
    (a run that trained stage 3 on the 2D detector's boxes); the bundle then carries it, held
    to PyTorch stage by stage (``runtime.bundle.PREDICTED_BOX_STAGES``).

    Returns a summary (paths, parity, metrics, int8 speed). Raises ValueError for bad
    arguments, ``export.onnx_export.ParityError`` / ``ExportError`` when a stage does not
    export, and :class:`ExportParityError` when a bundle fails its end-to-end check (the
    bundle is then left as ``<out>.failed`` without a valid manifest).
    """
    from export.checkpoint import load_model, run_config
    from sdk.evaluate import scene_dirs

    if not 0.0 <= map_tolerance < 1.0:
        raise ValueError(f"--map-tolerance must be in [0, 1), got {map_tolerance}")
    ckpt = Path(checkpoint)
    if ckpt.is_dir():
        ckpt = ckpt / "model.safetensors"
    if not ckpt.is_file():
        raise ValueError(f"{checkpoint}: no such checkpoint")
    if parity_scenes < 1:
        raise ValueError(f"--parity-scenes must be >= 1, got {parity_scenes}")
    if frames < 1:
        raise ValueError(f"--frames must be >= 1, got {frames}")
    if no_box_max_points < 0:
        raise ValueError(f"--no-box-max-points must be >= 1 (or 0: the checkpoint's), got "
                         f"{no_box_max_points}")
    if not 0 <= no_box_passes <= 16:
        raise ValueError(f"--no-box-passes must be in [1, 16] (or 0: the checkpoint's), got "
                         f"{no_box_passes}")
    if timing_repeats < 1:
        raise ValueError(f"--timing-repeats must be >= 1, got {timing_repeats}")
    out = Path(out)
    int8_out = out.with_name(out.name + "-int8")
    for target in (out, int8_out) if quantize else (out,):
        check_target(target)
    if quantize_stages is not None:
        check_stages(quantize_stages)

    train_cfg = run_config(ckpt)
    inference = {k: v for k, v in (("no_box_max_points", no_box_max_points),
                                   ("no_box_passes", no_box_passes)) if v}
    model = load_model(ckpt, dataclasses.replace(train_cfg.model, **inference)
                       if inference else None)
    no_box, no_box_info = stage3_variant(model, no_box_weights)
    predicted, predicted_info = stage3_variant(model, predicted_weights)
    data = Path(data)
    scenes = scene_dirs(data, split, parity_scenes)
    info = data_info(data, split, scenes, train_cfg.data)
    metrics_path = ckpt.parent / "metrics.json"
    run_metrics = json.loads(metrics_path.read_text()) if metrics_path.is_file() else None
    settings = eval_settings(data, split, scenes, frames)

    from export.bundle import export_bundle
    from runtime.bundle import load_bundle
    from sdk.detector import Detector
    from sdk.evaluate import evaluate

    staging = fresh_dir(out.with_name(out.name + ".partial"))
    with SetAside(staging, out):
        scene = parity_inputs(model, scenes[0], frames) if scene_stage_parity else None
        manifest = export_bundle(
            model, staging, train_config=train_cfg.to_dict(), data_info=info,
            metrics=run_metrics, parity_scene=scene, model_version=model_version,
            keyframes=frames, no_box=no_box, no_box_info=no_box_info, predicted=predicted,
            predicted_info=predicted_info)
        manifest["parity"]["scene_stage_check"] = (
            f"first scene {scenes[0].name}" if scene_stage_parity else "skipped (asked)")

        det_onnx = Detector(load_bundle(staging), threads=threads)
        ev_onnx = evaluate(det_onnx, scenes, max_frames=frames, progress=progress)
        # whole images score lower: their own default threshold, chosen the same way
        ev_whole = evaluate(det_onnx, scenes, max_frames=frames, use_2d_boxes=False,
                            progress=progress)
        sweep = train_cfg.multiview_depth_params()  # the bundle's plane sweep, both sides
        ev_torch = evaluate(torch_detector(model, threads, multiview_depth=sweep), scenes,
                            max_frames=frames, progress=progress)
        glue = model.glue
        e2e = end_to_end_parity(ev_onnx, ev_torch, score_threshold=glue.score_threshold,
                                max_detections=glue.max_detections, nms_iou=glue.nms_iou,
                                names=("onnx", "torch"),
                                min_matched_fraction=min_matched_fraction,
                                map_tolerance=map_tolerance)
        e2e["torch_median_stage_ms"] = dict(ev_torch.stage_ms)
        manifest["parity"]["end_to_end"] = e2e
        failures = list(e2e["failures"])
        if no_box is not None:  # whole images run the no-box detector: held equal as well
            ev_whole_torch = evaluate(torch_detector(model, threads, no_box, sweep), scenes,
                                      max_frames=frames, use_2d_boxes=False, progress=progress)
            e2e_whole = end_to_end_parity(
                ev_whole, ev_whole_torch, score_threshold=glue.score_threshold,
                max_detections=glue.max_detections, nms_iou=glue.nms_iou,
                names=("onnx", "torch"), min_matched_fraction=min_matched_fraction,
                map_tolerance=map_tolerance)
            manifest["parity"]["end_to_end_no_box"] = e2e_whole
            failures += [f"without 2D boxes: {f}" for f in e2e_whole["failures"]]
        replay = glue_replay_parity(model, staging, scenes, frames, threads, progress)
        manifest["parity"]["glue_replay"] = replay
        manifest["metrics"] = metrics_section(ev_onnx, settings, run_metrics, "onnx fp32 bundle")
        manifest["metrics"]["no_box"] = metrics_section(
            ev_whole, {**settings, "use_2d_boxes": False}, None,
            "onnx bundle, no-box detector" if no_box is not None else "onnx fp32 bundle")
        for ev, key in ((ev_onnx, "default_score_threshold"),
                        (ev_whole, "default_score_threshold_no_boxes")):
            if ev.best_f1 is not None:  # what Detector.detect shows by default
                manifest["decode"][key] = round(ev.best_f1["threshold"], 4)
                manifest["decode"][f"{key}_choice"] = {
                    "rule": "best F1 at 3D IoU 0.25 over all classes", "split": split,
                    "scenes": len(scenes), **ev.best_f1}
        failures += replay["failures"]
        conclude(staging, out, manifest, e2e, None if not failures else (
            f"{out}: the ONNX bundle does not reproduce PyTorch end to end "
            f"({'; '.join(failures)})"))

    summary: dict[str, Any] = {
        "bundle": str(out),
        "end_to_end": brief(e2e),
        "glue_replay": {k: replay[k] for k in ("passed", "totals", "matched_fraction")},
        "metrics": {k: manifest["metrics"][k] for k in MAP_KEYS.values()},
        "metrics_no_box": {k: manifest["metrics"]["no_box"][k] for k in MAP_KEYS.values()},
        "median_stage_ms": manifest["metrics"]["median_stage_ms"],
    }
    if quantize:
        q = quantize_bundle(out, int8_out, scenes, settings, stages=quantize_stages,
                            per_channel=per_channel, map_tolerance=int8_map_tolerance,
                            threads=threads, repeats=timing_repeats, reference=ev_onnx,
                            progress=progress)
        summary["int8"] = q
    return summary


def stage3_variant(model: Any, weights: str | Path | None
                   ) -> tuple[Any, dict[str, str] | None]:
    """``model`` with a stage-3 weights file in place (``export.no_box``: the no-box or the
    predicted-box detector) and the manifest's record of the file, or (None, None)."""
    if weights is None:
        return None, None
    from export.no_box import load_no_box_weights, no_box_model
    from runtime.bundle import file_sha256

    path = Path(weights)
    return (no_box_model(model, load_no_box_weights(path, model)),
            {"weights_file": path.name, "weights_sha256": file_sha256(path)})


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

    # the graphs' arithmetic on the same glue decisions: the detections as select_detections
    # leaves them, before the multi-view refinement (pure glue after the last graph, which both
    # free-running runs of the end-to-end check do apply)
    glue = dataclasses.replace(model.glue, refine=None)
    bundle = load_bundle(bundle_dir)
    runner = ReplayRunner(OnnxStageRunner(bundle, threads=threads),
                          TorchStageRunner(model, threads), glue, len(model.cfg.classes))
    detector = Detector.from_runner(runner, glue, model.cfg.classes,
                                    {"name": "scatterdet", "version": "replay"},
                                    multiview_depth=bundle.multiview_depth_params)
    ev = evaluate(detector, scenes, max_frames=frames, progress=progress)
    return replay_parity(list(ev.scenes), list(ev.results), runner.results,
                         score_threshold=glue.score_threshold,
                         max_detections=glue.max_detections, nms_iou=glue.nms_iou,
                         errors=runner.errors)


def torch_detector(model: Any, threads: int | None = None, no_box: Any = None,
                   multiview_depth: Any = None) -> Any:
    """An ``sdk.Detector`` running ``model`` in eager PyTorch (the parity reference), with the
    no-box detector ``no_box`` on whole images when given and the plane sweep
    ``multiview_depth`` (``runtime.mvdepth.MultiViewDepthParams``) on its depth."""
    from export.torch_runner import TorchStageRunner
    from sdk.detector import Detector

    return Detector.from_runner(TorchStageRunner(model, threads, no_box), model.glue,
                                model.cfg.classes, {"name": "scatterdet", "version": "torch"},
                                no_box_detector=no_box is not None,
                                multiview_depth=multiview_depth)


def parity_inputs(model: Any, scene_dir: Path, frames: int) -> Any:
    """The network inputs ``sdk.Detector.detect`` builds for a scene directory (keyframes,
    resizing, 2D boxes scaled to network pixels), as the Sample-like object
    ``export.bundle.scene_stage_inputs`` takes: images (F, 3, H, W) float32, K (F, 3, 3),
    poses (F, 4, 4), boxes / labels per frame (or None)."""
    from types import SimpleNamespace

    net = torch_detector(model).prepare(scene_dir, max_frames=frames)  # what detect runs on
    return SimpleNamespace(images=net.images, K=net.K_net, poses=net.poses, boxes=net.boxes,
                           labels=net.labels)



def eval_settings(data: Path, split: str, scenes: list[Path], frames: int) -> dict[str, Any]:
    return {"evaluator": "sdk.evaluate.evaluate", "data": str(data), "split": split,
            "scenes": [p.name for p in scenes], "frames": frames, "seed": 0,
            "use_2d_boxes": True, "oracle_depth": False, "iou_thresholds": list(IOU_THRESHOLDS),
            "seed_note": "Detector.detect's scattering seed (evaluate passes none)"}



def data_info(data: Path, split: str, scenes: list[Path], train_data: str) -> dict[str, Any]:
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

