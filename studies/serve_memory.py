"""The benchmark's memory load against a fresh ``scatterdet serve``, with the server's resident
memory read 1, 2, 3 and 4 s after each burst (the benchmark reads once, after 1 s).

    .venv/bin/python studies/serve_memory.py [--bundle models/scatterdet-synth] [--bursts 6]

The scenes are the benchmark's (synth seeds 7100-7102, 50 frames of 320x240, generated once
into /tmp/serve_memory_scenes); bursts of 4 clients x 4 requests of 30 frames, as
``scatterdet bench`` (``bench.service.measure_memory_under_load``). While the server
shrank its onnxruntime arena after every run, the readings after bursts 3 and 6 were ~490-514
MiB in 7 of 8 runs (a 384 MiB arena region that a run's outputs still held when it shrank),
~235 otherwise. The server now runs without the arena
(``service.inference.SERVICE_CPU_MEM_ARENA``): 205 MiB after warm-up, 222-235 after every
burst.
"""

from __future__ import annotations

import argparse
from pathlib import Path


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--bundle", default="models/scatterdet-synth")
    ap.add_argument("--bursts", type=int, default=6)
    ap.add_argument("--threads", type=int, default=2)
    args = ap.parse_args()
    from bench import service as bench_service
    from bench.run import _generate

    root = Path("/tmp/serve_memory_scenes")
    root.mkdir(exist_ok=True)
    scenes = [root / f"bench_{7100 + i}_50f" for i in range(3)]
    if not all(s.exists() for s in scenes):
        scenes = [_generate(root, 7100 + i, 50, (320, 240)) for i in range(3)]
    requests = bench_service.load_requests(scenes, 30, 12)
    with bench_service.running_server_process(
            args.bundle, args.threads, ("--queue", "16", "--timeout", "600")) as (base, proc):
        load = bench_service.measure_memory_under_load(
            base, proc.pid, requests, bursts=args.bursts, clients=4, per_client=4, readings=4)
    print(f"after warm-up: {load['start_mib']:.0f} MiB")
    for b, burst in enumerate(load["readings_mib"]):
        print(f"burst {b + 1}: " + ", ".join(f"{r:.0f}" for r in burst) + " MiB after "
              f"{bench_service.SETTLE_S:g}-{len(burst) * bench_service.SETTLE_S:g} s")


if __name__ == "__main__":
    main()
