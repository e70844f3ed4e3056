"""`scatterdet train-2d`: the bundle's 2D detector (``train.detector2d``) trained on the
frozen image stage of a checkpoint (``train.detector2d_fit``)."""

from __future__ import annotations

import argparse
import json


def add_parser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("train-2d", help="train the bundle's 2D detector on a checkpoint's "
                       "frozen image stage")
    p.add_argument("--data", default="data/synth", help="dataset with train/ and val/ splits")
    p.add_argument("--base", default="models/scatterdet-synth-train/model.safetensors",
                   help="checkpoint whose image stage (frozen) feeds the head")
    p.add_argument("--out", default="runs/det2d", help="run directory")
    p.add_argument("--steps", type=int, default=6000)
    p.add_argument("--batch", type=int, default=64, help="frames per step")
    p.add_argument("--lr", type=float, default=2e-3)
    p.add_argument("--eval-every", type=int, default=750)
    p.add_argument("--train-scenes", type=int, default=0, help="first N train scenes (0: all)")
    p.add_argument("--extra-data", nargs="+", default=[], metavar="DIR",
                   help="more training scenes: every train scene of these datasets (e.g. "
                   "`scatterdet synth --style broad`'s, for more looks than one generator's)")
    p.add_argument("--val-scenes", type=int, default=0, help="first N val scenes (0: all)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--threads", type=int, default=2, help="torch threads")
    p.add_argument("--no-progress", action="store_true")
    p.set_defaults(run=run)


def run(args: argparse.Namespace) -> int:
    from train.detector2d_fit import FitConfig, fit

    for name in ("steps", "batch", "eval_every", "threads"):
        if getattr(args, name) < 1:
            raise ValueError(f"--{name.replace('_', '-')} must be >= 1")
    metrics = fit(FitConfig(data=args.data, base=args.base, out=args.out, steps=args.steps,
                            batch=args.batch, lr=args.lr, eval_every=args.eval_every,
                            train_scenes=args.train_scenes, val_scenes=args.val_scenes,
                            extra_data=tuple(args.extra_data),
                            seed=args.seed, threads=args.threads),
                  progress=not args.no_progress)
    print(json.dumps({"out": args.out, "val": metrics["val"], "best_step": metrics["best_step"]},
                     indent=2))
    return 0
