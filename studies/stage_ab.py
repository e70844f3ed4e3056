"""One stage of two bundles side by side on the same real stage inputs: interleaved timed runs
(p50 of each, and their ratio) and the largest difference of their outputs. For changes to a
stage's graph: run it with the bundle before (e.g. `git show REV:models/...` into a folder) and
after.

    .venv/bin/python studies/stage_ab.py BUNDLE_A BUNDLE_B [--stage point_features]
        [--scene data/synth/val/synth_000301 ...] [--rounds 7] [--threads 2] [--frames 50]
"""

from __future__ import annotations

import argparse
import statistics
import time

import numpy as np
import onnxruntime as ort

from bench.stages import record_stage_inputs
from sdk.detector import Detector, load_scene


def _session(bundle_dir: str, stage: str, threads: int) -> ort.InferenceSession:
    so = ort.SessionOptions()
    so.intra_op_num_threads = threads
    so.inter_op_num_threads = 1
    return ort.InferenceSession(f"{bundle_dir}/{stage}.onnx", so,
                                providers=["CPUExecutionProvider"])


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("bundle_a")
    ap.add_argument("bundle_b")
    ap.add_argument("--stage", default="point_features")
    ap.add_argument("--scene", nargs="+", default=["data/synth/val/synth_000301"])
    ap.add_argument("--rounds", type=int, default=7)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--frames", type=int, default=50, help="keyframes per scene")
    args = ap.parse_args()
    det = Detector(args.bundle_a, threads=args.threads)
    sessions = {name: _session(b, args.stage, args.threads)
                for name, b in (("A", args.bundle_a), ("B", args.bundle_b))}
    for scene_path in args.scene:
        feed = record_stage_inputs(det, load_scene(scene_path), args.frames).inputs[args.stage]
        outs = {}
        times: dict[str, list[float]] = {"A": [], "B": []}
        for name, sess in sessions.items():  # warm-up, and the outputs compared
            outs[name] = sess.run(None, {i.name: feed[i.name] for i in sess.get_inputs()})
        for _ in range(args.rounds):
            for name, sess in sessions.items():
                f = {i.name: feed[i.name] for i in sess.get_inputs()}
                t = time.perf_counter()
                sess.run(None, f)
                times[name].append((time.perf_counter() - t) * 1e3)
        diff = max(float(np.abs(a - b).max()) for a, b in zip(outs["A"], outs["B"]))
        a, b = statistics.median(times["A"]), statistics.median(times["B"])
        sizes = ", ".join(f"{k} {'x'.join(map(str, v.shape))}" for k, v in feed.items())
        print(f"{scene_path} ({sizes}): {args.stage} A {a:.1f} ms, B {b:.1f} ms p50 of "
              f"{args.rounds} interleaved rounds, {args.threads} threads: A / B = {a / b:.2f}x; "
              f"largest output difference {diff:.2e}")


if __name__ == "__main__":
    main()
