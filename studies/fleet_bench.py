"""Throughput of ``scatterdet batch``: the same generated scenes through ``--engine local``
with one worker and ``--engine ray`` with two actors, side by side in one run.

    .venv/bin/python studies/fleet_bench.py --out runs/fleet_bench     # 20 scenes, 50 frames

Each engine runs as its own ``scatterdet batch`` command on a fresh output folder (Ray
started by the command, on this machine). Reported per engine: the command's wall time, the
job's scenes per minute (its summary.json: processing time with the engine's start-up, Ray's
and the actors' included), the median per-scene time inside a worker (batch.json records), the
scenes per minute that gives per worker, and each worker's peak resident memory. Writes
OUT/report.json and prints a Markdown table. Needs the ``fleet`` extra.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import statistics
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

RUNS = (("local", 1), ("ray", 2))  # (engine, workers)


def run_engine(data: Path, out: Path, engine: str, workers: int) -> dict[str, Any]:
    cmd = [sys.executable, "-m", "sdk.cli", "batch", str(data), "--out", str(out),
           "--engine", engine, "--workers", str(workers), "--threads", "1", "--no-progress"]
    t0 = time.perf_counter()
    proc = subprocess.run(cmd, capture_output=True, text=True)
    wall = time.perf_counter() - t0
    if proc.returncode != 0:
        raise SystemExit(f"{' '.join(cmd)} exited {proc.returncode}:\n{proc.stderr[-3000:]}")
    summary = json.loads((out / "summary.json").read_text())
    records = [json.loads(p.read_text()) for p in sorted(out.glob("scenes/*/batch.json"))]
    seconds = [r["seconds"] for r in records]
    peaks: dict[str, float] = {}
    for r in records:  # peak RSS only grows: a worker's last record holds its peak
        peaks[r["worker"]] = max(peaks.get(r["worker"], 0.0), r["peak_rss_mib"])
    median = statistics.median(seconds)
    return {"engine": engine, "workers": workers, "command": " ".join(cmd[2:]),
            "command_wall_s": round(wall, 2), "job_s": summary["seconds"],
            "scenes": summary["processed"], "failed": summary["failed"],
            "job_scenes_per_min": summary["scenes_per_minute"],
            "median_scene_s": round(median, 3),
            "worker_scenes_per_min": round(60.0 / median, 2),
            "peak_rss_mib_per_worker": {w: round(m, 1) for w, m in sorted(peaks.items())},
            "summary_line": proc.stdout.strip().splitlines()[-1]}


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--out", type=Path, default=Path("runs/fleet_bench"))
    p.add_argument("--scenes", type=int, default=20)
    p.add_argument("--frames", type=int, default=50)
    p.add_argument("--size", default="320x240", help="WxH of the generated frames")
    p.add_argument("--seed", type=int, default=5)
    args = p.parse_args()

    from synth.generate import generate_dataset

    w, h = (int(v) for v in args.size.lower().split("x"))
    data = args.out / "data"
    if not (data / "train").is_dir() or len(list((data / "train").iterdir())) != args.scenes:
        generate_dataset(data, scenes=args.scenes, seed=args.seed, frames=args.frames,
                         size=(w, h), val_fraction=0.0, workers=2, progress=False)
    load_before = os.getloadavg()
    results = []
    for engine, workers in RUNS:
        out = args.out / f"{engine}_{workers}"
        shutil.rmtree(out, ignore_errors=True)
        results.append(run_engine(data / "train", out, engine, workers))
    report = {"cpus": os.cpu_count(), "load_average_before": [round(v, 2) for v in load_before],
              "load_average_after": [round(v, 2) for v in os.getloadavg()],
              "scenes": args.scenes, "frames": args.frames, "size": [w, h], "runs": results}
    (args.out / "report.json").write_text(json.dumps(report, indent=2) + "\n")

    print(f"{args.scenes} scenes of {args.frames} frames {w}x{h}, {os.cpu_count()} CPUs, load "
          f"average {load_before[0]:.2f} before, {report['load_average_after'][0]:.2f} after")
    print("| engine | workers | command wall s | job s | job scenes/min | median s/scene "
          "in a worker | scenes/min per worker | peak RSS per worker, MiB |")
    print("| --- | --- | --- | --- | --- | --- | --- | --- |")
    for r in results:
        peaks = ", ".join(f"{m:.0f}" for m in r["peak_rss_mib_per_worker"].values())
        print(f"| {r['engine']} | {r['workers']} | {r['command_wall_s']:.1f} | {r['job_s']:.1f} "
              f"| {r['job_scenes_per_min']:.1f} | {r['median_scene_s']:.2f} "
              f"| {r['worker_scenes_per_min']:.1f} | {peaks} |")
    print(f"report: {args.out / 'report.json'}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
