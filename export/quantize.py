"""``scatterdet export --quantize``: the INT8 twin of a verified fp32 bundle.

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
and, then, GridSample) gains nothing, the backbone 0.96-1.14x, the proposal head 1.0-1.56x (1.3x at
one thread); per-channel scales changed neither speed nor error consistently (off by default).
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

from export.parity import (
    MAP_KEYS,
    brief,
    end_to_end_parity,
    metrics_section,
)
from export.staging import SetAside, conclude, fresh_dir, write_manifest

INT8_MAP_TOLERANCE = 0.01
"""Default largest mAP drop of the int8 bundle below the fp32 bundle (at 0.25 and 0.5)."""

MIN_SPEEDUP = 1.1
"""fp32 / int8 median time a stage must reach to be kept in int8 (automatic selection)."""

QUANT_OP_TYPES = ("MatMul", "Conv")
"""Operators whose constant weights dynamic quantisation turns into int8 (Gemm is rewritten
as MatMul + Add first)."""


def check_stages(stages: list[str]) -> None:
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

    staging = fresh_dir(out.with_name(out.name + ".partial"))
    with SetAside(staging, out):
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
        write_manifest(staging, manifest)  # provisional, to load and evaluate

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
        manifest["metrics"] = metrics_section(ev, settings,
                                               fp32.manifest.get("metrics", {}).get("training_run"),
                                               "onnx int8 bundle")
        conclude(staging, out, manifest, e2e, None if not failures else (
            f"{out}: the int8 bundle loses accuracy against fp32 ({'; '.join(failures)}; the "
            f"fp32 bundle {src} is fine)"))
        keys = ("fp32_ms", "int8_ms", "speedup", "quantized")
        return {"bundle": str(out), "stages": chosen,
                "speed_ms": {s: {k: v for k, v in e.items() if k in keys}
                             for s, e in speed.items()},
                "end_to_end": brief(e2e),
                "metrics": {k: manifest["metrics"][k] for k in MAP_KEYS.values()}}
