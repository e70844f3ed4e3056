"""Latency of POST /detect against Detector.detect on the same scene, side by side in one run.

    .venv/bin/python scripts/service_latency.py SCENE_DIR [--bundle B] [--repeats 5]

Starts `scatterdet serve` on a free loopback port, posts the scene's frames and cameras
(every frame, as PNG, with its 2D boxes) REPEATS times, runs Detector.detect on the same
decoded frames REPEATS times in this process, alternating, and prints the medians and their
ratio. Loopback only; the server is stopped at the end.
"""

from __future__ import annotations

import argparse
import json
import socket
import statistics
import subprocess
import sys
import time
from pathlib import Path

import cv2
import httpx
import numpy as np

ROOT = Path(__file__).resolve().parents[1]


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("scene")
    ap.add_argument("--bundle", default=str(ROOT / "models" / "scatterdet-synth"))
    ap.add_argument("--repeats", type=int, default=5)
    args = ap.parse_args()

    from runtime.scene import read_scene
    from sdk import Detector

    scene = read_scene(args.scene)
    frames = scene.frames
    images = [f.color() for f in frames]
    files = []
    for i, img in enumerate(images):
        ok, buf = cv2.imencode(".png", np.ascontiguousarray(img[:, :, ::-1]))
        files.append(("frames", (f"{i}.png", buf.tobytes(), "image/png")))
    cameras = [{"K": f.K.tolist(), "pose": f.pose.tolist(),
                "boxes2d": [{"label": b.label, "bbox": list(b.bbox), "score": b.score}
                            for b in (f.boxes2d or ())]} for f in frames]
    sdk_frames = [{"image": img, "K": f.K, "pose": f.pose,
                   "boxes2d": [{"label": b.label, "bbox": list(b.bbox), "score": b.score}
                               for b in (f.boxes2d or ())]} for img, f in zip(images, frames)]

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    server = subprocess.Popen([str(ROOT / ".venv" / "bin" / "scatterdet"), "serve", "--bundle",
                               args.bundle, "--port", str(port), "--log-level", "warning"])
    base = f"http://127.0.0.1:{port}"
    try:
        with httpx.Client(timeout=120) as client:
            for _ in range(600):
                try:
                    if client.get(f"{base}/readyz").status_code == 200:
                        break
                except httpx.TransportError:
                    pass
                time.sleep(0.2)
            detector = Detector(args.bundle)
            http_ms, sdk_ms = [], []
            for _ in range(args.repeats + 1):  # the first round warms both up
                t0 = time.perf_counter()
                r = client.post(f"{base}/detect", files=files,
                                data={"cameras": json.dumps(cameras)})
                http_ms.append((time.perf_counter() - t0) * 1e3)
                if r.status_code != 200:
                    print(r.text, file=sys.stderr)
                    return 1
                t0 = time.perf_counter()
                detector.detect(sdk_frames)
                sdk_ms.append((time.perf_counter() - t0) * 1e3)
        h, s_ = statistics.median(http_ms[1:]), statistics.median(sdk_ms[1:])
        print(json.dumps({"scene": scene.scene_id, "frames": len(frames),
                          "repeats": args.repeats, "http_median_ms": round(h, 1),
                          "sdk_median_ms": round(s_, 1), "http_over_sdk": round(h / s_, 3),
                          "keyframes_used": len(r.json()["keyframes"])}))
    finally:
        server.terminate()
        server.wait(timeout=30)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
