"""``scatterdet synth``: generate a synthetic ScanNet-like dataset.

Light at import time (argparse only); the generator is imported when the command runs.

    scatterdet synth --out data/synth --scenes 300 --seed 0 [--frames 50 --size 320x240
                     --workers 2 --val-fraction 0.2 --style classic]
    scatterdet synth --out data/broad --scenes 300 --seed 0 --style broad
    scatterdet synth --out data/synth --scenes 600 --extend   # 600 more train scenes
"""

from __future__ import annotations

import argparse
import re
import sys
from pathlib import Path

STYLES = ("classic", "broad")  # synth.assemble.STYLES; a test holds the two equal
_SIZE = re.compile(r"^\s*(\d+)\s*[xX]\s*(\d+)\s*$")


def parse_size(text: str) -> tuple[int, int]:
    """``"320x240"`` -> (320, 240) (width, height); argparse error on anything else."""
    m = _SIZE.match(text)
    if not m:
        raise argparse.ArgumentTypeError(
            f"size must look like 320x240 (WIDTHxHEIGHT), got {text!r}"
        )
    return int(m.group(1)), int(m.group(2))


def _positive_int(text: str) -> int:
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected an integer, got {text!r}") from None
    if value < 1:
        raise argparse.ArgumentTypeError(f"expected an integer >= 1, got {value}")
    return value


def _non_negative_int(text: str) -> int:
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected an integer, got {text!r}") from None
    if value < 0:
        raise argparse.ArgumentTypeError(f"expected an integer >= 0, got {value}")
    return value


def _fraction(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number, got {text!r}") from None
    if not 0.0 <= value < 1.0:
        raise argparse.ArgumentTypeError(f"expected a fraction in [0, 1), got {value}")
    return value


def configure_parser(parser: argparse.ArgumentParser) -> argparse.ArgumentParser:
    """Add the synth options to ``parser`` and make ``run`` its handler."""
    parser.add_argument("--out", type=Path, required=True, help="output dataset directory")
    parser.add_argument("--scenes", type=_positive_int, required=True, help="number of scenes")
    parser.add_argument("--seed", type=_non_negative_int,
                        help="dataset seed (required unless --extend)")
    parser.add_argument("--frames", type=_positive_int, help="frames per scene (50)")
    parser.add_argument(
        "--size", type=parse_size, metavar="WxH", help="image size (320x240)"
    )
    parser.add_argument("--workers", type=_positive_int, default=2, help="processes (2)")
    parser.add_argument(
        "--val-fraction", type=_fraction, help="share of scenes in val (0.2)"
    )
    parser.add_argument(
        "--style", choices=STYLES,
        help="generator: classic (the original look; default) or broad (varied furniture, "
        "materials, lights, camera, clutter, L-shaped rooms)",
    )
    parser.add_argument(
        "--extend", action="store_true",
        help="add --scenes train scenes to the dataset at --out (its seed, frames, size and "
        "style; val unchanged)",
    )
    parser.add_argument("--no-progress", action="store_true", help="no progress bar")
    parser.set_defaults(run=run, func=run)
    return parser


def add_parser(subparsers: argparse._SubParsersAction) -> argparse.ArgumentParser:
    """Register the ``synth`` subcommand on the main CLI's subparsers."""
    parser = subparsers.add_parser(
        "synth",
        help="generate a synthetic ScanNet-like dataset",
        description="Render procedural indoor scenes (train/ and val/ splits) in the scene "
        "layout of FORMAT.md: colour, depth, poses, 2D boxes, 3D boxes, meshes, surface points.",
    )
    return configure_parser(parser)


def run(args: argparse.Namespace) -> int:
    """Generate (or extend) the dataset that ``args`` describes; print a summary; return 0.

    Raises ValueError for options that contradict each other or a dataset that cannot be
    extended."""
    from synth.generate import extend_dataset, generate_dataset

    if args.extend:
        given = [f"--{k.replace('_', '-')}"
                 for k in ("seed", "frames", "size", "val_fraction", "style")
                 if getattr(args, k) is not None]
        if given:
            raise ValueError(f"--extend takes the seed, frames, size and style from "
                             f"{args.out / 'splits.json'} and adds train scenes only: drop "
                             f"{', '.join(given)}")
        summary = extend_dataset(args.out, args.scenes, workers=args.workers,
                                 progress=not args.no_progress)
    else:
        if args.seed is None:
            raise ValueError("--seed is required (unless --extend)")
        given = {k: getattr(args, k) for k in ("frames", "size", "val_fraction", "style")
                 if getattr(args, k) is not None}  # the others keep generate_dataset's defaults
        summary = generate_dataset(out=args.out, scenes=args.scenes, seed=args.seed,
                                   workers=args.workers, progress=not args.no_progress, **given)
    per_class = ", ".join(f"{k} {v}" for k, v in summary.objects_per_class.items())
    print(
        f"wrote {summary.scenes} scenes ({len(summary.train)} train, {len(summary.val)} val) "
        f"to {summary.out} in {summary.seconds:.1f} s "
        f"({summary.scenes_per_minute:.1f} scenes/min with {summary.workers} workers, "
        f"style {summary.style})\n"
        f"objects: {per_class}; 2D boxes: {summary.boxes2d}",
        file=sys.stdout,
    )
    return 0


def main(argv: list[str] | None = None) -> int:
    """Stand-alone entry point (``python -m synth.cli``), same options as ``scatterdet synth``."""
    parser = configure_parser(argparse.ArgumentParser(prog="synth"))
    args = parser.parse_args(argv)
    try:
        return run(args)
    except ValueError as exc:
        print(f"synth: error: {exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    raise SystemExit(main())
