"""The plane sweep of this tree against another checkout's, interleaved on the same inputs:
is the fused depth the same, and how long does each take?

    git worktree add /tmp/old HEAD~1
    .venv/bin/python studies/sweep_ab.py /tmp/old models/scatterdet-synth \\
        --scenes data/synth/val:20 [--rounds 5] [--threads 2]

Every scene's keyframes (``Detector.prepare``, at most 50) go through the bundle's image
encoder once; then, in ``--rounds`` interleaved rounds, ``runtime.mvdepth.multiview_depth``
of each tree runs on that monocular depth with the bundle's ``multiview_depth`` parameters.
The other tree's module is loaded from its file under another name (it imports the rest of
``runtime`` from this tree). Prints per scene the largest depth difference, whether the
confident cells agree, and both p50 times; then the p50 over every scene and round, and the
ratio.
"""

from __future__ import annotations

import argparse
import importlib.util
import os
import sys
import time
from pathlib import Path

os.environ.setdefault("OMP_NUM_THREADS", "1")

import numpy as np  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from runtime import mvdepth  # noqa: E402
from runtime.scene import read_scene  # noqa: E402
from sdk.detector import Detector  # noqa: E402
from studies.mvdepth_params import scene_set  # noqa: E402


def load_other(tree: Path):  # noqa: ANN201 (a module)
    """The other checkout's ``runtime/mvdepth.py`` as module ``other_mvdepth``."""
    spec = importlib.util.spec_from_file_location("other_mvdepth",
                                                  tree / "runtime" / "mvdepth.py")
    if spec is None or spec.loader is None:
        raise SystemExit(f"{tree}: no runtime/mvdepth.py")
    module = importlib.util.module_from_spec(spec)
    sys.modules["other_mvdepth"] = module  # dataclasses look their module up there
    spec.loader.exec_module(module)
    return module


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("other", type=Path, help="the other checkout's root")
    ap.add_argument("bundle", type=Path)
    ap.add_argument("--scenes", default="data/synth/val:20", help="DIR[:N]")
    ap.add_argument("--frames", type=int, default=50)
    ap.add_argument("--rounds", type=int, default=5)
    ap.add_argument("--threads", type=int, default=2, help="the sweep's threads")
    args = ap.parse_args()
    other = load_other(args.other)
    detector = Detector(args.bundle, threads=args.threads)
    params = detector.pipeline.multiview_depth
    if params is None:
        raise SystemExit(f"{args.bundle}: the bundle has no multiview_depth section")
    other_params = other.MultiViewDepthParams.from_mapping(params.to_mapping())
    _, scenes = scene_set(f"x={args.scenes}")
    times: dict[str, list[float]] = {"this": [], "other": []}
    print("| scene | max abs depth difference (m) | confident cells equal | this p50 ms | "
          "other p50 ms |")
    print("| --- | --- | --- | --- | --- |")
    for path in scenes:
        net = detector.prepare(read_scene(path), max_frames=args.frames)
        mono = detector.pipeline.encode([net.images]).outputs["depth"]
        inputs = (mono, net.images, net.K_net, net.poses)
        trees = {"this": (mvdepth, params), "other": (other, other_params)}
        # the first call of each is also the warm-up (it compiles once)
        out = {k: mod.multiview_depth(*inputs, p, args.threads) for k, (mod, p) in trees.items()}
        mine: dict[str, list[float]] = {"this": [], "other": []}
        for r in range(args.rounds):
            for k in (("this", "other") if r % 2 == 0 else ("other", "this")):
                mod, p = trees[k]
                t0 = time.perf_counter()
                mod.multiview_depth(*inputs, p, args.threads)
                mine[k].append((time.perf_counter() - t0) * 1e3)
        for k in mine:
            times[k] += mine[k]
        diff = float(np.abs(out["this"].depth - out["other"].depth).max())
        same = bool((out["this"].confident == out["other"].confident).all())
        print(f"| {path.name} | {diff:.3g} | {same} | {np.median(mine['this']):.1f} | "
              f"{np.median(mine['other']):.1f} |", flush=True)
    p50 = {k: float(np.median(v)) for k, v in times.items()}
    print(f"\np50 over {len(scenes)} scenes x {args.rounds} rounds: this {p50['this']:.1f} ms, "
          f"other {p50['other']:.1f} ms, other / this {p50['other'] / p50['this']:.2f}x")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
