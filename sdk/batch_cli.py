"""``scatterdet batch INPUT --out OUT``: detect every scene of a folder or listing, in this
process / a process pool (``--engine local``) or on a Ray cluster (``--engine ray``), and
write one result per scene plus a Parquet table of all detections (docs/FLEET.md).

Parses and dispatches only; the work is in ``sdk.batch*``. Imports argparse (and the 2D
detector flags of ``sdk.detector2d_choice``) only until run, and Ray only with
``--engine ray``.
"""

from __future__ import annotations

import argparse

from sdk.detector2d_choice import add_detector2d_arguments


def add_parser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("batch", help="detect many scenes (local or Ray); resumable",
                       description="Detect every scene of INPUT: results per scene in "
                                   "OUT/scenes/, failures in OUT/errors/, all detections in "
                                   "OUT/detections.parquet. Scenes already done with the same "
                                   "bundle and options are skipped. Exit status: the number "
                                   "of failed scenes (at most 100).")
    p.add_argument("input", metavar="INPUT",
                   help="a folder of scene directories, or a text / Parquet file listing "
                        "scene paths")
    p.add_argument("--out", required=True, help="folder for the results")
    p.add_argument("--engine", choices=("local", "ray"), default="local",
                   help="local: this process or a process pool (default); ray: Ray Data "
                        "with a pool of detector actors (pip install 'scatterdet[fleet]')")
    p.add_argument("--address", help="Ray cluster to join: auto, or ray://HOST:PORT "
                                     "(default: start Ray on this machine); --engine ray only")
    p.add_argument("--workers", type=int,
                   help="processes (local, default 1) or actors (ray, default: the "
                        "cluster's CPUs / --threads)")
    p.add_argument("--threads", type=int, default=1,
                   help="onnxruntime threads per worker, and the CPUs each Ray actor "
                        "reserves (default 1)")
    p.add_argument("--bundle", help="bundle directory (default: the shipped bundle)")
    p.add_argument("--glb", action="store_true", help="also write scene.glb per scene")
    p.add_argument("--meshes", action="store_true",
                   help="decode each detection's mesh into scene.glb (needs --glb)")
    p.add_argument("--max-frames", type=int, help="keyframes per scene (default: the bundle's)")
    boxes = p.add_mutually_exclusive_group()
    boxes.add_argument("--use-2d-boxes", dest="use_2d_boxes", action="store_true",
                       default=True, help="scatter inside the scenes' 2D boxes (default)")
    boxes.add_argument("--no-2d-boxes", dest="use_2d_boxes", action="store_false",
                       help="scatter whole images")
    add_detector2d_arguments(p)
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.set_defaults(run=run)


def run(args: argparse.Namespace) -> int:
    from pathlib import Path

    from sdk.batch import BatchOptions, bundle_info, list_scenes
    from sdk.batch_run import local_engine, run_batch
    from sdk.batch_store import ResultStore
    from sdk.detector import default_bundle_path
    from sdk.detector2d_choice import choice_of_args

    if args.address and args.engine != "ray":
        raise ValueError("--address joins a Ray cluster: it needs --engine ray")
    choice = choice_of_args(args)
    choice.check()  # a bad 2D detector fails here, before any worker starts
    options = BatchOptions(use_2d_boxes=args.use_2d_boxes, max_frames=args.max_frames,
                           meshes=args.meshes, glb=args.glb, detector2d=choice)
    bundle = Path(args.bundle) if args.bundle else default_bundle_path()
    store = ResultStore(args.out, bundle_info(bundle), options)
    tasks = list_scenes(args.input, exclude=store.out)
    if args.engine == "ray":
        from sdk.batch_ray import ray_engine

        engine = ray_engine(bundle, options, workers=args.workers, threads=args.threads,
                            address=args.address)
    else:
        engine = local_engine(bundle, options, workers=args.workers or 1, threads=args.threads)
    summary = run_batch(tasks, store, engine, engine_name=args.engine,
                        progress=not args.no_progress)
    for scene_id, reason in summary.failures:
        print(f"failed: {scene_id}: {reason}")
    print(summary.line())
    return summary.exit_code
