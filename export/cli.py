"""`scatterdet export CKPT --out BUNDLE`: parses the command line and dispatches to
:func:`export.checkpoint_export.export_checkpoint` (the export, its parity checks and the
optional INT8 twin; see that module and ``export.parity`` for what is checked)::

    scatterdet export runs/ps_main/model.safetensors --out models/scatterdet-synth \\
        [--data data/synth --split val --parity-scenes 10 --frames 50] [--quantize]

This module imports only argparse / json / pathlib (and ``export.quantize``'s constants, which
import nothing more) at import time, so ``scatterdet --help`` stays torch-free; the export is
imported when the command runs.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from export.parity import MAP_TOLERANCE
from export.quantize import INT8_MAP_TOLERANCE


def add_parser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("export", help="export a checkpoint to a verified ONNX bundle")
    p.add_argument("checkpoint", help="a run's .safetensors (its config.json beside it), or "
                   "the run directory (model.safetensors)")
    p.add_argument("--out", required=True, help="bundle directory to write")
    p.add_argument("--data", default="data/synth", help="dataset root (with val/) or split dir")
    p.add_argument("--split", default="val")
    p.add_argument("--parity-scenes", type=int, default=10,
                   help="scenes of the split for end-to-end parity and metrics (default 10)")
    p.add_argument("--frames", type=int, default=50,
                   help="keyframes per scene: evaluation and the bundle's default (50)")
    p.add_argument("--quantize", action="store_true",
                   help="also write <out>-int8/ with dynamic INT8 weights where they help")
    p.add_argument("--quantize-stages",
                   help="comma-separated stages to quantise (default: those measured faster)")
    p.add_argument("--per-channel", action="store_true",
                   help="per-channel int8 weight scales (measured: no faster, no more "
                   "accurate on this model; off by default)")
    p.add_argument("--int8-map-tolerance", type=float, default=INT8_MAP_TOLERANCE,
                   help=f"largest mAP drop of int8 below fp32 (default {INT8_MAP_TOLERANCE})")
    p.add_argument("--no-scene-stage-parity", action="store_true",
                   help="skip the per-stage check on the first scene's real stage inputs (its "
                   "max-error rule trips on a single depth-bin flip); end-to-end still runs")
    p.add_argument("--min-matched-fraction", type=float, default=1.0,
                   help="end-to-end box rule: 1.0 (default) fails on any unmatched detection "
                        "in any scene; below 1 the per-scene divergences are reported and the "
                        "share of all detections matched must reach this value (mAPs are "
                        "gated either way)")
    p.add_argument("--map-tolerance", type=float, default=MAP_TOLERANCE,
                   help=f"largest end-to-end mAP@0.25 / @0.5 difference of ONNX and PyTorch "
                   f"(default {MAP_TOLERANCE}); free-running runs diverge where a depth "
                   "threshold flips, and the glue replay stays exact either way")
    p.add_argument("--no-box-weights", help="the no-box detector's stage-3 weights (a "
                   "float16 file of `python -m export.no_box extract`, or a full checkpoint "
                   "of a stage-3 run from CHECKPOINT), run on whole images")
    p.add_argument("--predicted-box-weights", metavar="PATH",
                   help="the predicted-box detector's stage-3 weights (the same kind of file, "
                   "from a stage-3 run on the 2D detector's boxes), run on the bundle's own 2D "
                   "detector's boxes")
    p.add_argument("--no-box-max-points", type=int, default=0,
                   help="P_max where whole images are scattered (no 2D boxes), chosen on val; "
                   "default: the checkpoint's (its max_points unless set)")
    p.add_argument("--no-box-passes", type=int, default=0,
                   help="draws of points where whole images are scattered, each through the "
                   "3D stages, their detections merged; chosen on val; default: the "
                   "checkpoint's (1 unless set)")
    p.add_argument("--detector2d-weights", metavar="PATH",
                   help="the 2D detector's float16 weights (`scatterdet train-2d` on this "
                   "checkpoint's image stage; its detector2d_config.json beside them): added "
                   "to the bundle after the export, held equal and scored (export.detector2d)")
    p.add_argument("--detector2d-threshold", type=float, default=None,
                   help="least score of the 2D detector's boxes handed to the 3D stages "
                   "(chosen on val; default 0.3)")
    p.add_argument("--model-version", help="version recorded in the bundle (default: the "
                   "code's version)")
    p.add_argument("--threads", type=int, help="intra-op threads (onnxruntime and torch)")
    p.add_argument("--timing-repeats", type=int, default=7,
                   help="timed runs per stage and precision for --quantize (default 7)")
    p.set_defaults(run=run)


def run(args: argparse.Namespace) -> int:
    import sys

    from export.checkpoint_export import export_checkpoint
    from export.parity import ExportParityError

    stages = None
    if args.quantize_stages:
        stages = [s.strip() for s in args.quantize_stages.split(",") if s.strip()]
    try:
        summary = export_checkpoint(
            args.checkpoint, args.out, data=args.data, split=args.split,
            parity_scenes=args.parity_scenes, frames=args.frames, quantize=args.quantize,
            quantize_stages=stages, per_channel=args.per_channel,
            int8_map_tolerance=args.int8_map_tolerance,
            model_version=args.model_version, threads=args.threads,
            timing_repeats=args.timing_repeats,
            scene_stage_parity=not args.no_scene_stage_parity,
            min_matched_fraction=args.min_matched_fraction, map_tolerance=args.map_tolerance,
            no_box_weights=args.no_box_weights, no_box_max_points=args.no_box_max_points,
            no_box_passes=args.no_box_passes, predicted_weights=args.predicted_box_weights)
    except ExportParityError as e:
        print(f"scatterdet export: FAILED: {e}", file=sys.stderr)
        return 1
    except RuntimeError as e:  # a stage that does not export or is off PyTorch per stage
        from export.onnx_export import ExportError, ParityError

        if not isinstance(e, (ExportError, ParityError)):
            raise
        print(f"scatterdet export: FAILED: {e}\n(the stages were left in "
              f"{Path(args.out).name}.failed/, without a manifest)", file=sys.stderr)
        return 1
    if args.detector2d_weights:
        from export.detector2d import add_detector2d
        from runtime.bundle import Detector2DParams

        thr = (Detector2DParams.score_threshold if args.detector2d_threshold is None
               else args.detector2d_threshold)
        summary["detector2d"] = add_detector2d(
            args.out, args.detector2d_weights, data=args.data, split=args.split,
            scenes=args.parity_scenes, frames=args.frames, score_threshold=thr,
            threads=args.threads)
    print(json.dumps(summary, indent=1))
    return 0
