"""`scatterdet train-2d`: the bundle's 2D detector (``train.detector2d``) trained on the
frozen image stage of a checkpoint (``train.detector2d_fit``)."""

from __future__ import annotations

import argparse
import json
from pathlib import Path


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
    p.add_argument("--train-frames-per-scene", type=int, default=0, metavar="N",
                   help="at most N training frames a scene, evenly spaced (0: all): more "
                   "scenes in the same memory")
    p.add_argument("--init", default="", metavar="WEIGHTS",
                   help="start from this head's weights (a detector2d.safetensors of the same "
                   "shape) instead of from scratch")
    p.add_argument("--probe", nargs="+", default=[], metavar="DIR",
                   help="datasets whose train scenes are scored beside val at every "
                   "evaluation (logged; never used to choose the checkpoint)")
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
    if args.train_frames_per_scene < 0:
        raise ValueError("--train-frames-per-scene must be >= 0")
    if args.init and not Path(args.init).is_file():
        raise ValueError(f"--init {args.init}: no such file")
    metrics = fit(FitConfig(data=args.data, base=args.base, out=args.out, steps=args.steps,
                            batch=args.batch, lr=args.lr, eval_every=args.eval_every,
                            train_scenes=args.train_scenes, val_scenes=args.val_scenes,
                            extra_data=tuple(args.extra_data),
                            train_frames_per_scene=args.train_frames_per_scene,
                            init=args.init, probe=tuple(args.probe),
                            seed=args.seed, threads=args.threads),
                  progress=not args.no_progress)
    print(json.dumps({"out": args.out, "val": metrics["val"], "best_step": metrics["best_step"]},
                     indent=2))
    return 0
