"""The benchmark's memory load against a fresh ``scatterdet serve``, with the server's resident
memory read 1, 2, 3 and 4 s after each burst (the benchmark reads once, after 1 s).

    .venv/bin/python scripts/serve_memory.py [--bundle models/scatterdet-synth]
        [--import-service] [--bursts 6]

The scenes are the benchmark's (synth seeds 7100-7102, 50 frames of 320x240, generated once
into /tmp/serve_memory_scenes); bursts of 4 clients x 4 requests of 30 frames, as
``scatterdet bench``. ``--import-service`` imports ``service.inference`` in this (client)
process first, as the benchmark's service section does: that changed the clients' timing
enough that, while the server shrank its onnxruntime arena after every run, the readings
after bursts 3 and 6 were ~490-514 MiB in 7 of 8 runs (a 384 MiB arena region that a run's
outputs still held when it shrank), 250-272 otherwise. The server now runs without the arena
(``service.inference.SERVICE_CPU_MEM_ARENA``): 205 MiB after warm-up, 222-235 after every
burst, with the flag.
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--bundle", default="models/scatterdet-synth")
    ap.add_argument("--import-service", action="store_true")
    ap.add_argument("--bursts", type=int, default=6)
    ap.add_argument("--threads", type=int, default=2)
    args = ap.parse_args()
    if args.import_service:
        import service.inference  # noqa: F401 - the effect under study
    from sdk.bench import service as bench_service
    from sdk.bench.run import _generate

    root = Path("/tmp/serve_memory_scenes")
    root.mkdir(exist_ok=True)
    scenes = [root / f"bench_{7100 + i}_50f" for i in range(3)]
    if not all(s.exists() for s in scenes):
        scenes = [_generate(root, 7100 + i, 50, (320, 240)) for i in range(3)]
    requests = bench_service.load_requests(scenes, 30, 12)
    per_burst = 16
    with bench_service.running_server_process(
            args.bundle, args.threads, ("--queue", "16", "--timeout", "600")) as (base, proc):
        print(f"after warm-up: {bench_service.resident_mib(proc.pid):.0f} MiB")
        for b in range(args.bursts):
            batch = [requests[(b * per_burst + i) % len(requests)] for i in range(per_burst)]
            bench_service._run_clients(base, 4, batch)
            readings = []
            for _ in range(4):
                time.sleep(1.0)
                readings.append(bench_service.resident_mib(proc.pid))
            print(f"burst {b + 1}: " + ", ".join(f"{r:.0f}" for r in readings)
                  + " MiB after 1-4 s", flush=True)


if __name__ == "__main__":
    main()
