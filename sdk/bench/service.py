"""Section 7: the HTTP service's overhead. Latency of ``POST /detect`` against
``Detector.detect`` on the same frames, side by side, and throughput at several client
concurrencies, against a real uvicorn process on 127.0.0.1 (loopback only; the server is
stopped at the end). ``scripts/service_latency.py`` runs :func:`measure_latency` alone.

httpx is imported lazily (the ``bench`` and ``dev`` extras install it).
"""

from __future__ import annotations

import contextlib
import json
import os
import socket
import subprocess
import sys
import tempfile
import threading
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from runtime.scene import Scene, read_scene
from sdk.bench.context import BenchContext
from sdk.bench.measure import summarize
from sdk.bench.plots import PLOTS_MISSING, bar_chart
from sdk.bench.report import Section
from sdk.detector import Detector

__all__ = ["SceneRequest", "measure_latency", "measure_throughput", "running_server",
           "scene_request", "service_section"]

_ROOT = Path(__file__).resolve().parents[2]


class SceneRequest:
    """A scene as POST /detect's multipart parts (every frame as PNG, with its camera and 2D
    boxes) and as the same decoded frames for ``Detector.detect``."""

    def __init__(self, scene: Scene, frames: int | None = None) -> None:
        chosen = scene.frames[:frames] if frames else scene.frames
        self.scene_id = scene.scene_id
        self.files: list[tuple[str, tuple[str, bytes, str]]] = []
        self.cameras: list[dict[str, Any]] = []
        self.sdk_frames: list[dict[str, Any]] = []
        for i, f in enumerate(chosen):
            img = f.color()
            ok, buf = cv2.imencode(".png", np.ascontiguousarray(img[:, :, ::-1]))
            if not ok:
                raise ValueError(f"frame {f.frame_id}: PNG encoding failed")
            self.files.append(("frames", (f"{i}.png", buf.tobytes(), "image/png")))
            boxes = [{"label": b.label, "bbox": [float(v) for v in b.bbox],
                      "score": float(b.score)} for b in (f.boxes2d or ())]
            self.cameras.append({"K": f.K.tolist(), "pose": f.pose.tolist(), "boxes2d": boxes})
            self.sdk_frames.append({"image": img, "K": f.K, "pose": f.pose, "boxes2d": boxes})

    @property
    def frames(self) -> int:
        return len(self.files)

    def data(self) -> dict[str, str]:
        return {"cameras": json.dumps(self.cameras)}


def scene_request(scene_dir: str | Path, frames: int | None = None) -> SceneRequest:
    return SceneRequest(read_scene(scene_dir), frames)


def _free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


@contextlib.contextmanager
def running_server(bundle: str | Path, threads: int | None = None,
                   extra_args: tuple[str, ...] = (), ready_timeout: float = 300.0
                   ) -> Iterator[str]:
    """``scatterdet serve`` on a free loopback port, ready (GET /readyz 200); yields its base
    URL and stops it on exit."""
    import httpx

    port = _free_port()
    args = [sys.executable, "-m", "service.cli", "--bundle", str(bundle), "--host", "127.0.0.1",
            "--port", str(port), "--log-level", "warning", "--no-access-log", *extra_args]
    if threads:
        args += ["--threads", str(threads)]
    env = dict(os.environ)
    env["PYTHONPATH"] = os.pathsep.join([str(_ROOT)] + ([env["PYTHONPATH"]]
                                                         if env.get("PYTHONPATH") else []))
    with tempfile.TemporaryFile() as log:
        proc = subprocess.Popen(args, stdout=log, stderr=subprocess.STDOUT, env=env)
        base = f"http://127.0.0.1:{port}"
        try:
            deadline = time.monotonic() + ready_timeout
            while True:
                if proc.poll() is not None:
                    log.seek(0)
                    raise RuntimeError(f"the server exited with {proc.returncode}: "
                                       f"{log.read().decode(errors='replace')[-800:]}")
                try:
                    if httpx.get(base + "/readyz", timeout=2.0).status_code == 200:
                        break
                except httpx.TransportError:
                    pass
                if time.monotonic() > deadline:
                    raise RuntimeError(f"the server was not ready after {ready_timeout:.0f} s")
                time.sleep(0.2)
            yield base
        finally:
            if proc.poll() is None:
                proc.terminate()
                try:
                    proc.wait(timeout=30)
                except subprocess.TimeoutExpired:
                    proc.kill()
                    proc.wait(timeout=10)


def _post(client: Any, base: str, req: SceneRequest) -> Any:
    r = client.post(f"{base}/detect", files=req.files, data=req.data())
    if r.status_code != 200:
        raise RuntimeError(f"POST /detect answered {r.status_code}: {r.text[:300]}")
    return r.json()


def measure_latency(base: str, detector: Detector, req: SceneRequest,
                    repeats: int) -> dict[str, Any]:
    """POST /detect and Detector.detect on the same frames, alternating, after one warm-up
    round; milliseconds of each and the p50 overhead of HTTP over the SDK."""
    import httpx

    http_ms: list[float] = []
    sdk_ms: list[float] = []
    with httpx.Client(timeout=600.0) as client:
        for i in range(repeats + 1):
            t0 = time.perf_counter()
            body = _post(client, base, req)
            t1 = time.perf_counter()
            detector.detect(req.sdk_frames)
            t2 = time.perf_counter()
            if i:  # round 0 warms both up
                http_ms.append((t1 - t0) * 1e3)
                sdk_ms.append((t2 - t1) * 1e3)
    h, s = summarize(http_ms), summarize(sdk_ms)
    return {"scene": req.scene_id, "frames": req.frames, "repeats": repeats,
            "keyframes_used": len(body["keyframes"]), "http_ms": h, "sdk_ms": s,
            "http_over_sdk": h["p50"] / s["p50"], "overhead_fraction": h["p50"] / s["p50"] - 1}


def measure_throughput(base: str, req: SceneRequest, concurrency: int,
                       requests: int) -> dict[str, Any]:
    """``requests`` POST /detect calls from ``concurrency`` client threads (each its own
    connection); completed requests per second and their latency."""
    import httpx

    lat: list[float] = []
    errors: list[str] = []
    lock = threading.Lock()
    todo = iter(range(requests))

    def worker() -> None:
        with httpx.Client(timeout=600.0) as client:
            while True:
                with lock:
                    if next(todo, None) is None:
                        return
                t0 = time.perf_counter()
                try:
                    _post(client, base, req)
                except (RuntimeError, httpx.HTTPError) as e:
                    with lock:
                        errors.append(str(e))
                    continue
                with lock:
                    lat.append((time.perf_counter() - t0) * 1e3)

    threads = [threading.Thread(target=worker) for _ in range(concurrency)]
    t0 = time.perf_counter()
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    wall = time.perf_counter() - t0
    out: dict[str, Any] = {"concurrency": concurrency, "requests": requests, "ok": len(lat),
                           "errors": errors[:3], "wall_s": wall,
                           "requests_per_s": len(lat) / wall}
    if lat:
        out["latency_ms"] = summarize(lat)
    return out


def service_section(ctx: BenchContext) -> Section:
    sec = Section("service", "7. Service overhead")
    try:
        import httpx  # noqa: F401 - only to learn whether it is there
    except ImportError:
        sec.missing.append("httpx not installed (pip install 'scatterdet[bench]'): the service "
                           "was not measured")
        return sec
    frames = ctx.sizes.frames
    req = scene_request(ctx.scenes[0], frames)
    detector = Detector(ctx.bundle, threads=ctx.threads)
    w, h = req.sdk_frames[0]["image"].shape[1], req.sdk_frames[0]["image"].shape[0]
    inputs = f"{req.frames} frames of {w}x{h} PNG with 2D boxes ({ctx.scenes[0].name})"
    levels = ctx.sizes.concurrency
    queue = max(levels)
    try:
        with running_server(ctx.bundle, ctx.threads, ("--queue", str(queue))) as base:
            lat = measure_latency(base, detector, req, ctx.repeats)
            tput = [measure_throughput(base, req, c, max(c, ctx.sizes.requests))
                    for c in levels]
    except RuntimeError as e:
        sec.missing.append(f"the service could not be measured: {e}")
        return sec
    sec.rows.append({"name": "POST /detect", "inputs": inputs, "p50_ms": lat["http_ms"]["p50"],
                     "p95_ms": lat["http_ms"]["p95"]})
    sec.rows.append({"name": "Detector.detect", "inputs": inputs, "p50_ms": lat["sdk_ms"]["p50"],
                     "p95_ms": lat["sdk_ms"]["p95"]})
    for t in tput:
        if "latency_ms" not in t:
            sec.missing.append(f"concurrency {t['concurrency']}: every request failed: "
                               f"{t['errors']}")
            continue
        if t["errors"]:
            sec.missing.append(f"concurrency {t['concurrency']}: {len(t['errors'])} of "
                               f"{t['requests']} requests failed, e.g. {t['errors'][0]}")
        sec.rows.append({"name": f"concurrency {t['concurrency']}", "inputs": inputs,
                         "p50_ms": t["latency_ms"]["p50"], "p95_ms": t["latency_ms"]["p95"],
                         "requests": t["ok"], "requests_per_s": t["requests_per_s"]})
    sec.columns = [("name", "what"), ("p50_ms", "p50 ms"), ("p95_ms", "p95 ms"),
                   ("requests", "requests"), ("requests_per_s", "requests/s"),
                   ("inputs", "inputs")]
    sec.data = {"latency": lat, "throughput": tput, "frames": req.frames,
                "overhead_fraction": lat["overhead_fraction"]}
    sec.method = (
        f"`scatterdet serve` (one uvicorn process on 127.0.0.1, {ctx.threads} onnxruntime "
        f"threads, default limits, inference pool of 1, queue {queue}) and a `Detector` in "
        "this process on the same decoded frames. Latency: POST /detect and Detector.detect "
        f"alternating, {ctx.repeats} rounds after a warm-up. Throughput: "
        f"{max(levels[0], ctx.sizes.requests)}+ requests from 1, 2 and 4 client threads (httpx, "
        "one connection each); requests/s = completed / wall time. The client shares the "
        "machine's cores with the server.")
    sec.findings.append(
        f"POST /detect takes {lat['http_over_sdk']:.2f}x Detector.detect on the same "
        f"{req.frames} frames ({100 * lat['overhead_fraction']:.0f}% overhead: multipart "
        "parsing, PNG decoding, JSON).")
    try:
        sec.plots.append(bar_chart(
            ctx.out / "service_throughput.png", [f"{t['concurrency']}" for t in tput],
            {"requests/s": [t["requests_per_s"] for t in tput]},
            title=f"POST /detect throughput, {req.frames} frames", ylabel="requests / s"))
    except ImportError:
        sec.missing.append(PLOTS_MISSING)
    return sec
