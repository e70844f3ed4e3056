"""Fill a run's feature bank (stage 3's cached draws) with several processes side by side.

The trainer builds the bank itself, one scene after another; on a machine with more cores
than one torch process uses well, N single-thread processes each computing every N-th scene
are faster, and the files are the same (each scene's draws come from its own seeded rng).
The trainer then reads them back.

  .venv/bin/python scripts/build_bank.py CONFIG [--workers N] [--weights W.safetensors]
"""

from __future__ import annotations

import argparse
import subprocess
import sys
from pathlib import Path


def build_shard(config: Path, k: int, n: int, weights: Path | None = None) -> None:
    import torch

    from train.config import TrainConfig
    from train.data import build_cache, load_split
    from train.feature_bank import bank_folder, build_bank
    from train.model import ScatterDet
    from train.trainer import load_weights

    torch.set_num_threads(1)
    cfg = TrainConfig.load(config)
    weights = weights or (Path(cfg.init) if cfg.init else None)
    if weights is None:
        sys.exit(f"{config}: field 'init' is empty and no --weights: the bank is computed "
                 "with the weights stage 3 starts from")
    scenes = load_split(build_cache(Path(cfg.data), "train", cfg.model))
    model = ScatterDet(cfg.model)
    load_weights(model, weights, strict=False)
    with torch.no_grad():
        build_bank(model, scenes, cfg, bank_folder(cfg, Path(cfg.out)), progress=k == 0,
                   shard=(k, n))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("config", type=Path, help="the training run's config.json")
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--weights", type=Path, help="the weights stage 3 starts from (default: "
                    "the config's init), e.g. RUN/surface.safetensors")
    ap.add_argument("--shard", default="", help=argparse.SUPPRESS)  # K/N: one worker
    args = ap.parse_args()
    if args.shard:
        k, n = (int(x) for x in args.shard.split("/"))
        build_shard(args.config, k, n, args.weights)
        return
    from train.config import TrainConfig
    from train.data import build_cache

    cfg = TrainConfig.load(args.config)
    build_cache(Path(cfg.data), "train", cfg.model)  # once, before the workers read it
    procs = [subprocess.Popen([sys.executable, __file__, str(args.config),
                               "--shard", f"{k}/{args.workers}",
                               *(["--weights", str(args.weights)] if args.weights else [])])
             for k in range(args.workers)]
    codes = [p.wait() for p in procs]
    if any(codes):
        sys.exit(f"build_bank: worker exit codes {codes}")


if __name__ == "__main__":
    main()
