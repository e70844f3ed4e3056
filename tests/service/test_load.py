"""A bounded load run against the real server (loopback only): a few concurrent clients, a
fixed number of requests each. Reports p50 / p95 latency of the served requests, checks that
the only refusals are the designed 503s of a full wait queue (with Retry-After), that health
checks stay fast meanwhile, and that the server's resident memory stays within a bound after
warm-up."""

from __future__ import annotations

import re
import threading
import time

import httpx
import numpy as np

CLIENTS = 4  # > max_concurrency + queue = 3 of the test server: some 503s by design
REQUESTS_PER_CLIENT = 6
WARMUP_REQUESTS = 3
RSS_GROWTH_BOUND = 100 * 1024 * 1024  # bytes the server may grow by under load
RSS_BOUND = 512 * 1024 * 1024  # bytes the server (tiny bundle) may hold at all
HEALTH_BOUND_S = 1.0


def _count_503(client) -> float:
    text = client.get("/metrics").text
    m = re.search(r'scatterdet_http_requests_total\{method="POST",route="/detect",'
                  r'status="503"\} ([0-9.e+]+)', text)
    return float(m.group(1)) if m else 0.0


def test_bounded_load_latency_memory_and_only_designed_503s(server, request_of, svc):
    req = request_of("jpg")
    files, data = req.files(), req.data()
    with httpx.Client(base_url=server.base_url, timeout=60.0) as c:
        for _ in range(WARMUP_REQUESTS):
            assert c.post("/detect", files=files, data=data).status_code == 200
        rss_warm = svc.rss_bytes(server.pid)
        refused_before = _count_503(c)

    results: list[tuple[int, float, httpx.Response]] = []
    health: list[float] = []
    lock = threading.Lock()
    done = threading.Event()

    def client_loop():
        with httpx.Client(base_url=server.base_url, timeout=60.0) as c:
            for _ in range(REQUESTS_PER_CLIENT):
                t0 = time.perf_counter()
                r = c.post("/detect", files=files, data=data)
                with lock:
                    results.append((r.status_code, time.perf_counter() - t0, r))

    def health_loop():
        with httpx.Client(base_url=server.base_url, timeout=10.0) as c:
            while not done.is_set():
                t0 = time.perf_counter()
                assert c.get("/healthz").status_code == 200
                health.append(time.perf_counter() - t0)
                time.sleep(0.05)

    t_start = time.perf_counter()
    threads = [threading.Thread(target=client_loop) for _ in range(CLIENTS)]
    prober = threading.Thread(target=health_loop)
    prober.start()
    for t in threads:
        t.start()
    for t in threads:
        t.join(300)
    done.set()
    prober.join(30)
    wall = time.perf_counter() - t_start
    rss_after = svc.rss_bytes(server.pid)

    assert len(results) == CLIENTS * REQUESTS_PER_CLIENT
    statuses = [s for s, _, _ in results]
    assert set(statuses) <= {200, 503}, statuses
    for status, _, r in results:
        if status == 503:
            assert int(r.headers["retry-after"]) >= 1
            assert r.json()["type"] == "urn:scatterdet:problem:overloaded"
    served = np.array([t for s, t, _ in results if s == 200])
    # every 503 means max_concurrency + queue requests were admitted, and those are served
    assert len(served) >= server.settings["max_concurrency"] + server.settings["queue"]
    with httpx.Client(base_url=server.base_url) as c:
        assert _count_503(c) - refused_before == statuses.count(503)

    p50, p95 = np.percentile(served, [50, 95])
    print(f"\nload: {CLIENTS} clients x {REQUESTS_PER_CLIENT} requests in {wall:.1f} s: "
          f"{len(served)} served, {statuses.count(503)} refused 503; served latency "
          f"p50 {p50 * 1e3:.0f} ms, p95 {p95 * 1e3:.0f} ms; healthz max "
          f"{max(health) * 1e3:.0f} ms over {len(health)} probes; server RSS "
          f"{rss_warm / 2**20:.0f} MiB after warm-up, {rss_after / 2**20:.0f} MiB after load")
    assert max(health) < HEALTH_BOUND_S
    assert rss_after - rss_warm < RSS_GROWTH_BOUND
    assert rss_after < RSS_BOUND
