"""A bounded load run against the real server (loopback only): a few concurrent clients, a
fixed number of requests each. Checks that the only refusals are the designed 503s of a full
wait queue (with Retry-After), that health probes are answered meanwhile, and that a probe is
answered while an inference runs (the order of events, read from the server's own gauge).

Latency and resident memory under load are measured by ``scatterdet bench`` (its service
section: p50 / p95 per concurrency, resident memory after each burst and its verdict), not
bounded here: on a shared 2-core runner a bound on either measures the runner."""

from __future__ import annotations

import re
import threading
import time

import httpx

CLIENTS = 4  # > max_concurrency + queue = 3 of the test server: some 503s by design
REQUESTS_PER_CLIENT = 6
POSTS_TO_CATCH = 5  # detections tried, one at a time, to see a probe answered during one


def _metric(client, pattern: str) -> float:
    m = re.search(pattern + r" ([0-9.e+]+)$", client.get("/metrics").text, re.M)
    return float(m.group(1)) if m else 0.0


def _count_503(client) -> float:
    return _metric(client, r'^scatterdet_http_requests_total\{method="POST",route="/detect",'
                           r'status="503"\}')


def _running(client) -> float:
    return _metric(client, r"^scatterdet_inference_running")


def test_bounded_load_answers_only_the_designed_503s(server, request_of):
    req = request_of("jpg")
    files, data = req.files(), req.data()
    with httpx.Client(base_url=server.base_url) as c:
        refused_before = _count_503(c)

    results: list[httpx.Response] = []
    health: list[int] = []
    lock = threading.Lock()
    done = threading.Event()

    def client_loop():
        with httpx.Client(base_url=server.base_url, timeout=60.0) as c:
            for _ in range(REQUESTS_PER_CLIENT):
                r = c.post("/detect", files=files, data=data)
                with lock:
                    results.append(r)

    def health_loop():
        with httpx.Client(base_url=server.base_url, timeout=10.0) as c:
            while not done.is_set():
                health.append(c.get("/healthz").status_code)
                time.sleep(0.05)

    threads = [threading.Thread(target=client_loop) for _ in range(CLIENTS)]
    prober = threading.Thread(target=health_loop)
    prober.start()
    for t in threads:
        t.start()
    for t in threads:
        t.join(300)
    done.set()
    prober.join(30)

    assert len(results) == CLIENTS * REQUESTS_PER_CLIENT
    statuses = [r.status_code for r in results]
    assert set(statuses) <= {200, 503}, statuses
    for r in results:
        if r.status_code == 503:
            assert int(r.headers["retry-after"]) >= 1
            assert r.json()["type"] == "urn:scatterdet:problem:overloaded"
        else:
            assert r.json()["keyframes"], r.text
    # every 503 means max_concurrency + queue requests were admitted, and those are served
    assert statuses.count(200) >= server.settings["max_concurrency"] + server.settings["queue"]
    with httpx.Client(base_url=server.base_url) as c:
        assert _count_503(c) - refused_before == statuses.count(503)
    assert health and set(health) == {200}, health


def test_health_is_answered_while_an_inference_runs(server, request_of):
    """One detection at a time, and probes meanwhile: the server's inference gauge reads 1
    before a /healthz and again after its answer. Only that detection's job exists, and a
    job's gauge goes 1 -> 0 once, so the probe was answered while the inference ran (an event
    loop blocked by inference would answer only after the job, the gauge then 0)."""
    req = request_of()
    files, data = req.files(), req.data()
    caught = False
    with httpx.Client(base_url=server.base_url, timeout=60.0) as probe:
        for _ in range(POSTS_TO_CATCH):
            answers: list[httpx.Response] = []
            post = threading.Thread(target=lambda: answers.append(httpx.post(
                server.base_url + "/detect", files=files, data=data, timeout=60.0)))
            post.start()
            while post.is_alive() and not caught:
                before = _running(probe)
                answered = probe.get("/healthz").status_code == 200
                caught = before == 1 and answered and _running(probe) == 1
                time.sleep(0.005)
            post.join(60)
            assert answers and answers[0].status_code == 200
            if caught:
                break
    assert caught, f"no probe fell inside any of {POSTS_TO_CATCH} inferences"
