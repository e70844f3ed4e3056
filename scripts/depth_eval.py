"""Depth errors of the image stage alone on a split (default val): AbsRel, RMSE, MAE and
delta<1.25 at the feature resolution, for one or more weights files; the learning curve of
stage 1 without running the 3D stages.

  .venv/bin/python scripts/depth_eval.py WEIGHTS [WEIGHTS ...] [--config RUN/config.json]
      [--data data/synth --split val --limit N --frames 50 --threads 2 --out depth.json]

The config (model size, image size) defaults to the config.json beside the first weights.
Every frame of a val scene up to ``--frames`` is used.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path


def depth_errors(weights: Path, config: Path, data: Path, limit: int | None,
                 frames: int, split: str = "val") -> dict:
    import torch

    from runtime.metrics import DepthErrors
    from runtime.preprocess import images_to_tensor
    from train.config import TrainConfig
    from train.data import build_cache, load_split
    from train.model import ScatterDet
    from train.trainer import load_weights

    cfg = TrainConfig.load(config)
    model = ScatterDet(cfg.model)
    load_weights(model, weights, strict=False)
    model.eval()
    scenes = load_split(build_cache(data, split, cfg.model))[:limit]
    errors = DepthErrors()
    with torch.no_grad():
        for s in scenes:
            n = min(frames, s.num_frames)
            depth = model.image(model._t(images_to_tensor(s.images[:n])))[0]
            errors.add(depth.squeeze(1).cpu().numpy(), s.depth[:n].astype("float32"))
    return {"weights": str(weights), "split": split, "scenes": len(scenes), **errors.summary()}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("weights", type=Path, nargs="+")
    ap.add_argument("--config", type=Path)
    ap.add_argument("--data", type=Path, default=Path("data/synth"))
    ap.add_argument("--split", default="val")
    ap.add_argument("--limit", type=int)
    ap.add_argument("--frames", type=int, default=50)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--out", type=Path, help="write the rows as JSON here")
    args = ap.parse_args()
    import torch

    torch.set_num_threads(args.threads)
    config = args.config or args.weights[0].parent / "config.json"
    if not config.exists():
        raise SystemExit(f"{config}: no such config (pass --config RUN/config.json)")
    rows = []
    for w in args.weights:
        row = depth_errors(w, config, args.data, args.limit, args.frames, args.split)
        print(json.dumps(row), flush=True)
        rows.append(row)
    if args.out:
        args.out.write_text(json.dumps(rows, indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
