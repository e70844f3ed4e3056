"""Time one stage-3 training step, end to end (the paper's stage 3: image stage, point stage,
backbone, head and their backward over 32 keyframes) against the cached step of the shipped
recipe (``train.feature_bank``: backbone and head only), side by side in one process.

    .venv/bin/python studies/step_time.py [--config models/scatterdet-synth-train/config.json]
        [--data data/synth] [--repeats 10] [--threads 2]

Both use the same model config, scenes and 2D-box augmentation; the steps alternate so that
machine noise falls on both alike. Prints the median seconds per step of each and the ratio.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import time
from pathlib import Path

import numpy as np
import torch


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--config", type=Path,
                    default=Path("models/scatterdet-synth-train/config.json"))
    ap.add_argument("--data", type=Path, default=Path("data/synth"))
    ap.add_argument("--repeats", type=int, default=10)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--scenes", type=int, default=6, help="training scenes to draw from")
    args = ap.parse_args()

    from train.config import TrainConfig
    from train.data import build_cache, load_cached, make_sample
    from train.feature_bank import bank_step, compute_draws
    from train.model import ScatterDet

    torch.set_num_threads(args.threads)
    cfg = TrainConfig.load(args.config)
    cache = build_cache(args.data, "train", cfg.model)
    scenes = [load_cached(p) for p in sorted(cache.glob("*.npz"))[: args.scenes]]
    torch.manual_seed(0)
    model = ScatterDet(cfg.model)
    rng = np.random.default_rng(0)
    model.eval()
    draws = [compute_draws(model, s, cfg, rng, [True])[0] for s in scenes]
    model.train()
    for m in model.image.modules():
        if isinstance(m, torch.nn.modules.batchnorm._BatchNorm):
            m.eval()
    full_opt = torch.optim.Adam(model.parameters(), lr=1e-5)
    head_params = [*model.backbone.parameters(), *model.proposal.parameters()]
    head_opt = torch.optim.Adam(head_params, lr=1e-5)
    e2e_cfg = dataclasses.replace(cfg, cache_draws=0)

    def end_to_end(i: int) -> None:
        sample = make_sample(scenes[i % len(scenes)], e2e_cfg.keyframes, rng, cfg=cfg.model,
                             jitter=cfg.box_jitter, drop=cfg.box_drop, spurious=cfg.box_spurious,
                             rotation=cfg.world_rotation)
        out = model.forward_sample(sample, "detect", rng, max_points=cfg.train_max_points)
        full_opt.zero_grad(set_to_none=True)
        out.loss.backward()
        full_opt.step()

    def cached(i: int) -> None:
        loss, _ = bank_step(model, draws[i % len(draws)], cfg, rng)
        head_opt.zero_grad(set_to_none=True)
        loss.backward()
        head_opt.step()

    times: dict[str, list[float]] = {"end_to_end": [], "cached": []}
    for i in range(args.repeats + 1):  # the first round warms up
        for name, fn in (("end_to_end", end_to_end), ("cached", cached)):
            t0 = time.perf_counter()
            fn(i)
            if i:
                times[name].append(time.perf_counter() - t0)
    med = {k: float(np.median(v)) for k, v in times.items()}
    print(json.dumps({"config": str(args.config), "threads": args.threads,
                      "repeats": args.repeats, "keyframes": cfg.keyframes,
                      "median_seconds": med, "ratio": med["end_to_end"] / med["cached"]},
                     indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
