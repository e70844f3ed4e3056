"""The benchmark's results as report.md and report.json, its plots, and the targets of issues 7
and 13 (each met, not met, or not measured with the reason)."""

from __future__ import annotations

import json
import math
from collections.abc import Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

__all__ = ["Section", "Target", "evaluate_targets", "write_report"]


@dataclass
class Section:
    """One section of the report.

    key: short name (also the ``--sections`` name); title; method: one paragraph on how it was
    measured; columns: (row key, header) of the table in order; rows: one dict per row, each
    with an ``inputs`` string naming what it ran on (frames, image size, points, voxels);
    findings: statements computed from the data; missing: what could not be measured and
    why; plots: PNG file names beside the report; data: anything else worth keeping in JSON.
    """

    key: str
    title: str
    method: str = ""
    columns: list[tuple[str, str]] = field(default_factory=list)
    rows: list[dict[str, Any]] = field(default_factory=list)
    findings: list[str] = field(default_factory=list)
    missing: list[str] = field(default_factory=list)
    plots: list[str] = field(default_factory=list)
    data: dict[str, Any] = field(default_factory=dict)


@dataclass
class Target:
    """A target of issue 7: ``status`` is "met", "not met" or "not measured"; ``measured``
    states the measurement (or why there is none)."""

    name: str
    goal: str
    status: str
    measured: str
    value: float | None = None
    threshold: float | None = None


def _fmt(v: Any) -> str:
    if v is None:
        return "—"
    if isinstance(v, bool):
        return "yes" if v else "no"
    if isinstance(v, float):
        if not math.isfinite(v):
            return "—"
        a = abs(v)
        if a >= 100:
            return f"{v:,.0f}"
        if a >= 10:
            return f"{v:.1f}"
        if a >= 0.01 or a == 0:
            return f"{v:.2f}"
        return f"{v:.2g}"
    if isinstance(v, int):
        return f"{v:,}"
    return str(v).replace("|", "\\|")


def _table(columns: Sequence[tuple[str, str]], rows: Sequence[dict[str, Any]]) -> list[str]:
    lines = ["| " + " | ".join(h for _, h in columns) + " |",
             "| " + " | ".join("---" for _ in columns) + " |"]
    for r in rows:
        lines.append("| " + " | ".join(_fmt(r.get(k)) for k, _ in columns) + " |")
    return lines


def _row_value(sections: dict[str, Section], key: str, name: str, col: str) -> Any:
    sec = sections.get(key)
    if sec is None:
        return None
    for r in sec.rows:
        if r.get("name") == name:
            return r.get(col)
    return None


def evaluate_targets(sections: dict[str, Section]) -> list[Target]:
    """The five targets of issue 7 and those of issue 13 that the sections measure."""
    out: list[Target] = []

    def ratio_target(name: str, goal: str, value: float | None, threshold: float,
                     higher_is_better: bool, measured: str, why_missing: str) -> Target:
        if value is None or not math.isfinite(value):
            return Target(name, goal, "not measured", why_missing, None, threshold)
        met = value >= threshold if higher_is_better else value <= threshold
        return Target(name, goal, "met" if met else "not met", measured, float(value), threshold)

    back = sections.get("backends")
    speedup = _row_value(sections, "backends", "end to end", "ratio")
    out.append(ratio_target(
        "onnxruntime vs eager", "onnxruntime >= 1.5x faster than PyTorch eager end to end",
        speedup, 1.5, True,
        f"eager p50 / onnxruntime p50 = {_fmt(speedup)}x",
        _why_missing(back, "backends")))

    stages = sections.get("stages")
    share = stages.data.get("glue_share_p50") if stages else None
    frames = stages.data.get("frames") if stages else None
    steps_share = stages.data.get("glue_steps_share_p50") if stages else None
    out.append(ratio_target(
        "glue share", "glue <= 15% of end-to-end time at 50 frames (issue 13; issue 7 asked 20%)",
        None if share is None else 100.0 * share, 15.0, False,
        f"glue (everything outside the four ONNX stages, keyframes and resizing included) = "
        f"{_fmt(None if share is None else 100.0 * share)}% of the total at {frames} frames"
        + (f"; the glue steps between the stages alone: {_fmt(100.0 * steps_share)}%"
           if steps_share is not None else "")
        + _frames_caveat(frames),
        "section 'stages' not run"))

    dense = sections.get("dense")
    ps_mem = _row_value(sections, "dense", "PS 0.04 m", "pipeline_peak_mib")
    gs_mem = _row_value(sections, "dense", "GS 0.16 m", "pipeline_peak_mib")
    ps_ap = _row_value(sections, "dense", "PS 0.04 m", "ap25")
    gs_ap = _row_value(sections, "dense", "GS 0.16 m", "ap25")
    goal = "PS at 0.04 m: less peak memory than GS at 0.16 m, and higher AP"
    if ps_mem is None or gs_mem is None:
        out.append(Target("points vs grid", goal, "not measured",
                          "; ".join(dense.missing) if dense else "section 'dense' not run"))
    else:
        mem_ok = ps_mem < gs_mem
        text = f"peak memory PS {_fmt(ps_mem)} MiB vs GS {_fmt(gs_mem)} MiB"
        if ps_ap is None or gs_ap is None:
            out.append(Target("points vs grid", goal, "not measured" if mem_ok else "not met",
                              text + " (memory " + ("met" if mem_ok else "not met")
                              + "); AP: " + (dense.data.get("ap_missing", "not available")
                                             if dense else "not available"),
                              ps_mem / gs_mem, 1.0))
        else:
            ap_ok = ps_ap > gs_ap
            out.append(Target("points vs grid", goal, "met" if mem_ok and ap_ok else "not met",
                              text + f"; AP@0.25 PS {_fmt(ps_ap)} vs GS {_fmt(gs_ap)}",
                              ps_mem / gs_mem, 1.0))

    roof = sections.get("roofline")
    frac = roof.data.get("encoder_fraction_of_peak") if roof else None
    out.append(ratio_target(
        "encoder vs GEMM peak", "image encoder at >= 40% of the measured GEMM peak",
        None if frac is None else 100.0 * frac, 40.0, True,
        f"{_fmt(None if frac is None else 100.0 * frac)}% of the peak "
        f"({_fmt(roof.data.get('encoder_gflops') if roof else None)} of "
        f"{_fmt(roof.data.get('peak_gflops') if roof else None)} GFLOP/s)",
        _why_missing(roof, "roofline")))

    pf_share = roof.data.get("point_features_fraction_of_limit") if roof else None
    goal = ("point_features on the roofline: FLOPs and bytes per point-view sample and its "
            "share of the machine's limit in the report")
    if pf_share is None:
        out.append(Target("point_features roofline", goal, "not measured",
                          _why_missing(roof, "roofline")))
    else:
        assert roof is not None  # for the type checker
        out.append(Target(
            "point_features roofline", goal, "met",
            f"{_fmt(roof.data['point_features_flop_per_sample'])} FLOP and "
            f"{_fmt(roof.data['point_features_bytes_per_sample'])} bytes per sample, "
            f"{roof.data['point_features_bound']}-bound, p50 at {_fmt(100.0 * pf_share)}% "
            "of the limit", 100.0 * pf_share, None))

    svc = sections.get("service")
    over = svc.data.get("overhead_fraction") if svc else None
    sframes = svc.data.get("frames") if svc else None
    out.append(ratio_target(
        "HTTP overhead", "HTTP overhead <= 10% of the SDK's latency for a 50-frame request",
        None if over is None else 100.0 * over, 10.0, False,
        f"POST /detect p50 is {_fmt(None if over is None else 100.0 * over)}% over "
        f"Detector.detect p50 at {sframes} frames"
        + _frames_caveat(sframes),
        _why_missing(svc, "service")))

    # issue 13's targets of the point_features stage, the latency, the glue, the meshes and
    # the service's memory
    pf_ratio = _row_value(sections, "backends", "point_features", "ratio")
    out.append(ratio_target(
        "point_features vs eager", "onnxruntime >= 1.5x faster than PyTorch eager on the "
        "point_features stage", pf_ratio, 1.5, True,
        f"eager p50 / onnxruntime p50 = {_fmt(pf_ratio)}x on the same recorded inputs",
        _why_missing(back, "backends")))
    total_ms = _row_value(sections, "stages", "total", "p50_ms")
    out.append(ratio_target(
        "detect p50", "Detector.detect p50 <= 0.5 s at 50 frames",
        None if total_ms is None else total_ms / 1e3, 0.5, False,
        f"Detector.detect p50 = {_fmt(None if total_ms is None else total_ms / 1e3)} s "
        "(the stage breakdown's total)" + _frames_caveat(frames), "section 'stages' not run"))
    nms_ms = _row_value(sections, "stages", "select_detections", "p50_ms")
    out.append(ratio_target(
        "select_detections", "select_detections (scores, NMS) <= 15 ms p50 at 50 frames",
        nms_ms, 15.0, False, f"select_detections p50 = {_fmt(nms_ms)} ms"
        + _frames_caveat(frames), "section 'stages' not run"))
    mesh_ms = _row_value(sections, "stages", "meshes", "p50_ms")
    mesh = stages.data.get("meshes", {}) if stages else {}
    out.append(ratio_target(
        "meshes", "meshes of all detections of a scene <= 1.5 s (F-score within 1 point: "
        "`scatterdet eval --recon`, not measured here)",
        None if mesh_ms is None else mesh_ms / 1e3, 1.5, False,
        f"{_fmt(None if mesh_ms is None else mesh_ms / 1e3)} s p50 for "
        f"{(mesh.get('detections') or ['?'])[0]} detections on a {mesh.get('grid')}^3 grid"
        + (" (--quick: only detections scoring >= 0.3)" if mesh.get("score_threshold") else ""),
        "; ".join(m for m in stages.missing if m.startswith("meshes")) if stages
        else "section 'stages' not run"))
    load = svc.data.get("memory_load") if svc else None
    goal = "resident memory of `scatterdet serve` under load <= 600 MiB and flat across bursts"
    if not load or load.get("met") is None:
        out.append(Target("service memory", goal, "not measured",
                          load["measured"] if load else _why_missing(svc, "service")))
    else:
        out.append(Target("service memory", goal, "met" if load["met"] else "not met",
                          load["measured"], max(load["after_burst_mib"]), 600.0))
    return out


def _why_missing(sec: Any, key: str) -> str:
    """What a target without a measurement says: its section's missing notes, or that the
    section did not run."""
    return "; ".join(sec.missing) if sec and sec.missing else f"section '{key}' not run"


def _frames_caveat(frames: Any) -> str:
    return "" if frames == 50 else " (not 50 frames: a --quick or --frames run)"


def _clean(obj: Any) -> Any:
    """JSON-safe: non-finite floats to None, tuples to lists, recursively."""
    if isinstance(obj, float):
        return obj if math.isfinite(obj) else None
    if isinstance(obj, dict):
        return {str(k): _clean(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_clean(v) for v in obj]
    return obj


def write_report(out: Path, machine: dict[str, Any], settings: dict[str, Any],
                 sections: dict[str, Section], targets: list[Target],
                 elapsed_s: float) -> tuple[Path, Path]:
    """Write report.json and report.md into ``out``; returns their paths."""
    out.mkdir(parents=True, exist_ok=True)
    doc = {"machine": machine, "settings": settings, "elapsed_s": elapsed_s,
           "targets": [asdict(t) for t in targets],
           "sections": {k: asdict(s) for k, s in sections.items()}}
    jpath = out / "report.json"
    jpath.write_text(json.dumps(_clean(doc), indent=1, default=str, allow_nan=False) + "\n")

    v = machine.get("versions", {})
    lines = ["# ScatterDet benchmark", "",
             f"Machine: {machine.get('cpu')}, {machine.get('physical_cores')} physical / "
             f"{machine.get('logical_cores')} logical cores, {machine.get('memory_gib')} GiB; "
             f"{settings.get('threads')} threads for onnxruntime, PyTorch and BLAS; load average "
             f"{machine.get('load_average_1m_at_start')} when the run began.", "",
             f"Versions: onnxruntime {v.get('onnxruntime')}, torch {v.get('torch')}, numpy "
             f"{v.get('numpy')}, scipy {v.get('scipy')}, fpsample {v.get('fpsample')}, onnx "
             f"{v.get('onnx')}; Python {machine.get('python')} on {machine.get('platform')}.", "",
             f"Run: `{settings.get('command')}` — bundle `{settings.get('bundle')}`, "
             f"{settings.get('repeats')} repeats, {elapsed_s:.0f} s"
             + (" (**--quick: small inputs, proves the command works; not figures to quote**)"
                if settings.get("quick") else "") + ".", "",
             "## Targets", ""]
    lines += _table([("name", "target"), ("goal", "goal"), ("status", "status"),
                     ("measured", "measurement")], [asdict(t) for t in targets])
    missing = [(s.title, m) for s in sections.values() for m in s.missing]
    lines += ["", "## What is missing", ""]
    lines += [f"- {title}: {m}" for title, m in missing] or ["- nothing: every section ran."]
    for s in sections.values():
        lines += ["", f"## {s.title}", ""]
        if s.method:
            lines += [s.method, ""]
        if s.rows:
            lines += _table(s.columns, s.rows)
            lines.append("")
        for f in s.findings:
            lines.append(f"- {f}")
        for m in s.missing:
            lines.append(f"- **missing:** {m}")
        for p in s.plots:
            lines += ["", f"![{s.title}]({p})"]
    mpath = out / "report.md"
    mpath.write_text("\n".join(lines) + "\n")
    return jpath, mpath
