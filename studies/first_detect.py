"""The first ``Detector.detect`` of a fresh install beside the second, without and with
``scatterdet warmup`` before it: what numba's compile of the glue's kernels costs the first
call, and what the warm-up leaves of it.

    .venv/bin/python studies/first_detect.py [--scene data/synth/val/synth_000300]
        [--bundle models/scatterdet-synth] [--threads 2]

Each case runs in fresh processes on an empty numba cache of its own (``NUMBA_CACHE_DIR`` in a
temporary folder: numba then neither reads nor writes ``runtime/__pycache__``, as on a fresh
install). Case 1: one process loads the detector and times two detects. Case 2: ``scatterdet
warmup`` in one process, then the same two detects in the next. Prints one JSON line per case.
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

ROOT = Path(__file__).resolve().parents[1]
CHILD = """
import json, sys, time
t0 = time.perf_counter()
from sdk.detector import Detector
det = Detector({bundle!r}, threads={threads})
t1 = time.perf_counter()
first = det.detect({scene!r})
t2 = time.perf_counter()
second = det.detect({scene!r})
t3 = time.perf_counter()
print(json.dumps({{"load_s": t1 - t0, "first_detect_s": t2 - t1, "second_detect_s": t3 - t2,
                  "first_steps_ms": {{k: round(v) for k, v in first.timings.items()}}}}))
"""


def _run(cmd: list[str], cache: str) -> tuple[float, str]:
    env = {**os.environ, "NUMBA_CACHE_DIR": cache,
           "PYTHONPATH": os.pathsep.join([str(ROOT), os.environ.get("PYTHONPATH", "")])}
    t0 = time.perf_counter()
    out = subprocess.run(cmd, cwd=ROOT, env=env, capture_output=True, text=True, check=True)
    return time.perf_counter() - t0, out.stdout


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--scene", default="data/synth/val/synth_000300")
    ap.add_argument("--bundle", default="models/scatterdet-synth")
    ap.add_argument("--threads", type=int, default=2)
    args = ap.parse_args()
    child = [sys.executable, "-c", CHILD.format(bundle=args.bundle, scene=args.scene,
                                                threads=args.threads)]
    with tempfile.TemporaryDirectory() as cache:
        _, out = _run(child, cache)
        print(json.dumps({"case": "no warmup", **json.loads(out.splitlines()[-1])}))
    with tempfile.TemporaryDirectory() as cache:
        warm_s, warm_out = _run([sys.executable, "-m", "sdk.cli", "warmup", "--quiet"], cache)
        _, out = _run(child, cache)
        print(json.dumps({"case": "after scatterdet warmup", "warmup_process_s": warm_s,
                          "warmup": warm_out.splitlines()[-1],
                          **json.loads(out.splitlines()[-1])}))


if __name__ == "__main__":
    main()
