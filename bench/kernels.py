"""Section 5: the glue kernels against their plain references (``runtime/reference.py``) and
the best library alternative installed, on one scene's real inputs, as ratios."""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from typing import Any

import fpsample
import numpy as np
from scipy.spatial import cKDTree

from bench.context import BenchContext
from bench.measure import interleaved, summarize
from bench.plots import PLOTS_MISSING, bar_chart
from bench.report import Section
from bench.stages import record_stage_inputs
from runtime.glue import feature_boxes, select_detections
from runtime.nms import rotated_nms_3d
from runtime.pipeline import Pipeline
from runtime.reference import (
    dedup_reference,
    fit_boxes_reference,
    fps_reference,
    nms_blocked_reference,
    nms_reference,
    visible_views_reference,
    voxel_maps_reference,
)
from runtime.refine import (
    RefineParams,
    fit_boxes,
    match_views,
    pad_frame_boxes,
    project_rects,
    regulariser,
)
from runtime.sampling import (
    _ball_query_tree,
    _knn_tree,
    _ranked_neighbours,
    as_points,
    ball_query,
    farthest_point_sampling,
    knn_graph,
)
from runtime.scatter import scatter_points
from runtime.scene import scale_intrinsics
from runtime.visibility import visible_views
from runtime.voxelize import NEIGHBOUR_OFFSETS, build_unet_maps, voxelize
from sdk.detector import Detector

__all__ = ["kernels_section"]


def _dedup_one_tree(depths: np.ndarray, Ks: np.ndarray, poses: np.ndarray,
                    boxes: list[np.ndarray] | None, r: float) -> np.ndarray:
    """The dedup with one scipy cKDTree of all kept points, rebuilt after every frame (the
    straightforward library use that runtime.scatter's tree forest replaces)."""
    from runtime.scatter import scatter_frame

    kept = np.zeros((0, 3), np.float32)
    for f in range(depths.shape[0]):
        pts, _ = scatter_frame(depths[f], Ks[f], poses[f], None if boxes is None else boxes[f], r)
        if kept.shape[0] and pts.shape[0]:
            d, _ = cKDTree(kept).query(pts, k=1, distance_upper_bound=r)
            pts = pts[~(d < r)]
        kept = np.concatenate([kept, pts])
    return kept


def _maps_ckdtree(points: np.ndarray, voxel_size: float, levels: int) -> list[np.ndarray]:
    """Voxelisation by np.unique(axis=0) and every level's neighbour map by cKDTree lookups of
    the 27 offsets (a library stand-in for the sorted-key search of runtime.voxelize)."""
    coords, _ = np.unique(np.floor(points / voxel_size).astype(np.int64), axis=0,
                          return_inverse=True)
    out = []
    for lv in range(levels):
        tree = cKDTree(coords)
        q = (coords[:, None, :] + NEIGHBOUR_OFFSETS[None]).reshape(-1, 3)  # (V * 27, 3)
        _, idx = tree.query(q, k=1, distance_upper_bound=0.5)
        out.append(np.asarray(idx).reshape(-1, 27))
        if lv < levels - 1:
            coords = np.unique(coords >> 1, axis=0)
    return out


def _runtime_maps(points: np.ndarray, voxel_size: float, levels: int) -> Any:
    return build_unet_maps(voxelize(points, voxel_size).coords, levels)


def _row(name: str, inputs: str, fns: dict[str, Callable[[], Any]], repeats: int,
         warmup: int, same: bool | None, ref_repeats: int | None = None) -> dict[str, Any]:
    reps = max(1, repeats)
    times = interleaved({k: v for k, v in fns.items() if k != "reference"}, reps, warmup)
    if "reference" in fns:  # slow: fewer rounds
        times["reference"] = interleaved({"reference": fns["reference"]},
                                         ref_repeats or max(1, min(3, reps)), warmup=0)[
            "reference"]
    s = {k: summarize(v)["p50"] for k, v in times.items()}
    row: dict[str, Any] = {"name": name, "inputs": inputs, "runtime_ms": s["runtime"],
                           "same_output": same}
    for k, v in s.items():
        if k != "runtime":
            row[f"{k}_ms"] = v
            row[f"{k}_ratio"] = v / s["runtime"]
    return row


def _previous_selection(outs: tuple[np.ndarray, ...], glue: Any) -> np.ndarray:
    """select_detections as it was before issue 13 on the proposal outputs (center, size, yaw,
    objectness, class_probs): threshold, sort, the whole blocked NMS, then the first
    max_detections. Returns the kept proposals' indices."""
    center, size, yaw, objectness, class_probs = outs
    labels = class_probs.argmax(axis=1)
    scores = (objectness * class_probs.max(axis=1)).astype(np.float32)
    boxes = np.concatenate([center, size, yaw[:, None]], axis=1).astype(np.float64)
    keep = np.flatnonzero(scores >= glue.score_threshold)
    order = keep[np.argsort(-scores[keep], kind="stable")]
    kept = order[nms_blocked_reference(boxes[order], scores[order], labels[order], glue.nms_iou)]
    return np.asarray(kept[: glue.max_detections])


def _fit_row(det: Detector, net: Any, params: RefineParams, ctx: BenchContext
             ) -> dict[str, Any]:
    """The refinement's Gauss-Newton steps (``runtime.refine.fit_boxes``) on the first
    round's matches of the scene's kept detections, against the numpy reference."""
    glue = det.pipeline.glue
    plain = Pipeline.with_params(dataclasses.replace(glue, refine=None), det.pipeline.num_classes,
                                 det.pipeline.runner)
    kept = plain.run(net.images, net.K_net, net.poses, net.boxes, net.labels).detections
    boxes, labels = kept.boxes, kept.labels
    known = [j for j, b in enumerate(net.boxes) if b is not None]
    w2c = np.linalg.inv(net.poses[known])
    Ks = net.K_net[known]
    fb, fl = pad_frame_boxes([net.boxes[j] for j in known], [net.labels[j] for j in known])
    hulls = params.detection_hulls(labels)  # the bundle's class hulls, or None: the corners
    rects, front = project_rects(boxes, w2c, Ks, hulls)
    targets, edges = match_views(rects, front, labels, fb, fl, glue.image_size, params)
    live = edges.any(axis=2).sum(axis=1) >= params.min_views
    sub, tgt, m = boxes[live], targets[live], edges[live]
    reg = regulariser(params)
    args = (sub, sub, tgt, m, w2c, Ks, reg, params.robust_px, params.steps,
            None if hulls is None else hulls[live])
    same = bool(np.allclose(fit_boxes(*args), fit_boxes_reference(*args), rtol=0, atol=1e-9))
    points = 8 if hulls is None else hulls.shape[1]
    return _row("box fit (refinement)", f"{len(sub)} detections x {len(known)} frames, "
                f"{int(m.sum())} matched edges, {points} hull points, {params.steps} steps",
                {"runtime": lambda: fit_boxes(*args),
                 "reference": lambda: fit_boxes_reference(*args)},
                ctx.repeats, ctx.warmup, same)


def kernels_section(ctx: BenchContext) -> Section:
    sec = Section("kernels", "5. Glue kernels vs references")
    det = Detector(ctx.bundle, threads=ctx.threads)
    glue = det.pipeline.glue
    frames = ctx.sizes.frames
    net = det.prepare(ctx.scenes[0], max_frames=frames, oracle_depth=True)
    assert net.oracle_depth is not None  # asked for above
    s = 1.0 / glue.feature_stride
    intr = np.stack([scale_intrinsics(k, s, s) for k in net.K_net])
    fboxes = feature_boxes(net.boxes, glue)
    depth = net.oracle_depth
    fh, fw = depth.shape[1:]
    r = glue.min_spacing
    rng = np.random.default_rng(0)

    # KNN dedup (scattering included: every variant back-projects the same pixels)
    sp = scatter_points(depth, intr, net.poses, fboxes, r, 10**9, rng)
    ref_pts, _ = dedup_reference(depth, intr, net.poses, fboxes, r)
    inputs = (f"{depth.shape[0]} frames of {fw}x{fh} rendered depth inside 2D boxes, r = {r} m, "
              f"{len(sp.points):,} points kept")
    sec.rows.append(_row("KNN dedup", inputs, {
        "runtime": lambda: scatter_points(depth, intr, net.poses, fboxes, r, 10**9, rng),
        "reference": lambda: dedup_reference(depth, intr, net.poses, fboxes, r),
        "library": lambda: _dedup_one_tree(depth, intr, net.poses, fboxes, r)},
        ctx.repeats, ctx.warmup, bool(np.array_equal(sp.points, ref_pts))))
    sec.rows[-1]["library_name"] = "one cKDTree rebuilt per frame"
    sec.rows[-1]["library_same"] = bool(np.array_equal(
        _dedup_one_tree(depth, intr, net.poses, fboxes, r), sp.points))

    # voxelisation + index maps of the scattered points (P_max applied as at inference)
    drawn = scatter_points(depth, intr, net.poses, fboxes, r, glue.point_budget(fboxes is None),
                           np.random.default_rng(0))
    pts = drawn.points
    levels = glue.unet_levels
    ref = voxel_maps_reference(pts, glue.voxel_size, levels)
    got = _runtime_maps(pts, glue.voxel_size, levels)
    same = all(np.array_equal(a.neighbours, b) for a, b in zip(got.levels, ref.neighbours))
    sec.rows.append(_row(
        "voxelisation + index maps",
        f"{len(pts):,} points, {len(ref.coords[0]):,} voxels at {glue.voxel_size} m, {levels} "
        "levels", {
            "runtime": lambda: _runtime_maps(pts, glue.voxel_size, levels),
            "reference": lambda: voxel_maps_reference(pts, glue.voxel_size, levels),
            "library": lambda: _maps_ckdtree(pts, glue.voxel_size, levels)},
        ctx.repeats, ctx.warmup, same))
    sec.rows[-1]["library_name"] = "np.unique + cKDTree lookups (neighbours only)"
    sec.rows[-1]["library_same"] = all(
        np.array_equal(a.neighbours, b)
        for a, b in zip(got.levels, _maps_ckdtree(pts, glue.voxel_size, levels)))

    # the surface filter's KNN graph of those points
    kn = glue.knn_k
    graph = knn_graph(pts, kn)
    sec.rows.append(_row(
        "KNN graph", f"{len(pts):,} points, k = {kn}", {
            "runtime": lambda: knn_graph(pts, kn),
            "library": lambda: _knn_tree(as_points(pts), kn)},
        ctx.repeats, ctx.warmup, None))
    sec.rows[-1]["library_name"] = "cKDTree query, all cores"
    sec.rows[-1]["library_same"] = bool(np.array_equal(graph, _knn_tree(as_points(pts), kn)))

    # the aggregation's occlusion test of those points in every frame
    tol = glue.visibility or 0.2
    vis_args = (drawn.points, drawn.frame, depth, intr, net.poses, tol)
    seen = visible_views(*vis_args)
    sec.rows.append(_row(
        "occlusion test", f"{len(drawn.points):,} points x {depth.shape[0]} frames, "
        f"slack {tol}, {seen.mean():.0%} of the pairs seen", {
            "runtime": lambda: visible_views(*vis_args),
            "reference": lambda: visible_views_reference(*vis_args)},
        ctx.repeats, ctx.warmup, bool(np.array_equal(seen, visible_views_reference(*vis_args)))))

    # farthest point sampling of the votes of a real run
    rec = record_stage_inputs(det, ctx.scenes[0], frames)
    votes = rec.outputs["backbone"]["vote_xyz"]
    k = glue.num_proposals
    pc = np.ascontiguousarray(votes, dtype=np.float32)
    fps_rt = farthest_point_sampling(votes, k)
    sec.rows.append(_row(
        "farthest point sampling", f"{len(votes):,} votes -> {k:,} samples", {
            "runtime": lambda: farthest_point_sampling(votes, k),
            "reference": lambda: fps_reference(votes, k),
            "library": lambda: fpsample.fps_sampling(pc, min(k, len(pc)), start_idx=0),
            "library2": lambda: fpsample.bucket_fps_kdline_sampling(pc, min(k, len(pc)), h=7,
                                                                    start_idx=0)},
        ctx.repeats, ctx.warmup, bool(np.array_equal(fps_rt, fps_reference(votes, k)))))
    sec.rows[-1]["library_name"] = "fpsample fps_sampling"
    sec.rows[-1]["library2_name"] = "fpsample bucket_fps_kdline (h=7)"
    exact = np.asarray(fpsample.fps_sampling(pc, min(k, len(pc)), start_idx=0), np.int64)
    sec.rows[-1]["library_same"] = bool(np.array_equal(exact, fps_rt[: len(exact)]))
    bucket = np.asarray(fpsample.bucket_fps_kdline_sampling(pc, min(k, len(pc)), h=7,
                                                            start_idx=0), dtype=np.int64)
    if not np.array_equal(bucket, fps_rt[: len(bucket)]):
        sec.findings.append(
            "farthest point sampling: the bucket variants return other samples than the "
            "runtime's exact FPS from point 0 (fpsample 1.0.2 reads start_idx after its tree "
            "has reordered the points, see runtime/sampling.py), so they are no drop-in "
            "replacement despite their speed.")

    # the proposals' vote groups of that run (ball query around the sampled votes)
    vp, vc = as_points(votes), as_points(votes[fps_rt])
    rad, ns, spread = glue.vote_radius, glue.vote_nsample, glue.vote_spread
    m = _ranked_neighbours(ns, len(vp), spread)
    groups = ball_query(vp, vc, rad, ns, spread=spread)
    sec.rows.append(_row(
        "ball query", f"{len(vc):,} centres x {len(vp):,} votes, r = {rad} m, {ns} per group"
        + (" spread over the ball" if spread else ""), {
            "runtime": lambda: ball_query(vp, vc, rad, ns, spread=spread),
            "library": lambda: _ball_query_tree(vp, vc, rad, ns, spread)},
        ctx.repeats, ctx.warmup, None))
    sec.rows[-1]["library_name"] = f"cKDTree query of the {m} nearest within r"
    sec.rows[-1]["library_same"] = bool(np.array_equal(
        groups, _ball_query_tree(vp, vc, rad, ns, spread)))

    # rotated NMS of every proposal of that run
    prop = rec.outputs["proposal"]
    boxes = np.concatenate([prop["center"], prop["size"], prop["yaw"][:, None]], 1).astype(
        np.float64)
    scores = (prop["objectness"] * prop["class_probs"].max(1)).astype(np.float64)
    labels = prop["class_probs"].argmax(1).astype(np.int64)
    thr = glue.nms_iou
    nms_rt = rotated_nms_3d(boxes, scores, labels, thr)
    sec.rows.append(_row(
        "rotated 3D NMS", f"{len(boxes):,} proposals, 9 classes, IoU > {thr}, no cut", {
            "runtime": lambda: rotated_nms_3d(boxes, scores, labels, thr),
            "reference": lambda: nms_reference(boxes, scores, labels, thr),
            "previous": lambda: nms_blocked_reference(boxes, scores, labels, thr)},
        ctx.repeats, ctx.warmup, bool(np.array_equal(
            nms_rt, nms_reference(boxes, scores, labels, thr)))))
    sec.rows[-1]["library_name"] = "none installed"
    sec.rows[-1]["previous_same"] = bool(np.array_equal(
        nms_rt, nms_blocked_reference(boxes, scores, labels, thr)))

    # select_detections as the pipeline runs it: threshold, NMS, the max_detections cut
    outs = (prop["center"], prop["size"], prop["yaw"], prop["objectness"], prop["class_probs"])
    selected = select_detections(*outs, glue).proposal
    over = int((outs[3] * outs[4].max(1) >= glue.score_threshold).sum())
    sec.rows.append(_row(
        "select_detections", f"{len(boxes):,} proposals, {over:,} over score "
        f"{glue.score_threshold}, IoU > {thr}, {len(selected)} of at most "
        f"{glue.max_detections} kept", {
            "runtime": lambda: select_detections(*outs, glue),
            "previous": lambda: _previous_selection(outs, glue)},
        ctx.repeats, ctx.warmup, None))
    sec.rows[-1]["previous_same"] = bool(np.array_equal(selected,
                                                        _previous_selection(outs, glue)))
    if glue.refine is not None and net.boxes is not None and net.labels is not None:
        sec.rows.append(_fit_row(det, net, glue.refine, ctx))
    sec.missing.append("rotated 3D NMS: no CPU library for oriented 3D box NMS is installed "
                       "(mmcv / pytorch3d are GPU- or torch-bound): reference only")
    sec.columns = [("name", "kernel"), ("runtime_ms", "runtime p50 ms"),
                   ("reference_ms", "reference ms"), ("reference_ratio", "reference / runtime"),
                   ("library_name", "library"), ("library_ms", "library ms"),
                   ("library_ratio", "library / runtime"), ("library2_name", "library 2"),
                   ("library2_ms", "library 2 ms"), ("library2_ratio", "library 2 / runtime"),
                   ("previous_ms", "previous ms"), ("previous_ratio", "previous / runtime"),
                   ("same_output", "runtime = reference"),
                   ("library_same", "runtime = library"),
                   ("previous_same", "runtime = previous"), ("inputs", "inputs")]
    sec.method = (
        f"One scene ({ctx.scenes[0].name}, {frames} keyframes): the dedup and the voxel maps "
        "on its rendered depth at feature resolution inside its 2D boxes, FPS and NMS on the "
        "votes and proposals of one onnxruntime run. Runtime and library variants run "
        f"interleaved, {ctx.repeats} rounds after {ctx.warmup} warm-up round(s); the slow "
        "references up to 3 rounds. Ratios > 1: the runtime is that many times faster. The "
        "references are `runtime/reference.py`, the ones the tests hold the runtime equal to; "
        "'previous' is the NMS the runtime had before issue 13 (`nms_blocked_reference`), and "
        "select_detections' rows run the pipeline's thresholding and max_detections cut "
        "around each NMS.")
    for row in sec.rows:
        versus = [f"{row[f'{k}_ratio']:.{digits}f}x {name}" for k, name, digits in (
            ("reference", "the reference", 1), ("library", f"the {row.get('library_name')}", 2),
            ("library2", f"the {row.get('library2_name')}", 2),
            ("previous", "the previous runtime", 1)) if f"{k}_ratio" in row]
        if versus:
            first, _, name = versus[0].partition(" ")
            sec.findings.append(f"{row['name']}: the runtime is {first} as fast as "
                                + ", ".join([name, *versus[1:]]) + ".")
    try:
        sec.plots.append(bar_chart(
            ctx.out / "kernels.png", [r["name"] for r in sec.rows],
            {"runtime": [r["runtime_ms"] for r in sec.rows],
             "reference": [r.get("reference_ms", 0.0) for r in sec.rows],
             "library": [r.get("library_ms", 0.0) for r in sec.rows]},
            title="glue kernels, p50 ms", ylabel="ms", log=True))
    except ImportError:
        sec.missing.append(PLOTS_MISSING)
    return sec
