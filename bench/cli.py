"""``scatterdet bench [--quick] --out DIR``: speed, memory and scaling of the pipeline, side by
side in one run, as DIR/report.md, DIR/report.json and PNG plots (``docs/BENCH.md``).

Imports argparse only; the benchmark's code loads in :func:`run`.
"""

from __future__ import annotations

import argparse
import os
import shlex
import sys


def _int_list(text: str) -> tuple[int, ...]:
    try:
        vals = tuple(int(v) for v in text.split(",") if v.strip())
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected integers like 10,25,50, got {text!r}") from None
    if not vals or min(vals) < 1:
        raise argparse.ArgumentTypeError(f"expected integers >= 1, got {text!r}")
    return vals


def add_parser(sub: argparse._SubParsersAction) -> None:
    from bench.context import SECTIONS

    p = sub.add_parser("bench", help="benchmark speed, memory and scaling (report.md/.json + "
                                     "plots)")
    p.add_argument("--out", required=True, help="folder for report.md, report.json, *.png")
    p.add_argument("--quick", action="store_true",
                   help="the same code paths on small inputs (CI: proves the command works)")
    p.add_argument("--bundle", help="bundle directory (default: the shipped bundle)")
    p.add_argument("--checkpoint", help="training checkpoint for the eager-PyTorch rows "
                                        "(default: <bundle>-train/model.safetensors)")
    p.add_argument("--int8-bundle", help="INT8 bundle (default: <bundle>-int8 if it exists)")
    p.add_argument("--scenes", nargs="+",
                   help="scene directories, or folders of them (default: generate scenes)")
    p.add_argument("--ablation", help="ablation table JSON (default: "
                   "docs/ablation_equal_time/ablation.json, paper Table 3 at one equal "
                   "detection-stage time)")
    p.add_argument("--threads", type=int,
                   help="threads for onnxruntime, PyTorch and BLAS (default: all cores)")
    p.add_argument("--repeats", type=int, help="timed runs per measurement (default 5; --quick 1)")
    p.add_argument("--frames", type=int,
                   help="keyframes of the 50-frame sections (default 50; --quick 6)")
    p.add_argument("--frames-list", type=_int_list,
                   help="keyframe counts of the scaling section (default 10,25,50,100,200; "
                        "--quick 3,6)")
    p.add_argument("--sections", type=lambda t: tuple(s.strip() for s in t.split(",") if s),
                   help=f"comma-separated subset of {','.join(SECTIONS)} (default: all)")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.set_defaults(run=run)


def run(args: argparse.Namespace) -> int:
    from pathlib import Path

    from bench.context import SECTIONS
    from bench.run import run_bench
    from sdk.detector import default_bundle_path

    bundle = Path(args.bundle) if args.bundle else default_bundle_path()
    if not (bundle / "manifest.json").is_file():
        raise ValueError(f"--bundle {bundle}: no manifest.json (not a bundle directory)")
    sections = args.sections or SECTIONS
    unknown = [s for s in sections if s not in SECTIONS]
    if unknown:
        raise ValueError(f"--sections: unknown {unknown}; choose from {list(SECTIONS)}")
    threads = args.threads or os.cpu_count() or 1
    if threads < 1:
        raise ValueError(f"--threads must be >= 1, got {threads}")
    repeats = args.repeats if args.repeats is not None else (1 if args.quick else 5)
    if repeats < 1:
        raise ValueError(f"--repeats must be >= 1, got {repeats}")
    if args.frames is not None and args.frames < 1:
        raise ValueError(f"--frames must be >= 1, got {args.frames}")
    checkpoint = Path(args.checkpoint) if args.checkpoint else (
        bundle.with_name(bundle.name + "-train") / "model.safetensors")
    if args.checkpoint and not checkpoint.is_file():
        raise ValueError(f"--checkpoint {checkpoint}: no such file")
    int8 = Path(args.int8_bundle) if args.int8_bundle else bundle.with_name(bundle.name + "-int8")
    if args.int8_bundle and not (int8 / "manifest.json").is_file():
        raise ValueError(f"--int8-bundle {int8}: no manifest.json")
    ablation = Path(args.ablation) if args.ablation else (
        Path(__file__).resolve().parents[1] / "docs" / "ablation_equal_time" / "ablation.json")
    command = "scatterdet " + shlex.join(sys.argv[1:]) if sys.argv[1:2] == ["bench"] else \
        "scatterdet bench"
    sections_run, targets, jpath, mpath = run_bench(
        out=Path(args.out), bundle=bundle,
        checkpoint=checkpoint if checkpoint.is_file() else None,
        int8_bundle=int8 if (int8 / "manifest.json").is_file() else None,
        scenes=[Path(s) for s in args.scenes] if args.scenes else None, ablation=ablation,
        threads=threads, repeats=repeats, quick=args.quick, sections=sections,
        frames=args.frames, frames_list=args.frames_list, progress=not args.no_progress,
        command=command)
    print(f"wrote {mpath} and {jpath}")
    for t in targets:
        print(f"  {t.status:>12}  {t.name}: {t.measured}")
    for s in sections_run.values():
        for m in s.missing:
            print(f"  missing  {s.title}: {m}")
    return 0
