"""`scatterdet detect SCENE_DIR --out OUT_DIR`: detect the objects of a scene directory and
write detections.json, points.ply, scene.glb, overview.png, frames/<id>.png and viewer.html
(the result in 3D in any browser, offline: :mod:`sdk.viewer`).

Torch-free (onnxruntime); heavy imports happen in :func:`run` only.
"""

from __future__ import annotations

import argparse
from typing import TYPE_CHECKING

from sdk.detector2d_choice import add_detector2d_arguments

if TYPE_CHECKING:
    from collections.abc import Sequence

    from sdk.detector import Detection, DetectionResult



def add_parser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("detect", help="detect 3D objects in a scene directory (ONNX bundle)")
    p.add_argument("scene", help="scene directory (the layout of FORMAT.md)")
    p.add_argument("--out", required=True, help="folder to write the results into")
    p.add_argument("--bundle", help="bundle directory (default: the shipped bundle)")
    p.add_argument("--no-2d-boxes", action="store_true",
                   help="scatter whole images, ignoring the scene's 2D boxes")
    p.add_argument("--no-refine", action="store_true",
                   help="leave out the multi-view refinement of the detections")
    p.add_argument("--frames", type=int, help="keyframes to use (default: the bundle's)")
    p.add_argument("--score-threshold", type=float,
                   help="keep detections scoring at least this (default: the bundle's)")
    p.add_argument("--meshes", action="store_true",
                   help="also reconstruct a mesh per detection (bundles with the reconstruction "
                        "branch); they go into scene.glb and viewer.html")
    p.add_argument("--monocular-depth", action="store_true",
                   help="scatter the image stage's own depth: leave out the bundle's plane "
                        "sweep over the keyframes' posed neighbours (faster, less exact)")
    p.add_argument("--threads", type=int, help="intra-op threads per session")
    p.add_argument("--providers", help="onnxruntime providers in order, e.g. cpu or cuda,cpu")
    add_detector2d_arguments(p)
    p.set_defaults(run=run)


def run(args: argparse.Namespace) -> int:
    import time
    from pathlib import Path

    from sdk.detector import BOX_SOURCE_TEXT, Detector, default_bundle_path, load_scene
    from sdk.detector2d_choice import choice_of_args
    from sdk.io import save_outputs
    from sdk.viewer import ViewerNotBuilt, save_viewer

    if args.score_threshold is not None and not 0.0 <= args.score_threshold <= 1.0:
        raise ValueError(f"--score-threshold must lie in [0, 1], got {args.score_threshold}")
    if args.frames is not None and args.frames < 1:
        raise ValueError(f"--frames must be >= 1, got {args.frames}")
    out = Path(args.out)
    if out.exists() and not out.is_dir():
        raise ValueError(f"--out {out}: exists and is not a directory")
    providers = None
    if args.providers:
        providers = [p.strip() for p in args.providers.split(",") if p.strip()]
    bundle = Path(args.bundle) if args.bundle else default_bundle_path()
    choice = choice_of_args(args)
    scene = load_scene(args.scene)  # a bad scene fails before the sessions are built
    detector = Detector(bundle, providers=providers, threads=args.threads,
                        multiview_depth=not args.monocular_depth,
                        **choice.detector_kwargs(choice.check()))
    result = detector.detect(scene, use_2d_boxes=not args.no_2d_boxes, max_frames=args.frames,
                             score_threshold=args.score_threshold, meshes=args.meshes,
                             refine=not args.no_refine)
    gt_boxes, gt_labels = scene.gt_boxes() if scene.objects is not None else (None, None)
    t0 = time.perf_counter()
    paths = save_outputs(result, out, gt_boxes=gt_boxes, gt_labels=gt_labels)
    try:
        title = f"{scene.scene_id}, {result.model.get('name')} {result.model.get('version')}"
        paths["viewer"] = save_viewer(result, out / "viewer.html", detector.classes,
                                      title=title)
    except ViewerNotBuilt as exc:  # the other files are written; say why this one is not
        print(f"warning: viewer.html not written: {exc}")
    write_ms = (time.perf_counter() - t0) * 1e3

    for reason in result.skipped:
        print(f"warning: {reason}")
    print(f"{scene.scene_id}: {len(result.detections)} detections on "
          f"{len(result.keyframes)} keyframes"
          f" ({BOX_SOURCE_TEXT[result.box_source]}),"
          f" {len(result.points)} points, model {result.model.get('name')} "
          f"{result.model.get('version')}")
    print(format_box_source(result, detector.user_detector2d))
    print(format_detections(result.detections))
    print()
    print(format_timings(result.timings))
    print()
    print(f"wrote {', '.join(str(p) for p in paths.values())} in {write_ms:.0f} ms")
    return 0


def format_detections(detections: Sequence[Detection]) -> str:
    """A text table of detections: label, score, centre (m), size (m), yaw (rad)."""
    lines = [f"{'#':>3}  {'label':<10} {'score':>6}  {'center x, y, z (m)':<22} "
             f"{'size dx, dy, dz (m)':<20} {'yaw':>6}"]
    for i, d in enumerate(detections):
        center = ", ".join(f"{v:6.2f}" for v in d.center)
        size = ", ".join(f"{v:5.2f}" for v in d.size)
        lines.append(f"{i:>3}  {d.label:<10} {d.score:6.3f}  {center:<22} {size:<20} "
                     f"{d.yaw:6.2f}")
    if not detections:
        lines.append("  (no detections)")
    return "\n".join(lines)


def format_box_source(result: DetectionResult, user_detector: object = None) -> str:
    """One line: where the 2D boxes came from (``result.box_source``), and how many a 2D
    detector found (the user's named by its ``describe()``)."""
    line = f"2D boxes: {result.box_source}"
    if result.box_source == "user" and user_detector is not None:
        describe = getattr(user_detector, "describe", None)
        name = describe().get("name") if callable(describe) else None
        line += f" ({name})" if name else ""
    if result.box_source in ("bundle", "user") and result.boxes2d is not None:
        found = sum(len(b or ()) for b in result.boxes2d)
        line += f", {found} found on {len(result.boxes2d)} keyframes"
    return line


def format_timings(timings: dict[str, float]) -> str:
    """A text table of stage timings in milliseconds, pipeline order."""
    width = max((len(k) for k in timings), default=5)
    lines = [f"{'stage':<{width}}  {'ms':>8}"]
    lines += [f"{k:<{width}}  {v:8.1f}" for k, v in timings.items()]
    return "\n".join(lines)
