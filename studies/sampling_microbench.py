"""Bilinear sampling of F feature maps at P points, the core of point_features, two ways:
GridSample (what the graph used before it sampled only the pairs in view) and four row gathers +
a weighted sum (index arithmetic in the graph), over every frame x point pair, each in eager
PyTorch and in onnxruntime, each onnxruntime session in a fresh process so that its peak memory
is its own (the run's high-water mark above what the process held before it, onnxruntime's arena
off). Random maps and points; the two forms agree to float rounding (checked). For issue 13's
question of what an exported gather form would cost over all pairs; the shipped graph
(train/point_features.py) gathers only the pairs in view, and the bench's point_features rows
measure it.

    .venv/bin/python studies/sampling_microbench.py [--frames 50 --channels 57 --points 9609
        --threads 2 --repeats 5]
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path


def _modules():
    import torch
    import torch.nn.functional as fn

    class GridSampled(torch.nn.Module):
        """maps (F, C, h, w), grid (F, P, 2) in [-1, 1] -> (F, P, C), border padding."""

        def forward(self, maps, grid):
            out = fn.grid_sample(maps, grid.unsqueeze(1), mode="bilinear",
                                 padding_mode="border", align_corners=False)  # (F, C, 1, P)
            return out.squeeze(2).transpose(1, 2)

    class Gathered(torch.nn.Module):
        """The same samples from four row gathers of the flattened maps and their weights."""

        def forward(self, maps, grid):
            f, c, h, w = maps.shape
            x = (((grid[..., 0] + 1) * w - 1) / 2).clamp(0, w - 1)  # pixel coordinates
            y = (((grid[..., 1] + 1) * h - 1) / 2).clamp(0, h - 1)
            x0, y0 = x.floor(), y.floor()
            fx, fy = (x - x0).unsqueeze(2), (y - y0).unsqueeze(2)
            x0i, y0i = x0.long(), y0.long()
            x1i, y1i = (x0i + 1).clamp(max=w - 1), (y0i + 1).clamp(max=h - 1)
            base = torch.arange(f).unsqueeze(1) * (h * w)  # (F, 1)
            flat = maps.permute(0, 2, 3, 1).reshape(f * h * w, c)
            r0, r1 = base + y0i * w, base + y1i * w
            return ((flat[r0 + x0i] * (1 - fx) + flat[r0 + x1i] * fx) * (1 - fy)
                    + (flat[r1 + x0i] * (1 - fx) + flat[r1 + x1i] * fx) * fy)  # (F, P, C)

    return {"gridsample": GridSampled(), "gather": Gathered()}


def _inputs(frames: int, channels: int, points: int):
    import numpy as np

    rng = np.random.default_rng(0)
    maps = rng.standard_normal((frames, channels, 30, 40), dtype=np.float32)
    grid = rng.random((frames, points, 2), dtype=np.float32) * 2.2 - 1.1  # some off the map
    return maps, grid


def _onnx_child(path: str, args: argparse.Namespace) -> dict:
    """Time and peak memory of one session: the arena off and large blocks from mmap (set by
    the parent), so that each run allocates what it needs and gives it back; the peak is the
    run's high-water mark over the resident memory before it (bench.measure.MemoryProbe),
    after one warm-up run."""
    import onnxruntime as ort

    from bench.measure import MemoryProbe

    maps, grid = _inputs(args.frames, args.channels, args.points)
    opts = ort.SessionOptions()
    opts.intra_op_num_threads = args.threads
    opts.enable_cpu_mem_arena = False
    sess = ort.InferenceSession(path, opts, providers=["CPUExecutionProvider"])
    feed = {"maps": maps, "grid": grid}
    sess.run(None, feed)
    probe = MemoryProbe()
    probe.baseline()
    with probe.step("run"):
        sess.run(None, feed)
    t0 = time.perf_counter()
    for _ in range(args.repeats):
        sess.run(None, feed)
    return {"ms": (time.perf_counter() - t0) / args.repeats * 1e3,
            "peak_mib": probe.peak_mib["run"], "resettable": probe.resettable}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--frames", type=int, default=50)
    ap.add_argument("--channels", type=int, default=57, help="41 image + class, 16 surface")
    ap.add_argument("--points", type=int, default=9609)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--onnx-child", help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.onnx_child:
        print(json.dumps(_onnx_child(args.onnx_child, args)))
        return 0

    import numpy as np
    import torch

    torch.set_num_threads(args.threads)
    maps, grid = _inputs(args.frames, args.channels, args.points)
    tm, tg = torch.from_numpy(maps), torch.from_numpy(grid)
    mods = _modules()
    with torch.no_grad():
        ref = mods["gridsample"](tm, tg).numpy()
        err = float(np.abs(mods["gather"](tm, tg).numpy() - ref).max())
    rows = {"max_abs_difference": err}
    with tempfile.TemporaryDirectory() as tmp:
        for name, mod in mods.items():
            with torch.no_grad():
                mod(tm, tg)
                t0 = time.perf_counter()
                for _ in range(args.repeats):
                    mod(tm, tg)
            eager_ms = (time.perf_counter() - t0) / args.repeats * 1e3
            path = str(Path(tmp) / f"{name}.onnx")
            torch.onnx.export(mod, (tm, tg), path, input_names=["maps", "grid"],
                              output_names=["samples"], opset_version=18, dynamo=False,
                              dynamic_axes={"maps": {0: "frames"},
                                            "grid": {0: "frames", 1: "points"}})
            cmd = [sys.executable, __file__, "--onnx-child", path] + [
                f"--{k}={getattr(args, k)}" for k in ("frames", "channels", "points", "threads",
                                                      "repeats")]
            env = dict(os.environ, MALLOC_MMAP_THRESHOLD_="131072",
                       PYTHONPATH=str(Path(__file__).resolve().parents[1]))
            child = json.loads(subprocess.run(cmd, capture_output=True, text=True, check=True,
                                              env=env).stdout.splitlines()[-1])
            rows[name] = {"eager_ms": eager_ms, "onnxruntime_ms": child["ms"],
                          "onnxruntime_peak_mib": child["peak_mib"]}
    print(json.dumps({"frames": args.frames, "channels": args.channels, "points": args.points,
                      "threads": args.threads, **rows}, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
