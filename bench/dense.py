"""Section 3: scattered points against the dense grid (the paper's central claim). Peak memory
and time of feature aggregation (the point_features stage) and of the whole pipeline for PS at
0.04 m, GS at 0.16 m and GS at 0.04 m, each measured in a fresh process, beside the AP of
the ablation table (``BenchContext.ablation``)."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np

from bench.child import run_child
from bench.context import BenchContext
from bench.plots import PLOTS_MISSING, bar_chart
from bench.report import Section
from runtime.ablations import ABLATIONS

__all__ = ["CONFIGS", "ablation_ap", "dense_section", "extrapolate", "linear_fit"]

GS_004: dict[str, Any] = {**ABLATIONS["gs"], "grid_spacing": 0.04, "voxel_size": 0.04}
CONFIGS: dict[str, tuple[dict[str, Any], str | None]] = {
    "PS 0.04 m": ({}, "ps"),
    "GS 0.16 m": (dict(ABLATIONS["gs"]), "gs"),
    "GS 0.04 m": (GS_004, None),
}
"""Row name: (glue overrides of the shipped bundle, ablation row name or None). GS uses the
GS ablation's glue (no surface filter, 8192 proposals, voxels at the grid spacing)."""


def linear_fit(x: list[float], y: list[float]) -> tuple[float, float]:
    """Least-squares (intercept, slope) of y = a + b x; through the origin for one point."""
    if len(x) == 1:
        return 0.0, y[0] / x[0]
    b, a = np.polyfit(np.asarray(x, float), np.asarray(y, float), 1)
    return float(a), float(b)


def extrapolate(x: list[float], y: list[float], at: float) -> float:
    """The linear fit of y over x evaluated at ``at``, never below y at the largest x (a
    noisy fit must not predict less than was measured on a smaller input)."""
    a, b = linear_fit(x, y)
    return max(a + b * at, y[int(np.argmax(x))])


def ablation_ap(path: Path) -> tuple[dict[str, dict[str, float]], str | None]:
    """{ablation row: {"ap25", "ap50"}} from an ablation table (``scripts/ablation_table.py``'s
    JSON), and why not where missing."""
    if not path.is_file():
        return {}, (f"{path} not found: the ablation runs (paper Table 3) have not been "
                    "recorded yet, so no AP stands beside these rows")
    try:
        doc = json.loads(path.read_text())
        rows = doc["rows"]
        out = {name: {"ap25": float(r["metrics"]["mean"]["ap@0.25"]),
                      "ap50": float(r["metrics"]["mean"]["ap@0.5"])} for name, r in rows.items()}
    except (ValueError, KeyError, TypeError) as e:
        return {}, f"{path} is not the expected {{'rows': {{name: {{'metrics': ...}}}}}}: {e!r}"
    return out, None


def ablation_budget(path: Path) -> str:
    """How the table's rows were trained, in words: one step count for all, or each its own
    (``scripts/ablation_table.py`` writes ``detect_steps`` null for an equal-time table)."""
    try:
        steps = json.loads(path.read_text()).get("detect_steps")
    except (OSError, ValueError, AttributeError):
        return "budget unknown"
    if steps is None:
        return "each row its own detection steps, at one equal detection-stage time"
    return f"{steps} detection steps per row"


def _shown(path: Path) -> str:
    """``path`` relative to the repository where it lies inside it."""
    root = Path(__file__).resolve().parents[1]
    try:
        return str(path.resolve().relative_to(root))
    except ValueError:
        return str(path)


def _task(ctx: BenchContext, glue: dict[str, Any], crop: int | None = None) -> dict[str, Any]:
    return {"task": "pipeline", "bundle": str(ctx.bundle), "scene": str(ctx.scenes[0]),
            "frames": ctx.sizes.frames, "threads": ctx.threads, "repeats": ctx.repeats,
            "warmup": ctx.warmup, "glue": glue, "crop_points": crop}


def _row(name: str, r: dict[str, Any], ap: dict[str, float] | None, how: str) -> dict[str, Any]:
    w, h = r["image_size"]
    pf = r["steps"]["point_features"]
    return {"name": name, "how": how,
            "inputs": f"{r['frames']} frames of {w}x{h}, {r['points']:,} points, "
                      f"{r['voxels']:,} voxels",
            "points": r["points"], "voxels": r["voxels"],
            "pf_ms": pf["ms"]["p50"], "pf_peak_mib": pf["peak_mib"],
            "pipeline_ms": r["total_ms"]["p50"], "pipeline_peak_mib": r["peak_mib"],
            "ap25": None if ap is None else ap["ap25"], "ap50": None if ap is None else ap["ap50"]}


def dense_section(ctx: BenchContext) -> Section:
    sec = Section("dense", "3. Scattered points vs dense grid")
    aps, why = ablation_ap(ctx.ablation)
    if why:
        sec.missing.append(why)
        sec.data["ap_missing"] = why
    results: dict[str, Any] = {}
    for name, (glue, ab) in CONFIGS.items():
        ap = aps.get(ab) if ab else None
        if name != "GS 0.04 m":
            r = run_child(_task(ctx, glue), ctx.threads)
            results[name] = r
            if "error" in r:
                sec.missing.append(f"{name}: {r['error']}")
                continue
            sec.rows.append(_row(name, r, ap, "measured"))
            continue
        crops = []
        for n in ctx.sizes.grid_crops:
            r = run_child(_task(ctx, glue, n), ctx.threads)
            if "error" in r:
                sec.missing.append(f"{name} crop of {n:,} points: {r['error']}")
                continue
            crops.append(r)
            sec.rows.append(_row(f"{name} crop", r, None, "measured (centred crop of the grid)"))
        results[name] = crops
        if not crops:
            continue
        full = int(crops[0]["grid_cells"])
        pts = [float(c["points"]) for c in crops]
        est: dict[str, Any] = {"name": name, "how": f"extrapolated linearly from {len(crops)} "
                               "crop(s), step by step (least squares in points)",
                               "points": full, "voxels": full, "ap25": None, "ap50": None}
        w, h = crops[0]["image_size"]
        est["inputs"] = (f"{crops[0]['frames']} frames of {w}x{h}, {full:,} grid points (whole "
                         f"grid, too large to run), {full:,} voxels")
        steps = list(crops[0]["steps"])
        step_ms = {s: extrapolate(pts, [c["steps"][s]["ms"]["p50"] for c in crops], full)
                   for s in steps}
        step_top = {s: extrapolate(pts, [c["steps"][s]["top_mib"] for c in crops], full)
                    for s in steps}
        est["pf_ms"] = step_ms["point_features"]
        est["pf_peak_mib"] = extrapolate(
            pts, [c["steps"]["point_features"]["peak_mib"] for c in crops], full)
        est["pipeline_ms"] = sum(step_ms.values())
        est["pipeline_peak_mib"] = max(*step_top.values(), est["pf_peak_mib"])
        est["extrapolated_steps_ms"] = step_ms
        est["extrapolated_steps_top_mib"] = step_top
        sec.rows.append(est)
        sec.findings.append(
            f"GS at 0.04 m: the whole grid over the scene's bounds has {full:,} points; it is "
            f"measured on centred crops of {', '.join(f'{int(p):,}' for p in pts)} points and "
            "extrapolated step by step (hatched in the plot): point_features holds every "
            "point's samples from every frame, so its time and memory grow in proportion to "
            "points. No model was trained on a 0.04 m grid (it is not in the ablation), so "
            "this row has no AP.")
    sec.data["results"] = results
    sec.columns = [("name", "configuration"), ("how", "how"), ("pf_ms", "point_features p50 ms"),
                   ("pf_peak_mib", "point_features peak MiB"), ("pipeline_ms", "pipeline p50 ms"),
                   ("pipeline_peak_mib", "pipeline peak MiB"), ("ap25", "AP@0.25"),
                   ("ap50", "AP@0.5"), ("inputs", "inputs")]
    sec.method = (
        f"Each configuration runs in a fresh process on {ctx.scenes[0].name} ({ctx.sizes.frames} "
        "keyframes): the shipped bundle's graphs (they take any number of points), fed the "
        "scattered points (PS) or the dense grid of `runtime/grid.py` at the stated spacing (GS, "
        "with the GS ablation's glue: no surface filter, voxels at the grid spacing, 8192 "
        "proposals). Peak memory: the resident high-water mark during the run minus the "
        "resident memory after loading the bundle and the scene (onnxruntime arena off, large "
        "blocks returned to the system, after one warm-up run; see docs/BENCH.md); time: p50 of "
        f"{ctx.repeats} runs after the measured one. AP: the mean over classes of the "
        f"ablation's models ({_shown(ctx.ablation)}, {ablation_budget(ctx.ablation)}), trained "
        "for each configuration; the timing rows run the shipped PS weights, which cost the "
        "same per point.")
    ps = next((r for r in sec.rows if r["name"] == "PS 0.04 m"), None)
    gs = next((r for r in sec.rows if r["name"] == "GS 0.16 m"), None)
    if ps and gs:
        sec.findings.append(
            f"PS at 0.04 m keeps {ps['points']:,} points and peaks at "
            f"{ps['pipeline_peak_mib']:.0f} MiB; GS at 0.16 m has {gs['points']:,} points and "
            f"peaks at {gs['pipeline_peak_mib']:.0f} MiB "
            f"({gs['pipeline_peak_mib'] / max(ps['pipeline_peak_mib'], 1e-9):.2f}x).")
    try:
        rows = [r for r in sec.rows if not r["name"].endswith("crop")]
        labels = [r["name"] for r in rows]
        hatch = [r["how"].startswith("extrapolated") for r in rows]
        sec.plots.append(bar_chart(
            ctx.out / "dense_memory.png", labels,
            {"point_features": [r["pf_peak_mib"] for r in rows],
             "whole pipeline": [r["pipeline_peak_mib"] for r in rows]},
            title="peak memory over baseline (hatched: extrapolated)", ylabel="MiB", log=True,
            hatched=hatch))
        sec.plots.append(bar_chart(
            ctx.out / "dense_time.png", labels,
            {"point_features": [r["pf_ms"] for r in rows],
             "whole pipeline": [r["pipeline_ms"] for r in rows]},
            title="p50 time (hatched: extrapolated)", ylabel="ms", log=True, hatched=hatch))
    except ImportError:
        sec.missing.append(PLOTS_MISSING)
    return sec
