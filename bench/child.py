"""Measurements that need a fresh process: ``python -m bench.child`` reads one task as JSON
on stdin and prints its result as JSON on stdout.

- ``pipeline``: peak memory and time of every step of one pipeline configuration (points or a
  dense grid, a number of keyframes, optionally a crop of the grid). Peak memory is measured
  in a process that has loaded nothing else: sessions with onnxruntime's CPU arena off and
  large allocations returned to the system (``MALLOC_MMAP_THRESHOLD_``), the high-water mark
  reset around each step (:class:`~bench.measure.MemoryProbe`), all relative to the
  resident memory after loading the bundle and the scene and one warm-up run (onnxruntime
  and the libraries initialise lazily on the first run; that is not the run's memory).
  onnxruntime allocates outside Python's allocator, so tracemalloc would not see it.
- ``roofline``: this machine's float32 GEMM peak (numpy and onnxruntime) and the image
  encoder's achieved rate, with the BLAS and onnxruntime thread counts fixed before numpy
  loads (environment set by :func:`run_child`).
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path
from typing import Any

__all__ = ["run_child"]

_ROOT = Path(__file__).resolve().parents[1]


def run_child(task: dict[str, Any], threads: int, timeout: float = 1800.0) -> dict[str, Any]:
    """Run one task in a fresh interpreter; its result, or ``{"error": message}``."""
    env = dict(os.environ)
    for var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
        env[var] = str(threads)
    env["MALLOC_MMAP_THRESHOLD_"] = "131072"  # large blocks come from mmap and go back on free
    env["PYTHONPATH"] = os.pathsep.join([str(_ROOT)] + ([env["PYTHONPATH"]]
                                                         if env.get("PYTHONPATH") else []))
    try:
        proc = subprocess.run([sys.executable, "-m", "bench.child"], input=json.dumps(task),
                              capture_output=True, text=True, env=env, timeout=timeout)
    except subprocess.TimeoutExpired:
        return {"error": f"{task['task']} task ran past {timeout:.0f} s"}
    lines = [ln for ln in proc.stdout.splitlines() if ln.startswith("{")]
    if proc.returncode != 0 or not lines:
        tail = (proc.stderr or proc.stdout).strip().splitlines()[-3:]
        return {"error": f"{task['task']} task failed (exit {proc.returncode}): "
                         + " | ".join(tail)}
    result: dict[str, Any] = json.loads(lines[-1])
    return result


def _pipeline_task(task: dict[str, Any]) -> dict[str, Any]:
    import dataclasses

    import numpy as np

    from bench.measure import MemoryProbe, summarize
    from runtime.bundle import create_sessions, load_bundle
    from runtime.grid import cell_centres, grid_box
    from runtime.pipeline import OnnxStageRunner, Pipeline
    from runtime.scene import scale_intrinsics
    from runtime.voxelize import voxelize
    from sdk.detector import Detector

    threads = int(task["threads"])
    bundle = load_bundle(task["bundle"])
    runner = OnnxStageRunner(bundle, create_sessions(bundle, None, threads, cpu_mem_arena=False))
    glue = dataclasses.replace(bundle.glue, **task.get("glue", {}))
    det = Detector.from_runner(runner, glue, bundle.classes)
    net = det.prepare(task["scene"], max_frames=int(task["frames"]))
    # the bundle's plane sweep on the depth, as Detector runs it (PS and GS alike)
    pipe = Pipeline.with_params(glue, bundle.num_classes, runner,
                                multiview_depth=bundle.multiview_depth_params)

    points = None
    grid_cells = None
    if task.get("crop_points"):
        # the grid's bounds come from the predicted depth: run the encoder once beforehand
        depth = runner.image_encoder(images=net.images)["depth"]
        s = 1.0 / glue.feature_stride
        intr = np.stack([scale_intrinsics(k, s, s) for k in net.K_net])
        first, dims = grid_box(depth, intr, net.poses, glue.grid_spacing)
        grid_cells = int(np.prod(dims))
        frac = min(1.0, float(task["crop_points"]) / grid_cells) ** (1.0 / 3.0)
        sub = np.maximum(1, np.round(dims * frac)).astype(np.int64)
        points = cell_centres(first + (dims - sub) // 2, sub, glue.grid_spacing)  # centred box
        del depth

    for _ in range(int(task.get("warmup", 1))):  # lazy initialisation is not the run's memory
        pipe.run(net.images, net.K_net, net.poses, net.boxes, net.labels, points=points)
    probe = MemoryProbe()
    probe.baseline()
    first_run = pipe.run(net.images, net.K_net, net.poses, net.boxes, net.labels,
                         points=points, step_hook=probe.step)
    peak, top = dict(probe.peak_mib), dict(probe.top_mib)
    overall = probe.overall_peak_mib
    times: dict[str, list[float]] = {}
    for _ in range(int(task.get("repeats", 1))):
        res = pipe.run(net.images, net.K_net, net.poses, net.boxes, net.labels, points=points)
        for k, v in res.timings.items():
            times.setdefault(k, []).append(v)
    n_points = int(len(first_run.points))
    voxels = int(len(voxelize(first_run.points, glue.voxel_size).coords)) if n_points else 0
    fh, fw = glue.feature_size[1], glue.feature_size[0]
    return {
        "frames": int(net.images.shape[0]), "image_size": list(glue.image_size),
        "feature_size": [fw, fh], "points": n_points, "voxels": voxels,
        "grid_cells": grid_cells, "memory_resettable": probe.resettable,
        "baseline_mib": probe.base_kib / 1024.0, "peak_mib": overall,
        "steps": {k: {"ms": summarize(v), "peak_mib": peak.get(k, 0.0),
                      "top_mib": top.get(k, 0.0)}
                  for k, v in times.items() if k != "total"},
        "total_ms": summarize(times["total"]),
    }


def _roofline_task(task: dict[str, Any]) -> dict[str, Any]:
    import numpy as np
    import onnxruntime as ort

    from bench.flops import (
        count_flops,
        matmul_model,
        measure_copy_bandwidth,
        measure_gemm_peak,
    )
    from bench.measure import interleaved, summarize
    from runtime.bundle import load_bundle

    threads, n, repeats = int(task["threads"]), int(task["gemm_n"]), int(task["repeats"])
    rng = np.random.default_rng(0)
    a = rng.standard_normal((n, n), dtype=np.float32)
    b = rng.standard_normal((n, n), dtype=np.float32)
    out: dict[str, Any] = {"threads": threads, "gemm_n": n}
    out["numpy"] = measure_gemm_peak(lambda: a @ b, n, n, n, repeats)

    opts = ort.SessionOptions()
    opts.intra_op_num_threads = threads
    try:
        mm = ort.InferenceSession(matmul_model(n).SerializeToString(), sess_options=opts,
                                  providers=["CPUExecutionProvider"])
        out["onnxruntime"] = measure_gemm_peak(lambda: mm.run(None, {"a": a, "b": b}), n, n, n,
                                               repeats)
    except ImportError:
        out["onnxruntime"] = {"error": "onnx not installed (needed to build the MatMul graph)"}

    bundle = load_bundle(task["bundle"])
    w, h = bundle.glue.image_size
    f = int(task["frames"])
    images = rng.random((f, 3, h, w), dtype=np.float32)
    enc = ort.InferenceSession(str(bundle.stage_path("image_encoder")), sess_options=opts,
                               providers=["CPUExecutionProvider"])
    ms = interleaved({"enc": lambda: enc.run(None, {"images": images})}, repeats)["enc"]
    out["encoder"] = {"frames": f, "image_size": [w, h], "ms": summarize(ms),
                      "best_ms": float(min(ms))}
    try:
        flops = count_flops(bundle.stage_path("image_encoder"), {"images": images.shape})
        out["encoder"].update({"gflop": flops.total / 1e9, "by_op": flops.by_op,
                               "uncounted": flops.uncounted})
    except ImportError:
        out["encoder"]["error"] = "onnx not installed (needed to count the graph's FLOPs)"
    out["bandwidth"] = measure_copy_bandwidth(int(task.get("copy_mib", 256)) << 20, repeats)
    if task.get("scene"):
        out["point_features"] = _point_features_work(task, bundle, opts, repeats)
    return out


def _point_features_work(task: dict[str, Any], bundle: Any, opts: Any,
                         repeats: int) -> dict[str, Any]:
    """point_features on the real inputs of one scene (recorded from a run of the pipeline):
    its p50 time alone and its FLOPs and tensor traffic counted from its graph."""
    import onnxruntime as ort

    from bench.flops import count_work
    from bench.measure import interleaved, summarize
    from bench.stages import record_stage_inputs
    from sdk.detector import Detector

    det = Detector(bundle, threads=int(task["threads"]))
    inputs = record_stage_inputs(det, task["scene"], int(task["frames"])).inputs["point_features"]
    path = bundle.stage_path("point_features")
    sess = ort.InferenceSession(str(path), sess_options=opts, providers=["CPUExecutionProvider"])
    names = {i.name for i in sess.get_inputs()}
    feed = {k: v for k, v in inputs.items() if k in names}
    ms = interleaved({"pf": lambda: sess.run(None, feed)}, repeats)["pf"]
    frames, points = int(feed["features"].shape[0]), int(feed["points"].shape[0])
    res: dict[str, Any] = {"frames": frames, "points": points, "ms": summarize(ms),
                           "best_ms": float(min(ms))}
    try:
        work = count_work(path, {k: v.shape for k, v in feed.items()}, feed)
    except ImportError:
        res["error"] = "onnx not installed (needed to count the graph's work)"
        return res
    res.update({"gflop": work.flops / 1e9, "gbytes": work.bytes / 1e9, "by_op": work.by_op,
                "uncounted": work.uncounted})
    return res


_TASKS = {"pipeline": _pipeline_task, "roofline": _roofline_task}


def main() -> int:
    task = json.loads(sys.stdin.read())
    result = _TASKS[task["task"]](task)
    sys.stdout.write(json.dumps(result) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
