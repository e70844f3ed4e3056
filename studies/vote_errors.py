"""Where the votes go: per class, the distance of the on-object seeds to their object's
centre before and after voting (L1 over x, y, z, and the horizontal part alone), on cached
feature-bank draws, in the backbone's frame; plus how much of the horizontal offset a
rotation-equivariant linear fit on each point's geometry (normal, viewing direction) and on
the offsets to its neighbours' centroids (radii 0.2-1.2 m) would explain.

  .venv/bin/python studies/vote_errors.py WEIGHTS --config RUN/config.json --bank RUN/bank
      [--limit 20] [--out votes.json]

Seeds with a horizontal vote equal to the unmoved distance are not voting sideways at all.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np

RADII = (0.2, 0.4, 0.8, 1.2)


def centroid_offsets(points: np.ndarray) -> np.ndarray:
    """(P, len(RADII), 2): horizontal offset from each point to its neighbours' mean."""
    from scipy.spatial import cKDTree

    p = points.astype(np.float64)
    tree = cKDTree(p)
    out = []
    for r in RADII:
        nb = tree.query_ball_point(p, r)
        out.append(np.array([p[i].mean(0) for i in nb])[:, :2] - p[:, :2])
    return np.stack(out, axis=1)


def _linear_l1(x: np.ndarray, y: np.ndarray) -> float:
    """L1 (x + y) of the horizontal offsets y (N, 2) left after the best fit sum_j a_j x_j
    with one coefficient per feature for both axes (rotation-equivariant); x: (N, F, 2)."""
    a = np.concatenate([x[:, :, 0], x[:, :, 1]])
    b = np.concatenate([y[:, 0], y[:, 1]])
    coef, *_ = np.linalg.lstsq(a, b, rcond=None)
    r = b - a @ coef
    n = len(y)
    return float((np.abs(r[:n]) + np.abs(r[n:])).mean())


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("weights", type=Path)
    ap.add_argument("--config", type=Path, required=True)
    ap.add_argument("--bank", type=Path, required=True)
    ap.add_argument("--limit", type=int, default=20)
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--out", type=Path)
    args = ap.parse_args()
    import torch

    from runtime.boxes import move_boxes
    from train.config import TrainConfig
    from train.feature_bank import read_draws
    from train.losses import points_in_boxes
    from train.model import ScatterDet
    from train.trainer import load_weights

    torch.set_num_threads(args.threads)
    cfg = TrainConfig.load(args.config)
    model = ScatterDet(cfg.model)
    load_weights(model, args.weights, strict=False)
    model.eval()
    t = model._t
    names = cfg.model.classes
    rows: dict[str, list[np.ndarray]] = {c: [] for c in names}
    fit_x, fit_y = [], []
    files = sorted(args.bank.glob("*.npz"))[:args.limit]
    if not files:
        raise SystemExit(f"{args.bank}: no bank files")
    with torch.no_grad():
        for f in files:
            d = read_draws(f)[0]  # the first draw (with 2D boxes)
            v = model.votes(d.points, t(d.features.astype(np.float32)), d.geometry)
            frame = v.frame
            gt = move_boxes(d.gt_boxes, frame.motion)
            owner = points_in_boxes(t(v.seed_xyz), t(gt)).numpy()
            on = owner >= 0
            centre = gt[owner[on], :3]
            before = v.seed_xyz[on] - centre
            after = v.vote_xyz.numpy()[on] - centre
            labels = d.gt_labels[owner[on]]
            for li in np.unique(labels):
                s = labels == li
                rows[names[li]].append(np.stack([
                    np.abs(before[s]).sum(1), np.abs(after[s]).sum(1),
                    np.hypot(before[s, 0], before[s, 1]), np.hypot(after[s, 0], after[s, 1])], 1))
            pts = frame.points
            own_p = points_in_boxes(t(pts), t(gt)).numpy()
            on_p = own_p >= 0
            geo = [] if frame.geometry is None else [frame.geometry[on_p][:, None, 0:2],
                                                     frame.geometry[on_p][:, None, 3:5]]
            fit_x.append(np.concatenate([centroid_offsets(pts)[on_p], *geo], axis=1))
            fit_y.append((gt[own_p[on_p], :2] - pts[on_p, :2]).astype(np.float64))
    report: dict[str, object] = {"weights": str(args.weights), "bank": str(args.bank),
                                 "scenes": len(files), "classes": {}}
    print(f"{'class':10s} {'seeds':>7s} {'L1 before':>10s} {'L1 after':>9s} "
          f"{'horiz before':>13s} {'horiz after':>12s}")
    everything = []
    for name, parts in rows.items():
        if not parts:
            continue
        a = np.concatenate(parts)
        everything.append(a)
        m = a.mean(0)
        report["classes"][name] = {"seeds": len(a), "l1_before": m[0], "l1_after": m[1],
                                   "horizontal_before": m[2], "horizontal_after": m[3]}
        print(f"{name:10s} {len(a):7d} {m[0]:10.3f} {m[1]:9.3f} {m[2]:13.3f} {m[3]:12.3f}")
    m = np.concatenate(everything).mean(0)
    report["all"] = {"l1_before": m[0], "l1_after": m[1], "horizontal_before": m[2],
                     "horizontal_after": m[3]}
    print(f"{'all':10s} {'':7s} {m[0]:10.3f} {m[1]:9.3f} {m[2]:13.3f} {m[3]:12.3f}")
    x = np.concatenate(fit_x).astype(np.float64)
    y = np.concatenate(fit_y)
    k = len(RADII)
    fits = {"unmoved": float(np.abs(y).sum(1).mean()),
            "centroids": _linear_l1(x[:, :k], y),
            "normal_view": _linear_l1(x[:, k:], y) if x.shape[1] > k else None,
            "all": _linear_l1(x, y)}
    report["horizontal_linear_fit_l1"] = fits
    print("horizontal L1 (x + y) of the points' offsets, linear fit on:",
          json.dumps({k: None if v is None else round(v, 3) for k, v in fits.items()}))
    if args.out:
        args.out.write_text(json.dumps(report, indent=2, default=float))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
