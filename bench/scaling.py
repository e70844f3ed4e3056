"""Section 4: time and peak memory of every step against the number of keyframes, each count
in a fresh process, and which steps grow linearly and which level off (dedup and P_max cap
the points)."""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from bench.child import run_child
from bench.context import BenchContext
from bench.plots import PLOTS_MISSING, line_chart
from bench.report import Section

__all__ = ["classify_growth", "loglog_slope", "scaling_section"]

LINEAR = 0.75
"""A step whose time grows with frames^b, b >= LINEAR over the upper half, "grows linearly"."""
LEVELS_OFF = 0.35
"""b <= LEVELS_OFF over the upper half: "levels off"."""


def loglog_slope(x: list[float], y: list[float]) -> float:
    """Least-squares slope b of log y = a + b log x (nan with fewer than two positive pairs)."""
    pairs = [(math.log(a), math.log(b)) for a, b in zip(x, y) if a > 0 and b > 0]
    if len(pairs) < 2:
        return float("nan")
    xs, ys = np.array(pairs).T
    if np.ptp(xs) == 0:
        return float("nan")
    return float(np.polyfit(xs, ys, 1)[0])


def classify_growth(slope: float) -> str:
    if not math.isfinite(slope):
        return "too few points"
    if slope >= LINEAR:
        return "grows linearly"
    if slope <= LEVELS_OFF:
        return "levels off"
    return "grows sub-linearly"


def scaling_section(ctx: BenchContext) -> Section:
    sec = Section("scaling", "4. Scaling with frames")
    results: list[dict[str, Any]] = []
    for n in ctx.sizes.frames_list:
        r = run_child({"task": "pipeline", "bundle": str(ctx.bundle),
                       "scene": str(ctx.scaling_scene), "frames": n, "threads": ctx.threads,
                       "repeats": ctx.repeats, "warmup": ctx.warmup}, ctx.threads)
        if "error" in r:
            sec.missing.append(f"{n} frames: {r['error']}")
            continue
        r["asked_frames"] = n
        results.append(r)
    sec.data["results"] = results
    if not results:
        return sec
    steps = [s for s in results[0]["steps"]]
    frames = [float(r["frames"]) for r in results]
    for r in results:
        w, h = r["image_size"]
        row: dict[str, Any] = {
            "name": f"{r['frames']} frames",
            "inputs": f"{r['frames']} frames of {w}x{h}, {r['points']:,} points, "
                      f"{r['voxels']:,} voxels",
            "points": r["points"], "voxels": r["voxels"], "total_ms": r["total_ms"]["p50"],
            "peak_mib": r["peak_mib"]}
        for s in steps:
            row[f"{s}_ms"] = r["steps"][s]["ms"]["p50"]
            row[f"{s}_mib"] = r["steps"][s]["peak_mib"]
        sec.rows.append(row)
    sec.columns = ([("name", "keyframes"), ("points", "points"), ("voxels", "voxels")]
                   + [(f"{s}_ms", f"{s} ms") for s in steps]
                   + [("total_ms", "total ms"), ("peak_mib", "peak MiB")])
    upper = max(2, math.ceil(len(results) / 2))
    growth: dict[str, dict[str, Any]] = {}
    for s in [*steps, "points"]:
        ys = ([float(r["points"]) for r in results] if s == "points"
              else [float(r["steps"][s]["ms"]["p50"]) for r in results])
        all_b = loglog_slope(frames, ys)
        up_b = loglog_slope(frames[-upper:], ys[-upper:])
        mem_b = (float("nan") if s == "points" else
                 loglog_slope(frames[-upper:], [float(r["steps"][s]["peak_mib"])
                                                for r in results[-upper:]]))
        growth[s] = {"slope_all": all_b, "slope_upper": up_b, "memory_slope_upper": mem_b,
                     "verdict": classify_growth(up_b)}
    sec.data["growth"] = growth
    lo, hi = int(frames[-upper]), int(frames[-1])
    for verdict in ("grows linearly", "grows sub-linearly", "levels off"):
        names = [s for s, g in growth.items() if g["verdict"] == verdict]
        if names:
            sec.findings.append(
                f"{verdict.capitalize()} from {lo} to {hi} frames (time ~ frames^b, b fitted "
                "in log-log): " + ", ".join(f"{s} (b = {growth[s]['slope_upper']:.2f})"
                                            for s in names) + ".")
    mem = {s: g["memory_slope_upper"] for s, g in growth.items()
           if s != "points" and math.isfinite(g["memory_slope_upper"])}
    if mem:
        sec.findings.append(
            f"Peak memory from {lo} to {hi} frames (MiB ~ frames^b): "
            + ", ".join(f"{s} b = {b:.2f} ({classify_growth(b)})" for s, b in mem.items())
            + f"; whole pipeline b = "
            f"{loglog_slope(frames[-upper:], [r['peak_mib'] for r in results[-upper:]]):.2f}.")
    counts = ", ".join(f"{int(r['points']):,}" for r in results)
    sec.findings.append(
        f"Points: {counts} at {', '.join(str(int(f)) for f in frames)} frames — KNN dedup "
        "drops what earlier frames already cover and P_max caps the rest, so the steps "
        "after scattering follow the points, not the frames.")
    sec.method = (
        f"The pipeline on {ctx.scaling_scene.name} with "
        f"{', '.join(map(str, ctx.sizes.frames_list))} keyframes, each count in a fresh "
        "process (as section 3: peak memory per step over "
        f"the resident memory when the step began; time p50 of {ctx.repeats} runs). Growth "
        f"b: least-squares slope of log time against log frames over the {upper} largest "
        f"counts; b >= {LINEAR} grows linearly, b <= {LEVELS_OFF} levels off.")
    try:
        sec.plots.append(line_chart(
            ctx.out / "scaling_time.png", frames,
            {s: [r["steps"][s]["ms"]["p50"] for r in results] for s in steps}
            | {"total": [r["total_ms"]["p50"] for r in results]},
            title="p50 time per step against keyframes", xlabel="keyframes", ylabel="ms"))
        sec.plots.append(line_chart(
            ctx.out / "scaling_memory.png", frames,
            {s: [r["steps"][s]["peak_mib"] for r in results] for s in steps}
            | {"whole pipeline": [r["peak_mib"] for r in results]},
            title="peak memory per step against keyframes", xlabel="keyframes", ylabel="MiB"))
    except ImportError:
        sec.missing.append(PLOTS_MISSING)
    return sec
