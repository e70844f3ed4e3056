"""The ``scatterdet`` command. Subcommands import their code only when run.

Each subcommand lives in the package of its tier and registers itself through an
``add_parser(subparsers)`` function in a light module (argparse only at import time), so that
``scatterdet detect`` never loads torch and ``scatterdet --help`` stays instant.
"""

from __future__ import annotations

import argparse
import importlib
import sys
from collections.abc import Sequence

# (module with add_parser, subcommand) in the order `--help` lists them.
_COMMANDS: tuple[tuple[str, str], ...] = (
    ("synth.cli", "synth"),
    ("sdk.show_cli", "show"),
    ("train.cli", "train"),
    ("train.shape_cli", "shape-decoder"),
    ("train.detector2d_cli", "train-2d"),
    ("export.eval_torch", "eval"),  # sdk.eval_cli's command, checkpoints too
    ("sdk.detect_cli", "detect"),
    ("sdk.warmup_cli", "warmup"),
    ("sdk.batch_cli", "batch"),
    ("export.cli", "export"),
    ("service.cli", "serve"),
    ("bench.cli", "bench"),
)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="scatterdet",
        description="Multi-view 3D object detection from posed RGB frames.",
    )
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    sub.required = True
    for module, _name in _COMMANDS:
        importlib.import_module(module).add_parser(sub)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        return int(args.run(args) or 0)
    except KeyboardInterrupt:
        print("interrupted", file=sys.stderr)
        return 130
    except ValueError as exc:  # SceneError, bundle errors: the message says what and where
        print(f"scatterdet {args.command}: error: {exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    raise SystemExit(main())
