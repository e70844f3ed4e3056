"""`scatterdet warmup`: compile the glue's numba kernels now, once per install, so that the
first ``detect`` does not stall on them (``runtime.warmup``). Imports argparse only; the work
loads in :func:`run`.
"""

from __future__ import annotations

import argparse
import sys


def add_parser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("warmup", help="compile the glue's kernels ahead of the first detect "
                                      "(once per install; numba caches them on disk)")
    p.add_argument("--quiet", action="store_true", help="print only the final line")
    p.set_defaults(run=run)


def run(args: argparse.Namespace) -> int:
    from runtime.warmup import warm_kernels

    print("compiling the glue's numba kernels (once per install: later processes load them "
          "from numba's cache)", flush=True)
    report = warm_kernels(None if args.quiet else lambda line: print(line, flush=True))
    print(report.summary())
    if report.missed:
        print(f"scatterdet warmup: no warm-up step reaches {', '.join(report.missed)} (a bug: "
              "add a step to runtime.warmup.STEPS)", file=sys.stderr)
        return 1
    return 0
