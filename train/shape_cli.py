"""`scatterdet shape-decoder`: the reconstruction branch's mesh decoder, trained on the shape
library of a dataset (train/shape_fit.py), with the training objects' codes and the decoder's
held-out reconstruction quality."""

from __future__ import annotations

import argparse
import json
from pathlib import Path


def add_parser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("shape-decoder", help="train the mesh decoder of the reconstruction "
                       "branch and fit the training objects' shape codes")
    p.add_argument("--data", default="data/synth", help="dataset with train/ and val/ splits "
                   "(scenes with meshes/ and annotation.json)")
    p.add_argument("--out", default="runs/shape_decoder", help="run directory")
    p.add_argument("--steps", type=int, default=1000, help="decoder training steps")
    p.add_argument("--code-dim", type=int, default=32)
    p.add_argument("--hidden", type=int, default=128)
    p.add_argument("--layers", type=int, default=4)
    p.add_argument("--frequencies", type=int, default=6, help="Fourier feature octaves")
    p.add_argument("--grid", type=int, default=32, help="marching-cubes cells per axis")
    p.add_argument("--eval-per-class", type=int, default=20,
                   help="held-out (val) and training shapes scored per class")
    p.add_argument("--fit-steps", type=int, default=300,
                   help="code-fitting steps for the held-out shapes")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--threads", type=int, default=0, help="torch threads (0: default)")
    p.set_defaults(run=run)


def run(args: argparse.Namespace) -> int:
    from train.shape_fit import run_shape_decoder, table_markdown

    metrics = run_shape_decoder(
        Path(args.data), Path(args.out), steps=args.steps, code_dim=args.code_dim,
        hidden=args.hidden, layers=args.layers, frequencies=args.frequencies, grid=args.grid,
        eval_per_class=args.eval_per_class, fit_steps=args.fit_steps, seed=args.seed,
        threads=args.threads)
    print(table_markdown(metrics["tables"]))
    print(json.dumps({"out": args.out, **metrics["settings"]}))
    return 0
