"""Section 6: the image encoder's achieved GFLOP/s (FLOPs counted from its ONNX graph at the
actual input shape) against this machine's float32 GEMM peak, and point_features on the
roofline: its FLOPs and tensor traffic per point-view sample (counted from its graph on the
first scene's real inputs) against the GEMM peak and the measured copy bandwidth, all in the
same run with the same threads."""

from __future__ import annotations

from typing import Any

from bench.child import run_child
from bench.context import BenchContext
from bench.report import Section

__all__ = ["roofline_section"]


def roofline_section(ctx: BenchContext) -> Section:
    sec = Section("roofline", "6. Distance to the machine's limit")
    n = ctx.sizes.gemm_n
    copy_mib = 64 if ctx.quick else 256
    r = run_child({"task": "roofline", "bundle": str(ctx.bundle), "frames": ctx.sizes.frames,
                   "threads": ctx.threads, "gemm_n": n, "repeats": max(3, ctx.repeats),
                   "scene": str(ctx.scenes[0]), "copy_mib": copy_mib}, ctx.threads)
    sec.method = (
        f"In a fresh process with {ctx.threads} threads for BLAS (OPENBLAS/OMP/MKL_NUM_THREADS) "
        f"and onnxruntime: the GEMM peak is the best of {max(3, ctx.repeats)} float32 "
        f"({n} x {n}) @ ({n} x {n}) products (2 n^3 FLOPs) in numpy and in a one-node "
        "onnxruntime MatMul graph; the encoder's FLOPs are counted from its graph "
        "(Conv / MatMul / Gemm, 2 per multiply-accumulate, shapes from "
        "onnx.shape_inference at the actual input) and divided by its p50 time on random "
        "images of the network size. The bandwidth is the best of the same number of numpy "
        f"copies of {copy_mib} MiB (read + write). point_features runs alone on the inputs "
        "recorded from one pipeline run on the first scene; its FLOPs and bytes are counted "
        "from its graph at those shapes (bench.flops.count_work: every node's tensors "
        "read and written once, nothing fused, no cache reuse, so the bytes are an upper "
        "estimate of the traffic) and divided by frames x points, the samples the graph "
        "takes; its bound is max(FLOPs / GEMM peak, bytes / bandwidth), and its share of the "
        "machine's limit is that bound over its p50 time.")
    if "error" in r:
        sec.missing.append(r["error"])
        return sec
    sec.data["result"] = r
    peaks: dict[str, float] = {}
    for lib in ("numpy", "onnxruntime"):
        g = r.get(lib, {})
        if "error" in g:
            sec.missing.append(f"{lib} GEMM: {g['error']}")
            continue
        peaks[lib] = g["best_gflops"]
        sec.rows.append({"name": f"{lib} float32 GEMM", "inputs": f"{n} x {n} x {n}",
                         "gflops": g["best_gflops"], "median_gflops": g["median_gflops"]})
    enc = r["encoder"]
    w, h = enc["image_size"]
    e_inputs = f"{enc['frames']} frames of {w}x{h}"
    if "error" in enc or not peaks:
        sec.missing.append(enc.get("error", "no GEMM peak measured"))
        return sec
    gflop = float(enc["gflop"])
    achieved = gflop / (enc["ms"]["p50"] / 1e3)
    best = gflop / (enc["best_ms"] / 1e3)
    peak = max(peaks.values())
    row: dict[str, Any] = {"name": "image encoder", "inputs": e_inputs, "gflop": gflop,
                           "ms": enc["ms"]["p50"], "gflops": achieved, "median_gflops": None,
                           "fraction": 100.0 * achieved / peak, "best_gflops": best}
    sec.rows.append(row)
    for rr in sec.rows[:-1]:
        rr["fraction"] = 100.0 * rr["gflops"] / peak
    sec.columns = [("name", "what"), ("gflop", "GFLOP per run"), ("ms", "p50 ms"),
                   ("gflops", "GFLOP/s"), ("median_gflops", "median GFLOP/s (GEMM)"),
                   ("fraction", "% of peak"), ("inputs", "inputs")]
    sec.data.update({"peak_gflops": peak, "encoder_gflops": achieved,
                     "encoder_fraction_of_peak": achieved / peak,
                     "flops_by_op": enc.get("by_op"), "uncounted": enc.get("uncounted")})
    sec.findings.append(
        f"The image encoder does {gflop:.2f} GFLOP for {e_inputs} and reaches "
        f"{achieved:.1f} GFLOP/s, {100 * achieved / peak:.0f}% of the measured peak "
        f"({peak:.1f} GFLOP/s, {max(peaks, key=lambda k: peaks[k])}); best run "
        f"{best:.1f} GFLOP/s.")
    if enc.get("uncounted"):
        sec.missing.append(f"nodes whose shapes inference could not give (not counted): "
                           f"{enc['uncounted']}")
    _point_features_rows(sec, r, peak)
    return sec


def _point_features_rows(sec: Section, r: dict[str, Any], peak: float) -> None:
    """The copy bandwidth's row and point_features' row, findings and data."""
    bw = r.get("bandwidth", {})
    if "best_gbps" not in bw:
        sec.missing.append(f"copy bandwidth: {bw.get('error', 'not measured')}")
        return
    gbps = float(bw["best_gbps"])
    sec.rows.append({"name": "numpy float32 copy", "inputs": f"{bw['bytes'] / 2**20:.0f} MiB",
                     "gbps": gbps, "median_gbps": bw["median_gbps"]})
    pf = r.get("point_features")
    if not pf or "gflop" not in pf:
        sec.missing.append(f"point_features: {(pf or {}).get('error', 'not measured')}")
        return
    samples = pf["frames"] * pf["points"]
    ms = float(pf["ms"]["p50"])
    compute_ms = pf["gflop"] / peak * 1e3
    memory_ms = pf["gbytes"] / gbps * 1e3
    bound_ms = max(compute_ms, memory_ms)
    grid = (pf.get("by_op") or {}).get("GridSample", [0, 0])
    row: dict[str, Any] = {
        "name": "point_features", "inputs": f"{pf['frames']} frames x {pf['points']:,} points "
        f"= {samples:,} samples", "gflop": pf["gflop"], "gbytes": pf["gbytes"], "ms": ms,
        "gflops": pf["gflop"] / (ms / 1e3), "gbps": pf["gbytes"] / (ms / 1e3),
        "flop_per_sample": pf["gflop"] * 1e9 / samples,
        "bytes_per_sample": pf["gbytes"] * 1e9 / samples, "bound_ms": bound_ms,
        "fraction": 100.0 * bound_ms / ms}
    sec.rows.append(row)
    sec.columns = [("name", "what"), ("gflop", "GFLOP per run"), ("gbytes", "GB per run"),
                   ("ms", "p50 ms"), ("gflops", "GFLOP/s"), ("median_gflops",
                   "median GFLOP/s (GEMM)"), ("gbps", "GB/s"), ("median_gbps",
                   "median GB/s (copy)"), ("flop_per_sample", "FLOP / sample"),
                   ("bytes_per_sample", "bytes / sample"), ("bound_ms", "bound ms"),
                   ("fraction", "% of the limit"), ("inputs", "inputs")]
    sec.data.update({
        "bandwidth_gbps": gbps, "point_features_fraction_of_limit": bound_ms / ms,
        "point_features_flop_per_sample": row["flop_per_sample"],
        "point_features_bytes_per_sample": row["bytes_per_sample"],
        "point_features_bound": "memory" if memory_ms >= compute_ms else "compute",
        "point_features_by_op": pf.get("by_op"), "point_features_uncounted": pf.get("uncounted")})
    by_op = sorted((pf.get("by_op") or {}).items(), key=lambda kv: -kv[1][1])[:3]
    sec.findings.append(
        f"point_features takes {row['flop_per_sample']:.0f} FLOP and moves "
        f"{row['bytes_per_sample']:.0f} bytes per point-view sample ({samples:,} samples"
        + (f"; GridSample alone {grid[0] / samples:.0f} FLOP / {grid[1] / samples:.0f} bytes"
           if grid[1] else "") + "); "
        f"{memory_ms:.0f} ms at the copy bandwidth ({gbps:.1f} GB/s) against "
        f"{compute_ms:.0f} ms at the GEMM peak, so it is "
        f"{sec.data['point_features_bound']}-bound, and its p50 of {ms:.0f} ms is "
        f"{100.0 * bound_ms / ms:.0f}% of that limit. Most traffic: "
        + ", ".join(f"{k} {v[1] / 1e9:.2f} GB" for k, v in by_op) + ".")
    if pf.get("uncounted"):
        sec.missing.append(f"point_features nodes without shapes (not counted): "
                           f"{pf['uncounted']}")
