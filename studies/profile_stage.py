"""onnxruntime's per-operator profile of one bundle stage on a real scene's inputs.

    python studies/profile_stage.py [--bundle models/scatterdet-synth] [--stage point_features]
        [--scene data/synth/val/synth_000301] [--runs 4] [--threads 2]
"""

from __future__ import annotations

import argparse
import collections
import json
import tempfile
from pathlib import Path

import onnxruntime as ort

from runtime.bundle import load_bundle
from runtime.pipeline import RecordingRunner
from sdk.detector import Detector, load_scene


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--bundle", default="models/scatterdet-synth")
    ap.add_argument("--stage", default="point_features")
    ap.add_argument("--scene", default="data/synth/val/synth_000301")
    ap.add_argument("--runs", type=int, default=4)
    ap.add_argument("--threads", type=int, default=2)
    args = ap.parse_args()
    bundle = load_bundle(args.bundle)
    det = Detector(bundle, threads=args.threads)
    rec = RecordingRunner(det.pipeline.runner)
    det.pipeline.runner = rec
    det.detect(load_scene(args.scene))
    feed = rec.inputs[args.stage]
    print({k: tuple(v.shape) for k, v in feed.items()})
    so = ort.SessionOptions()
    so.enable_profiling = True
    so.profile_file_prefix = str(Path(tempfile.mkdtemp()) / "ort")
    so.intra_op_num_threads = args.threads
    sess = ort.InferenceSession(str(bundle.root / bundle.stages[args.stage].file), so,
                                providers=["CPUExecutionProvider"])
    for _ in range(args.runs):
        sess.run(None, feed)
    events = json.loads(Path(sess.end_profiling()).read_text())
    per_op: collections.Counter[str] = collections.Counter()
    for e in events:
        if e.get("cat") == "Node" and e["name"].endswith("_kernel_time"):
            per_op[e["args"]["op_name"]] += e["dur"]
    total = sum(per_op.values())
    for op, us in per_op.most_common(12):
        print(f"{op:20s} {us / args.runs / 1000:8.1f} ms per run {100 * us / total:5.1f}%")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
