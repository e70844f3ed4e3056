"""`scatterdet train`: the three-stage schedule on a synthetic (or any contract) dataset, and
the optional fourth stage ``recon`` (reconstruction head, train/recon.py)."""

from __future__ import annotations

import argparse
import dataclasses
import json
from pathlib import Path

from runtime.ablations import ABLATIONS

STAGE_NAMES = ("depth", "surface", "detect", "recon")


def add_parser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("train", help="train the detector (three stages: depth, surface, detect)")
    p.add_argument("--data", default="data/synth", help="dataset with train/ and val/ splits")
    p.add_argument("--out", default="runs/default", help="run directory (resumed if present)")
    p.add_argument("--config", help="TrainConfig JSON to start from")
    p.add_argument("--steps", help="steps per stage, e.g. depth=1500,surface=400,detect=2000 "
                   "(a stage the --config names keeps its learning rate); "
                   "a stage left out is skipped; recon=N adds the fourth stage (the "
                   "reconstruction head on the frozen detector, needs --shape-library)")
    p.add_argument("--ablation", choices=sorted(ABLATIONS), default="ps",
                   help="paper Table 3 variant (default ps: the full method)")
    p.add_argument("--init", help="weights to start from (another run's .safetensors)")
    p.add_argument("--shape-library", help="stage recon: a `scatterdet shape-decoder` run "
                   "directory (the decoder and the training objects' shape codes)")
    p.add_argument("--image-size", help="network input WxH (default 160x120)")
    p.add_argument("--oracle-depth", action="store_true",
                   help="scatter from the scenes' rendered depth instead of the predicted one "
                   "in every stage that scatters (the ablation's oracle-depth row)")
    p.add_argument("--device", default="auto", choices=("auto", "cpu", "cuda"))
    p.add_argument("--threads", type=int, default=0, help="torch threads (0: default)")
    p.add_argument("--no-resume", action="store_true", help="start over even if --out exists")
    p.set_defaults(run=run)


def build_config(args: argparse.Namespace):
    from train.config import StageConfig, TrainConfig

    cfg = TrainConfig.load(Path(args.config)) if args.config else TrainConfig()
    model = dataclasses.replace(cfg.model, **ABLATIONS[args.ablation])
    if args.image_size:
        w, h = (int(v) for v in args.image_size.lower().split("x"))
        model = dataclasses.replace(model, image_size=(w, h))
    stages = cfg.stages
    if args.steps:
        wanted = dict(item.split("=") for item in args.steps.split(","))
        unknown = set(wanted) - set(STAGE_NAMES)
        if unknown:
            raise ValueError(f"--steps: unknown stage(s) {sorted(unknown)}")
        # a stage the config names keeps its learning rate; --steps sets only the length
        rates = {s.name: s.lr for s in cfg.stages}
        stages = tuple(StageConfig(name, int(wanted[name]),
                                   **({"lr": rates[name]} if name in rates else {}))
                       for name in STAGE_NAMES if name in wanted)
    return dataclasses.replace(cfg, data=args.data, out=args.out, model=model, stages=stages,
                               init=args.init or cfg.init, threads=args.threads,
                               shape_library=args.shape_library or cfg.shape_library,
                               oracle_depth=args.oracle_depth or cfg.oracle_depth)


def run(args: argparse.Namespace) -> int:
    from train.trainer import train

    cfg = build_config(args)
    final = train(cfg, device=args.device, resume=not args.no_resume)
    print(json.dumps({"weights": str(final), "config": str(Path(cfg.out) / "config.json")}))
    return 0
