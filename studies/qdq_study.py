"""Static INT8 (QDQ, per-channel weights) of one stage of a bundle, against its fp32 graph on
the same real stage inputs: the error of every output and the two graphs' times, interleaved.
The issue's suggestion beside the dynamic quantisation that ``scatterdet export --quantize``
does; this measures whether it pays before the export learns it.

    .venv/bin/python studies/qdq_study.py [--bundle models/scatterdet-synth]
        [--stage image_encoder] [--calibrate data/synth/train/synth_000000 ...]
        [--scene data/synth/val/synth_000301] [--rounds 9] [--threads 2]

Calibration: min / max of every activation over the stage inputs recorded from the
``--calibrate`` scenes (50 keyframes each); QUInt8 activations, QInt8 weights per channel.
"""

from __future__ import annotations

import argparse
import statistics
import tempfile
import time
from collections import Counter
from pathlib import Path

import numpy as np
import onnx
import onnxruntime as ort
from onnxruntime.quantization import (
    CalibrationDataReader,
    CalibrationMethod,
    QuantFormat,
    QuantType,
    quantize_static,
)
from onnxruntime.quantization.shape_inference import quant_pre_process

from bench.stages import record_stage_inputs
from sdk.detector import Detector, load_scene


class _Feeds(CalibrationDataReader):
    def __init__(self, feeds: list[dict[str, np.ndarray]]) -> None:
        self._it = iter(feeds)

    def get_next(self) -> dict[str, np.ndarray] | None:
        return next(self._it, None)


def _session(path: str, threads: int) -> ort.InferenceSession:
    so = ort.SessionOptions()
    so.intra_op_num_threads = threads
    return ort.InferenceSession(path, so, providers=["CPUExecutionProvider"])


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--bundle", default="models/scatterdet-synth")
    ap.add_argument("--stage", default="image_encoder")
    ap.add_argument("--calibrate", nargs="+", default=[
        "data/synth/train/synth_000000", "data/synth/train/synth_000007",
        "data/synth/train/synth_000019"])
    ap.add_argument("--scene", default="data/synth/val/synth_000301")
    ap.add_argument("--rounds", type=int, default=9)
    ap.add_argument("--threads", type=int, default=2)
    args = ap.parse_args()
    det = Detector(args.bundle, threads=args.threads)

    def inputs(scene: str) -> dict[str, np.ndarray]:
        return record_stage_inputs(det, load_scene(scene), 50).inputs[args.stage]

    calibration = [inputs(s) for s in args.calibrate]
    test = inputs(args.scene)
    src = str(Path(args.bundle) / f"{args.stage}.onnx")
    with tempfile.TemporaryDirectory() as tmp:
        pre, dst = f"{tmp}/pre.onnx", f"{tmp}/qdq.onnx"
        quant_pre_process(src, pre, skip_symbolic_shape=True)
        quantize_static(pre, dst, _Feeds(calibration), quant_format=QuantFormat.QDQ,
                        per_channel=True, activation_type=QuantType.QUInt8,
                        weight_type=QuantType.QInt8, calibrate_method=CalibrationMethod.MinMax,
                        op_types_to_quantize=["Conv", "MatMul", "Gemm"])
        ops = Counter(n.op_type for n in onnx.load(dst).graph.node)
        fp32, int8 = _session(src, args.threads), _session(dst, args.threads)
        feed = {i.name: test[i.name] for i in fp32.get_inputs()}
        names = [o.name for o in fp32.get_outputs()]
        for name, a, b in zip(names, fp32.run(None, feed), int8.run(None, feed)):
            print(f"{name}: mean |int8 - fp32| {float(np.abs(a - b).mean()):.4g} (mean |fp32| "
                  f"{float(np.abs(a).mean()):.4g}), max {float(np.abs(a - b).max()):.4g}")
        times: dict[str, list[float]] = {"fp32": [], "int8": []}
        for _ in range(args.rounds):
            for key, sess in (("fp32", fp32), ("int8", int8)):
                t = time.perf_counter()
                sess.run(None, feed)
                times[key].append((time.perf_counter() - t) * 1e3)
    a, b = statistics.median(times["fp32"]), statistics.median(times["int8"])
    print(f"{args.stage} on {args.scene}: fp32 {a:.1f} ms, QDQ int8 {b:.1f} ms (p50 of "
          f"{args.rounds} interleaved rounds, {args.threads} threads): fp32 / int8 = "
          f"{a / b:.2f}x; graph ops {dict(ops.most_common(6))}")


if __name__ == "__main__":
    main()
