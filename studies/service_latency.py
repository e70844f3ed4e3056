"""Latency of POST /detect against Detector.detect on the same scene, side by side in one run.

    .venv/bin/python studies/service_latency.py SCENE_DIR [--bundle B] [--repeats 5]

Starts `scatterdet serve` on a free loopback port, posts the scene's frames and cameras
(every frame, as PNG, with its 2D boxes) REPEATS times, runs Detector.detect on the same
decoded frames REPEATS times in this process, alternating, and prints the medians and their
ratio. Loopback only; the server is stopped at the end. The measurement is
``bench.service.measure_latency``, the one `scatterdet bench` reports in its section 7.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("scene")
    ap.add_argument("--bundle", default=str(ROOT / "models" / "scatterdet-synth"))
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--threads", type=int, help="onnxruntime threads (server and SDK alike)")
    args = ap.parse_args()

    from bench.service import measure_latency, running_server, scene_request
    from sdk import Detector

    req = scene_request(args.scene)
    with running_server(args.bundle, args.threads) as base:
        lat = measure_latency(base, Detector(args.bundle, threads=args.threads), req,
                              args.repeats)
    print(json.dumps({"scene": lat["scene"], "frames": lat["frames"], "repeats": args.repeats,
                      "http_median_ms": round(lat["http_ms"]["p50"], 1),
                      "sdk_median_ms": round(lat["sdk_ms"]["p50"], 1),
                      "http_over_sdk": round(lat["http_over_sdk"], 3),
                      "keyframes_used": lat["keyframes_used"]}))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
