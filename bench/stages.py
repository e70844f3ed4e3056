"""Sections 1 and 2: the stage breakdown of ``Detector.detect``, and onnxruntime against eager
PyTorch (and the INT8 bundle) on the same inputs with the same threads."""

from __future__ import annotations

import copy
import dataclasses
import json
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from bench.context import ONNX_STAGES, BenchContext
from bench.measure import interleaved, summarize
from bench.plots import PLOTS_MISSING, bar_chart
from bench.report import Section
from runtime.pipeline import OVERLAPPED_STEPS, RecordingRunner
from runtime.voxelize import voxelize
from sdk.detector import Detector

__all__ = ["backends_section", "record_stage_inputs", "scene_inputs", "stages_section"]


def scene_inputs(det: Detector, scene: Path, frames: int) -> dict[str, Any]:
    """What a row names: keyframes, network image size, points and voxels of one detect."""
    res = det.detect(scene, max_frames=frames)
    glue = det.pipeline.glue
    n_vox = len(voxelize(res.points, glue.voxel_size).coords) if len(res.points) else 0
    return {"frames": len(res.keyframes), "image_size": tuple(glue.image_size),
            "points": int(len(res.points)), "voxels": int(n_vox)}


def inputs_text(info: dict[str, Any]) -> str:
    w, h = info["image_size"]
    return (f"{info['frames']} frames of {w}x{h}, {info['points']:,} points, "
            f"{info['voxels']:,} voxels")


def record_stage_inputs(det: Detector, scene: Path, frames: int) -> RecordingRunner:
    """Run one detect through a recorder: the real inputs and outputs of every learned stage."""
    rec = RecordingRunner(det.pipeline.runner)
    Detector.from_runner(rec, det.pipeline.glue, det.classes).detect(scene, max_frames=frames)
    return rec


def stages_section(ctx: BenchContext) -> Section:
    sec = Section("stages", "1. Stage breakdown of Detector.detect")
    det = Detector(ctx.bundle, threads=ctx.threads)
    frames = ctx.sizes.frames
    by_scene: list[list[dict[str, float]]] = []
    infos = []
    for scene in ctx.scenes:
        infos.append(scene_inputs(det, scene, frames))  # also the warm-up
        by_scene.append([det.detect(scene, max_frames=frames).timings
                         for _ in range(ctx.repeats)])
    # the breakdown is the first scene's ("the scene" of every other section): scenes of
    # different sizes pooled into one p50 would name none of them (a scene of a few hundred
    # points pulled the pooled total under the first scene's); the others get a total each
    runs = by_scene[0]
    steps = [k for k in runs[0] if k != "total"]
    total = summarize([r["total"] for r in runs])
    onnx_ms = [sum(r.get(s, 0.0) for s in ONNX_STAGES) for r in runs]
    glue_share = [(r["total"] - o) / r["total"] for r, o in zip(runs, onnx_ms)]
    inputs = "; ".join(f"{s.name}: {inputs_text(i)}" for s, i in zip(ctx.scenes, infos))
    sec.method = (f"`Detector.detect` (onnxruntime, {ctx.threads} threads) on {len(ctx.scenes)} "
                  f"scene(s) x {ctx.repeats} repeats after one warm-up each, {frames} keyframes, "
                  f"2D boxes on; the pipeline's own timings of every step, on the first scene "
                  f"({ctx.scenes[0].name}); each other scene has its own total row. Inputs: "
                  f"{inputs}. "
                  "The meshes row is `detect(..., meshes=True)`'s mesh decoding of every kept "
                  "detection of the first scene (not in the total). The steps of kind "
                  "'glue beside' run in a worker thread while point_features runs: their own "
                  "durations, not on the critical path and in no sum; overlap_wait is the "
                  "time the request waited for them after the stage returned; frame_stream is "
                  "the image encoder's wait for keyframes the frame pool decodes beside it "
                  "(preprocess is then reading the scene and choosing keyframes). The glue "
                  "share is the total minus the ONNX stages.")
    for s in steps:
        summ = summarize([r[s] for r in runs])
        kind = "onnx" if s in ONNX_STAGES else "glue beside" if s in OVERLAPPED_STEPS else "glue"
        sec.rows.append({"name": s, "kind": kind,
                         "inputs": inputs_text(infos[0]), "p50_ms": summ["p50"],
                         "p95_ms": summ["p95"], "share": 100.0 * summ["p50"] / total["p50"]})
    sec.rows.append({"name": "total", "kind": "all", "inputs": inputs_text(infos[0]),
                     "p50_ms": total["p50"], "p95_ms": total["p95"], "share": 100.0})
    for scene, info, other in zip(ctx.scenes[1:], infos[1:], by_scene[1:]):
        summ = summarize([r["total"] for r in other])
        sec.rows.append({"name": f"total, {scene.name}", "kind": "all",
                         "inputs": inputs_text(info), "p50_ms": summ["p50"],
                         "p95_ms": summ["p95"], "share": None})
    share = summarize(glue_share)
    between = (*ONNX_STAGES, *OVERLAPPED_STEPS, "total", "preprocess", "frame_stream")
    steps_share = summarize([sum(v for k, v in r.items() if k not in between) / r["total"]
                             for r in runs])
    sec.rows.append({"name": "glue (all but the ONNX stages)", "kind": "glue",
                     "inputs": inputs_text(infos[0]),
                     "p50_ms": summarize([r["total"] - o for r, o in zip(runs, onnx_ms)])["p50"],
                     "p95_ms": summarize([r["total"] - o for r, o in zip(runs, onnx_ms)])["p95"],
                     "share": 100.0 * share["p50"]})
    sec.columns = [("name", "step"), ("kind", "kind"), ("p50_ms", "p50 ms"),
                   ("p95_ms", "p95 ms"), ("share", "% of total p50"), ("inputs", "inputs")]
    sec.data = {"frames": frames, "glue_share_p50": share["p50"], "glue_share_p95": share["p95"],
                "glue_steps_share_p50": steps_share["p50"],
                "runs_by_scene": by_scene, "inputs": infos}  # the rows' runs: by_scene[0]
    _mesh_row(ctx, det, sec)
    _no_box_rows(ctx, det, sec)
    _images_only_rows(ctx, det, sec)
    top = max((r for r in sec.rows if r["kind"] in ("onnx", "glue") and r["name"] in steps),
              key=lambda r: r["p50_ms"])
    sec.findings.append(f"The largest step is {top['name']} ({top['share']:.0f}% of the total "
                        f"p50); the glue takes {100 * share['p50']:.0f}% (p50 over runs), of "
                        f"which the glue steps between the stages (preprocessing left out) "
                        f"{100 * steps_share['p50']:.0f}%.")
    try:
        sec.plots.append(bar_chart(ctx.out / "stages.png", steps,
                                   {"p50": [summarize([r[s] for r in runs])["p50"] for s in steps],
                                    "p95": [summarize([r[s] for r in runs])["p95"] for s in steps]},
                                   title=f"Detector.detect steps, {frames} frames", ylabel="ms"))
    except ImportError:
        sec.missing.append(PLOTS_MISSING)
    return sec


def _mesh_row(ctx: BenchContext, det: Detector, sec: Section) -> None:
    """``detect(..., meshes=True)``'s mesh decoding (every kept detection) on the first scene,
    outside the total above; --quick only decodes detections scoring at least 0.3."""
    if not det.has_reconstruction:
        sec.missing.append("meshes: the bundle has no reconstruction branch")
        return
    scene, frames = ctx.scenes[0], ctx.sizes.frames
    threshold = 0.3 if ctx.quick else None
    det.detect(scene, max_frames=frames, meshes=True, score_threshold=threshold)  # warm-up
    ms, counts = [], []
    for _ in range(max(1, ctx.repeats if not ctx.quick else 1)):
        res = det.detect(scene, max_frames=frames, meshes=True, score_threshold=threshold)
        ms.append(res.timings["meshes"])
        counts.append(len(res.detections))
    s = summarize(ms)
    grid = det.pipeline.shape_grid
    sec.rows.append({"name": "meshes", "kind": "reconstruction", "p50_ms": s["p50"],
                     "p95_ms": s["p95"],
                     "inputs": f"{scene.name}: {counts[0]} detections"
                               + (" scoring >= 0.3" if threshold else "")
                               + f", {grid}^3 grid each"})
    sec.data["meshes"] = {"ms": ms, "detections": counts, "grid": grid,
                          "score_threshold": threshold}


def _no_box_rows(ctx: BenchContext, det: Detector, sec: Section) -> None:
    """``detect(..., use_2d_boxes=False)`` on the first scene with the bundle's draws of points
    (``glue.no_box_passes``) and with one, interleaved; outside the total above."""
    scene, frames = ctx.scenes[0], ctx.sizes.frames
    glue = det.pipeline.glue
    variants = {f"detect without 2D boxes, {glue.no_box_passes} pass(es) (the bundle's)": det}
    if glue.no_box_passes > 1:
        one = copy.copy(det)  # the same sessions and thresholds
        one.pipeline = det.pipeline.with_glue(dataclasses.replace(glue, no_box_passes=1))
        variants["detect without 2D boxes, 1 pass"] = one
    points = len(det.detect(scene, max_frames=frames, use_2d_boxes=False).points)
    ms = interleaved({k: _detect(d, scene, frames, use_2d_boxes=False)
                      for k, d in variants.items()}, ctx.repeats if not ctx.quick else 1)
    for name, values in ms.items():
        s = summarize(values)
        sec.rows.append({"name": name, "kind": "all", "p50_ms": s["p50"], "p95_ms": s["p95"],
                         "inputs": f"{scene.name}: whole images, {points:,} points a pass"})
    sec.data["no_box"] = {"passes": glue.no_box_passes, "points_per_pass": points, "ms": ms}


def _images_only_rows(ctx: BenchContext, det: Detector, sec: Section) -> None:
    """``detect`` on the first scene with its 2D boxes and without them (the bundle's 2D
    detector finds them), interleaved; outside the total above."""
    if not det.pipeline.has_detector2d:
        sec.missing.append("images only: the bundle has no 2D detector")
        return
    from runtime.scene import read_scene
    from sdk.evaluate import without_boxes2d

    scene, frames = ctx.scenes[0], ctx.sizes.frames
    given = read_scene(scene)
    bare = without_boxes2d(given)
    stage: list[float] = []

    def images_only() -> Any:
        res = det.detect(bare, max_frames=frames)
        stage.append(res.timings["detector2d"])
        return res

    ms = interleaved({"detect with the scene's 2D boxes": lambda: det.detect(
                          given, max_frames=frames),
                      "detect from images only (the bundle's 2D detector)": images_only},
                     ctx.repeats if not ctx.quick else 1)
    for name, values in ms.items():
        s = summarize(values)
        sec.rows.append({"name": name, "kind": "all", "p50_ms": s["p50"], "p95_ms": s["p95"],
                         "inputs": f"{scene.name}: {frames} keyframes"})
    s = summarize(stage[1:] or stage)  # the warm-up's call left out
    sec.rows.append({"name": "detector2d (images only)", "kind": "onnx", "p50_ms": s["p50"],
                     "p95_ms": s["p95"], "inputs": f"{scene.name}: {frames} keyframes"})
    p50 = {k: summarize(v)["p50"] for k, v in ms.items()}
    ratio = p50["detect from images only (the bundle's 2D detector)"] / p50[
        "detect with the scene's 2D boxes"]
    sec.findings.append(f"From images only, `Detector.detect` takes {ratio:.2f}x the time it "
                        f"takes with the scene's 2D boxes (p50, interleaved, {scene.name}); "
                        f"the 2D detector itself {s['p50']:.0f} ms.")
    sec.data["images_only"] = {"ms": ms, "detector2d_ms": stage, "ratio_p50": ratio}


def _metrics_of(bundle: Path) -> dict[str, Any]:
    try:
        m = json.loads((bundle / "manifest.json").read_text()).get("metrics", {})
    except (OSError, ValueError):
        return {}
    return m if isinstance(m, dict) else {}


def backends_section(ctx: BenchContext) -> Section:
    sec = Section("backends", "2. onnxruntime vs PyTorch eager (and INT8)")
    frames = ctx.sizes.frames
    scene = ctx.scenes[0]
    ort_det = Detector(ctx.bundle, threads=ctx.threads)
    info = scene_inputs(ort_det, scene, frames)
    dets: dict[str, Detector] = {"onnxruntime": ort_det}
    runners: dict[str, Any] = {"onnxruntime": ort_det.pipeline.runner}

    if ctx.checkpoint is None:
        sec.missing.append("no training checkpoint beside the bundle (give --checkpoint): no "
                           "eager-PyTorch rows")
    else:
        try:
            import torch  # noqa: F401 - only to learn whether it is there

            from export.checkpoint import load_torch_detector
        except ImportError:
            sec.missing.append("torch not installed (pip install 'scatterdet[train]'): no "
                               "eager-PyTorch rows")
        else:
            tdet = load_torch_detector(ctx.checkpoint, threads=ctx.threads)
            dets["pytorch"] = tdet
            runners["pytorch"] = tdet.pipeline.runner
    if ctx.int8_bundle is None:
        sec.missing.append(f"no INT8 bundle ({ctx.bundle.name}-int8 beside the bundle, or "
                           "--int8-bundle; `scatterdet export --quantize` writes one): no INT8 "
                           "rows")
    else:
        idet = Detector(ctx.int8_bundle, threads=ctx.threads)
        dets["int8"] = idet
        runners["int8"] = idet.pipeline.runner

    e2e = interleaved({k: _detect(d, scene, frames) for k, d in dets.items()}, ctx.repeats,
                      ctx.warmup)
    row = _backend_row("end to end", inputs_text(info),
                       {k: summarize(v) for k, v in e2e.items()})
    sec.rows.append(row)

    rec = record_stage_inputs(ort_det, scene, frames)
    for stage in ONNX_STAGES:
        inputs = rec.inputs[stage]
        fns = {k: _stage_call(r, stage, inputs) for k, r in runners.items()}
        st = {k: summarize(v) for k, v in interleaved(fns, ctx.repeats, ctx.warmup).items()}
        sec.rows.append(_backend_row(stage, f"{inputs_text(info)}: {_array_text(inputs)}", st))

    fp32 = _metrics_of(ctx.bundle)
    sec.data = {"fp32_map25": fp32.get("mAP@0.25"), "fp32_map50": fp32.get("mAP@0.5"),
                "frames": frames}
    row["onnxruntime_map25"] = _number(fp32.get("mAP@0.25"))
    if ctx.int8_bundle is not None:
        m8 = _metrics_of(ctx.int8_bundle)
        row["int8_map25"] = _number(m8.get("mAP@0.25"))
        sec.data.update({"int8_map25": m8.get("mAP@0.25"), "int8_map50": m8.get("mAP@0.5")})
        sec.findings.append(
            f"INT8 bundle: mAP@0.25 {m8.get('mAP@0.25')} / mAP@0.5 {m8.get('mAP@0.5')} (its "
            f"manifest) against fp32 {fp32.get('mAP@0.25')} / {fp32.get('mAP@0.5')}; end to "
            f"end {row.get('int8_ratio', float('nan')):.2f}x the fp32 bundle's speed.")
    sec.columns = [("name", "stage"), ("onnxruntime_p50_ms", "onnxruntime p50 ms"),
                   ("onnxruntime_p95_ms", "p95"), ("pytorch_p50_ms", "eager p50 ms"),
                   ("pytorch_p95_ms", "p95"), ("ratio", "eager / onnxruntime"),
                   ("int8_p50_ms", "int8 p50 ms"), ("int8_ratio", "fp32 / int8"),
                   ("onnxruntime_map25", "fp32 mAP@0.25 (manifest)"),
                   ("int8_map25", "int8 mAP@0.25 (manifest)"),
                   ("inputs", "inputs")]
    sec.method = (f"The same scene ({scene.name}, {frames} keyframes) through "
                  f"{', '.join(dets)}, {ctx.threads} threads each (onnxruntime intra-op, "
                  f"torch.set_num_threads), {ctx.repeats} interleaved rounds after "
                  f"{ctx.warmup} warm-up round(s). "
                  "End to end is `Detector.detect`; per stage, every backend runs the very "
                  "stage inputs recorded from one onnxruntime run (`RecordingRunner`). "
                  "Ratios are of p50s.")
    if "ratio" in row:
        sec.findings.append(f"onnxruntime is {row['ratio']:.2f}x as fast as eager PyTorch end "
                            "to end.")
    try:
        sec.plots.append(bar_chart(
            ctx.out / "backends.png", [r["name"] for r in sec.rows],
            {k: [r.get(f"{k}_p50_ms", 0.0) for r in sec.rows] for k in dets},
            title="p50 ms per backend", ylabel="ms", log=True))
    except ImportError:
        sec.missing.append(PLOTS_MISSING)
    return sec


def _number(v: Any) -> float | None:
    return float(v) if isinstance(v, (int, float)) and not isinstance(v, bool) else None


def _detect(det: Detector, scene: Path, frames: int, use_2d_boxes: bool = True
            ) -> Callable[[], Any]:
    return lambda: det.detect(scene, max_frames=frames, use_2d_boxes=use_2d_boxes)


def _stage_call(runner: Any, stage: str, inputs: dict[str, np.ndarray]) -> Callable[[], Any]:
    fn = getattr(runner, stage)
    return lambda: fn(**inputs)


def _array_text(inputs: dict[str, np.ndarray], limit: int = 3) -> str:
    items: Sequence[tuple[str, np.ndarray]] = list(inputs.items())[:limit]
    return ", ".join(f"{k} {'x'.join(str(d) for d in v.shape)}" for k, v in items) + (
        ", …" if len(inputs) > limit else "")


def _backend_row(name: str, inputs: str, summaries: dict[str, dict[str, float]]
                 ) -> dict[str, Any]:
    """One row of the backends table: p50 / p95 per backend and the speed ratios."""
    row: dict[str, Any] = {"name": name, "inputs": inputs}
    for k, s in summaries.items():
        row[f"{k}_p50_ms"], row[f"{k}_p95_ms"] = s["p50"], s["p95"]
    if "pytorch" in summaries:
        row["ratio"] = summaries["pytorch"]["p50"] / summaries["onnxruntime"]["p50"]
    if "int8" in summaries:
        row["int8_ratio"] = summaries["onnxruntime"]["p50"] / summaries["int8"]["p50"]
    return row
