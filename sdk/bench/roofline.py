"""Section 6: the image encoder's achieved GFLOP/s (FLOPs counted from its ONNX graph at the
actual input shape) against this machine's float32 GEMM peak, measured in the same run with
the same threads."""

from __future__ import annotations

from typing import Any

from sdk.bench.child import run_child
from sdk.bench.context import BenchContext
from sdk.bench.report import Section

__all__ = ["roofline_section"]


def roofline_section(ctx: BenchContext) -> Section:
    sec = Section("roofline", "6. Distance to the machine's limit")
    n = ctx.sizes.gemm_n
    r = run_child({"task": "roofline", "bundle": str(ctx.bundle), "frames": ctx.sizes.frames,
                   "threads": ctx.threads, "gemm_n": n, "repeats": max(3, ctx.repeats)},
                  ctx.threads)
    sec.method = (
        f"In a fresh process with {ctx.threads} threads for BLAS (OPENBLAS/OMP/MKL_NUM_THREADS) "
        f"and onnxruntime: the GEMM peak is the best of {max(3, ctx.repeats)} float32 "
        f"({n} x {n}) @ ({n} x {n}) products (2 n^3 FLOPs) in numpy and in a one-node "
        "onnxruntime MatMul graph; the encoder's FLOPs are counted from its graph "
        "(Conv / MatMul / Gemm, 2 per multiply-accumulate, shapes from "
        "onnx.shape_inference at the actual input) and divided by its p50 time on random "
        "images of the network size.")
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
    return sec
