"""Scheduling and failure paths in process, with fake detectors whose timing the tests
control: the wait queue (503 + Retry-After), the deadline (504), the shutdown (503), a request
cancelled or its client gone while its job waits, readiness during and after the warm-up, and
the 500 handler that only genuine bugs reach. No test times the service: each holds the order
of events (an answer given while a job is still held) instead."""

from __future__ import annotations

import asyncio
import json
import logging
import os
import socket
import sys
import threading
import time
import warnings

import httpx
import numpy as np
import pytest
import uvicorn

from runtime.scene import CLASSES
from sdk.detector import DetectionResult
from service.app import create_app
from service.limits import ServiceSettings
from service.problems import NotAcceptable
from service.routes_detect import GLB, JSON, negotiate

PROBLEM = "application/problem+json"


class FakeDetector:
    """A detector whose detect() calls ``behaviour(call_number)`` and returns nothing."""

    classes = CLASSES
    model_info = {"name": "fake", "version": "0"}

    def __init__(self, behaviour=None):
        self.behaviour = behaviour
        self.calls = 0

    def detect(self, scene, *, use_2d_boxes=True, max_frames=None, score_threshold=None,
               seed=0):
        self.calls += 1
        if self.behaviour is not None:
            self.behaviour(self.calls)
        return DetectionResult(detections=(), points=np.zeros((0, 3), np.float32),
                               surface_scores=np.zeros(0, np.float32),
                               keyframes=tuple(f.frame_id for f in getattr(scene, "frames", ())),
                               frames=(), skipped=(),
                               timings={"total": 1.0}, model=dict(self.model_info),
                               used_2d_boxes=False)


@pytest.fixture(scope="module")
def tiny_request(svc):
    """Two 32x24 PNG frames with valid cameras: (files, data) for POST /detect."""
    rng = np.random.default_rng(0)
    images = [svc.encode_image(rng.integers(0, 255, (24, 32, 3), dtype=np.uint8))
              for _ in range(2)]
    K = [[30.0, 0.0, 16.0], [0.0, 30.0, 12.0], [0.0, 0.0, 1.0]]
    cameras = [{"K": K, "pose": np.eye(4).tolist()} for _ in images]
    files = [("frames", (f"{i}.png", b, "image/png")) for i, b in enumerate(images)]
    return files, {"cameras": json.dumps(cameras)}


def TestClient(app, **kwargs):  # noqa: N802 - starlette's TestClient, its httpx warning muted
    with warnings.catch_warnings():
        warnings.filterwarnings("ignore", message="Using `httpx` with `starlette.testclient`")
        from fastapi.testclient import TestClient as _TestClient
    return _TestClient(app, **kwargs)


def _client(detector, **settings):
    return TestClient(create_app(detector, ServiceSettings(**settings)),
                      raise_server_exceptions=False)


def _wait_for(predicate, timeout=10.0):
    t0 = time.monotonic()
    while not predicate():
        if time.monotonic() - t0 > timeout:
            raise AssertionError("condition not reached")
        time.sleep(0.01)


def test_full_wait_queue_answers_503_with_retry_after(tiny_request):
    release = threading.Event()
    detector = FakeDetector(lambda n: release.wait(10))
    with _client(detector, max_concurrency=1, queue=1, warmup=False) as client:
        state = client.app.state.service
        files, data = tiny_request
        results = []
        threads = [threading.Thread(target=lambda: results.append(
            client.post("/detect", files=files, data=data))) for _ in range(2)]
        for t in threads:
            t.start()
        _wait_for(lambda: state.limiter.running == 1 and state.limiter.waiting == 1)
        r = client.post("/detect", files=files, data=data)
        assert r.status_code == 503
        assert r.headers["content-type"] == PROBLEM
        assert int(r.headers["retry-after"]) >= 1
        body = r.json()
        assert body["type"] == "urn:scatterdet:problem:overloaded"
        assert body["retry_after"] == int(r.headers["retry-after"])
        assert client.get("/healthz").status_code == 200  # the loop is free meanwhile
        release.set()
        for t in threads:
            t.join(10)
        assert [x.status_code for x in results] == [200, 200]
        assert client.post("/detect", files=files, data=data).status_code == 200


def test_deadline_answers_504_and_the_slot_is_held_until_the_work_ends(tiny_request):
    release = threading.Event()
    detector = FakeDetector(lambda n: release.wait(10))
    with _client(detector, max_concurrency=1, queue=1, timeout=0.2, warmup=False) as client:
        state = client.app.state.service
        files, data = tiny_request
        try:
            running = client.post("/detect", files=files, data=data)
            # answered at the deadline, not when the work ends: the job waits for `release`,
            # which nothing has set yet
            assert running.status_code == 504
            assert running.headers["content-type"] == PROBLEM
            assert "while running inference" in running.json()["detail"]
            assert state.limiter.running == 1  # the abandoned job keeps its slot
            waiting = client.post("/detect", files=files, data=data)
            assert waiting.status_code == 504
            assert "waiting for inference" in waiting.json()["detail"]
            assert detector.calls == 1 and state.limiter.running == 1
        finally:
            release.set()
        _wait_for(lambda: state.limiter.running == 0 and state.limiter.waiting == 0)
        assert detector.calls == 1  # the job that never started was dropped


def test_shutdown_answers_503_to_the_waiting_and_the_new_requests(tiny_request):
    """While the app shuts down (the end of its lifespan waits for the running job), the
    request whose job waits for a slot and one that arrives meanwhile are answered 503 with
    Retry-After, and the waiting job is dropped, never run."""
    release = threading.Event()
    detector = FakeDetector()
    client = _client(detector, max_concurrency=1, queue=1, warmup=False)
    files, data = tiny_request
    results: dict[str, object] = {}

    def post(name):
        results[name] = client.post("/detect", files=files, data=data)

    client.__enter__()
    limiter = client.app.state.service.limiter
    closer = threading.Thread(target=client.__exit__, args=(None, None, None))
    try:
        running = limiter.submit(lambda: release.wait(10))  # the one slot, busy
        waiter = threading.Thread(target=post, args=("waiting",))
        waiter.start()
        _wait_for(lambda: limiter.waiting == 1)
        closer.start()
        waiter.join(10)
        post("new")  # the shutdown still waits for the running job: the app still answers
        for name in ("waiting", "new"):
            r = results[name]
            assert r.status_code == 503, (name, r.text)
            assert r.headers["content-type"] == PROBLEM and r.headers["retry-after"] == "1"
            assert r.json()["detail"] == "the service is shutting down"
        assert not running.done()
    finally:
        release.set()
        if closer.ident is None:  # failed before the shutdown began
            closer.start()
        closer.join(10)
    assert running.result().value is True and detector.calls == 0


def _in_own_loop(coro_fn):
    """asyncio.run(coro_fn()) in a thread of its own (another test's loop may hold this one);
    its result, or its exception raised here."""
    out: dict = {}

    def run() -> None:
        try:
            out["value"] = asyncio.run(coro_fn())
        except BaseException as e:  # noqa: BLE001 - handed to the test's thread
            out["error"] = e

    t = threading.Thread(target=run)
    t.start()
    t.join(30)
    assert not t.is_alive()
    if "error" in out:
        raise out["error"]
    return out["value"]



def test_a_request_cancelled_while_its_job_waits_drops_the_job():
    """The request's task cancelled (its client gone, the server stopping) while its job
    waits for a slot: the job is dropped, never run, and frees its place in the queue at
    once; the cancellation reaches the request as such, not as an answer."""
    from service.inference import InferenceLimiter

    limiter = InferenceLimiter(1, 1)
    gate = threading.Event()
    ran: list[int] = []

    async def scenario():
        running = limiter.submit(lambda: gate.wait(10))
        task = asyncio.ensure_future(limiter.run(lambda: ran.append(1), time.monotonic() + 30))
        while limiter.waiting != 1:
            await asyncio.sleep(0.01)
        task.cancel()
        with pytest.raises(asyncio.CancelledError):
            await task
        assert limiter.waiting == 0 and not limiter.full
        gate.set()
        await asyncio.wrap_future(running)

    try:
        _in_own_loop(scenario)
    finally:
        gate.set()
        limiter.shutdown()
    assert ran == []


def test_a_client_that_disconnects_while_queued_has_its_job_dropped(tiny_request):
    """A real uvicorn server (in this process, over loopback) with its one slot busy: a client
    sends a whole request, waits until its job is queued, and closes the connection. Its job
    must not run once the slot frees (no CPU spent on an answer nobody reads)."""
    detector = FakeDetector()
    app = create_app(detector, ServiceSettings(max_concurrency=1, queue=1, warmup=False))
    limiter = app.state.service.limiter
    listener = socket.create_server(("127.0.0.1", 0))
    port = listener.getsockname()[1]
    server = uvicorn.Server(uvicorn.Config(app, log_level="warning"))
    serving = threading.Thread(target=server.run, kwargs={"sockets": [listener]})
    serving.start()
    gate = threading.Event()
    try:
        _wait_for(lambda: server.started)
        busy = limiter.submit(lambda: gate.wait(10))  # the one slot
        files, data = tiny_request
        req = httpx.Request("POST", f"http://127.0.0.1:{port}/detect", files=files, data=data)
        body = req.read()
        head = (f"POST /detect HTTP/1.1\r\nHost: 127.0.0.1\r\nContent-Type: "
                f"{req.headers['content-type']}\r\nContent-Length: {len(body)}\r\n\r\n")
        with socket.create_connection(("127.0.0.1", port)) as client:
            client.sendall(head.encode() + body)
            _wait_for(lambda: limiter.waiting == 1)
        _wait_for(lambda: not server.server_state.connections)  # the server saw it go
        # and the service dropped the job while the slot was still busy: the connection
        # leaves the server's set before its disconnect reaches the request on the event
        # loop, so freeing the slot at once would race that (it failed so under load)
        _wait_for(lambda: limiter.waiting == 0)
        assert limiter.running == 1
        gate.set()
        busy.result(10)
        _wait_for(lambda: limiter.running == 0 and limiter.waiting == 0)
        assert detector.calls == 0
    finally:
        gate.set()
        server.should_exit = True
        serving.join(20)


def test_genuine_bug_is_a_logged_problem_500(tiny_request, caplog):
    def boom(n):
        raise RuntimeError("secret internal detail")

    with _client(FakeDetector(boom), warmup=False) as client:
        files, data = tiny_request
        with caplog.at_level(logging.ERROR, logger="scatterdet.service"):
            r = client.post("/detect", files=files, data=data)
        assert r.status_code == 500
        assert r.headers["content-type"] == PROBLEM
        assert r.json()["type"] == "urn:scatterdet:problem:internal-error"
        assert "secret" not in r.text
        assert any("unhandled error" in rec.message and rec.exc_info for rec in caplog.records)
        assert client.get("/healthz").status_code == 200


def test_not_ready_until_the_warmup_inference_ran(tiny_request):
    release = threading.Event()
    detector = FakeDetector(lambda n: release.wait(10) if n == 1 else None)
    with _client(detector) as client:
        files, data = tiny_request
        r = client.get("/readyz")
        assert r.status_code == 503 and r.json()["status"] == "not_ready"
        assert "still running" in r.json()["reason"]
        assert client.get("/healthz").status_code == 200
        d = client.post("/detect", files=files, data=data)
        assert d.status_code == 503
        assert d.json()["type"] == "urn:scatterdet:problem:not-ready"
        release.set()
        _wait_for(lambda: client.get("/readyz").status_code == 200)
        assert detector.calls == 1
        assert client.post("/detect", files=files, data=data).status_code == 200


def test_failed_warmup_keeps_the_service_not_ready(tiny_request):
    def fail(n):
        raise RuntimeError("session broke")

    with _client(FakeDetector(fail)) as client:
        _wait_for(lambda: client.get("/readyz").json().get("reason", "").startswith(
            "warm-up inference failed"))
        assert client.get("/readyz").status_code == 503
        files, data = tiny_request
        assert client.post("/detect", files=files, data=data).status_code == 503


def test_warmup_runs_the_real_pipeline_on_a_synthetic_scene(local_detector):
    with TestClient(create_app(local_detector)) as client:
        _wait_for(lambda: client.get("/readyz").status_code == 200, timeout=60)
        assert client.get("/readyz").json()["warmup_ms"] > 0


@pytest.mark.parametrize("accept, expected", [
    (None, JSON), ("", JSON), ("*/*", JSON), ("application/json", JSON),
    ("model/gltf-binary", GLB), ("model/*", GLB),
    ("model/gltf-binary, application/json;q=0.5", GLB),
    ("application/json;q=0.2, model/gltf-binary;q=0.9", GLB),
    ("*/*;q=0.1, model/gltf-binary;q=0", JSON),
    ("text/html, */*;q=0.01", JSON),
])
def test_negotiate_picks_the_preferred_response_type(accept, expected):
    assert negotiate(accept) == expected


@pytest.mark.parametrize("accept", ["text/html", "application/json;q=0, image/png",
                                    "*/*;q=0"])
def test_negotiate_refuses_what_it_cannot_give(accept):
    with pytest.raises(NotAcceptable):
        negotiate(accept)


@pytest.mark.parametrize("bad", [{"max_frames": 0}, {"queue": -1}, {"timeout": 0},
                                 {"timeout": float("nan")}, {"max_body_bytes": 1.5},
                                 {"warmup": 1}, {"max_concurrency": True}])
def test_settings_refuse_unsafe_values(bad):
    with pytest.raises(ValueError):
        ServiceSettings(**bad)


def test_settings_round_trip_and_refuse_unknown_names():
    s = ServiceSettings(max_frames=7, timeout=2.5)
    assert ServiceSettings.from_dict(s.to_dict()) == s
    with pytest.raises(ValueError, match="unknown service settings"):
        ServiceSettings.from_dict({"max_franes": 3})


def test_concurrent_inferences_each_report_their_own_skipped_frames(local_detector, scene,
                                                                    svc):
    def request_with_nan_pose(index):
        req = svc.scene_request(scene)
        req.cameras[index]["pose"] = [[float("nan")] * 4 for _ in range(4)]
        return index, req.files(), req.data()

    cases = [request_with_nan_pose(i) for i in (1, 3, 1, 3)]
    with TestClient(create_app(local_detector, ServiceSettings(
            max_concurrency=2, queue=4, warmup=False))) as client:
        results = {}

        def post(k, files, data):
            results[k] = client.post("/detect", files=files, data=data)

        threads = [threading.Thread(target=post, args=(k, files, data))
                   for k, (_, files, data) in enumerate(cases)]
        for t in threads:
            t.start()
        for t in threads:
            t.join(120)
    for k, (index, _, _) in enumerate(cases):
        assert results[k].status_code == 200, results[k].text
        assert results[k].json()["warnings"] == [
            f"frame {index}.pose holds NaN or inf; frame skipped"]
        assert index not in results[k].json()["keyframes"]


def _resident_mib() -> float:
    with open("/proc/self/statm") as f:
        return int(f.read().split()[1]) * os.sysconf("SC_PAGE_SIZE") / 2**20


def test_release_free_memory_returns_freed_heap_pages_to_the_system():
    from service.inference import release_free_memory

    if not sys.platform.startswith("linux"):
        pytest.skip("glibc's malloc_trim")
    release_free_memory()
    before = _resident_mib()
    # 200 MiB in blocks below glibc's mmap threshold come from the heap; keeping one block in
    # 64 alive pins the heap's top, so free() alone cannot shrink it
    blocks = [bytearray(64 * 1024) for _ in range(3200)]
    keep = blocks[::64]
    del blocks
    held = _resident_mib()
    assert held > before + 150
    assert release_free_memory()
    assert _resident_mib() < held - 150
    del keep


def test_the_pool_trims_the_heap_only_when_idle():
    from service.inference import InferenceLimiter

    limiter = InferenceLimiter(1, 2, trim_memory=True)
    quiet = InferenceLimiter(1, 2)
    gate = threading.Event()
    try:
        assert limiter.submit(lambda: 1).result().value == 1
        assert limiter.trim_if_idle() and limiter.trims == 1
        busy = limiter.submit(gate.wait)
        assert not limiter.trim_if_idle()  # a job runs: no collection under its feet
        gate.set()
        busy.result()
        assert limiter.trim_if_idle() and limiter.trims == 2
        quiet.submit(lambda: 1).result()
        assert not quiet.trim_if_idle() and quiet.trims == 0
    finally:
        gate.set()
        limiter.shutdown()
        quiet.shutdown()
    assert ServiceSettings().trim_memory is True
    with pytest.raises(ValueError, match="trim_memory must be a bool"):
        ServiceSettings(trim_memory=1)


def test_a_detect_response_trims_the_idle_service_after_it_is_sent(tiny_request):
    with _client(FakeDetector(), warmup=False) as client:
        limiter = client.app.state.service.limiter
        files, data = tiny_request
        assert client.post("/detect", files=files, data=data).status_code == 200
        assert limiter.trims == 1
    with _client(FakeDetector(), warmup=False, trim_memory=False) as client:
        assert client.post("/detect", files=files, data=data).status_code == 200
        assert client.app.state.service.limiter.trims == 0


class _Receive:
    """A request whose client is gone after ``after`` seconds (never when None)."""

    def __init__(self, after):
        self.after = after

    async def receive(self):
        if self.after is None:
            await asyncio.sleep(3600)
        await asyncio.sleep(self.after)
        return {"type": "http.disconnect"}


def test_unless_disconnected_cancels_the_work_of_a_gone_client_and_keeps_a_finished_one():
    from service.routes_detect import ClientGone, unless_disconnected

    cancelled: list[bool] = []

    async def slow():
        try:
            await asyncio.sleep(10)
        except asyncio.CancelledError:
            cancelled.append(True)
            raise
        return "late"

    async def gone_first():
        return await unless_disconnected(_Receive(0.0), slow())

    with pytest.raises(ClientGone):
        _in_own_loop(gone_first)
    assert cancelled == [True]

    async def quick():
        return "answer"

    async def done_first():
        return await unless_disconnected(_Receive(None), quick())

    assert _in_own_loop(done_first) == "answer"

    async def both_at_once():  # the client goes as the work ends: the answer stands
        return await unless_disconnected(_Receive(0.0), quick())

    assert _in_own_loop(both_at_once) == "answer"
