"""Section 7: the HTTP service's overhead. Latency of ``POST /detect`` against
``Detector.detect`` on the same frames, side by side, and throughput at several client
concurrencies, against a real uvicorn process on 127.0.0.1 (loopback only; the server is
stopped at the end). ``studies/service_latency.py`` runs :func:`measure_latency` alone.

httpx is imported lazily (the ``bench`` and ``dev`` extras install it).
"""

from __future__ import annotations

import contextlib
import dataclasses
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

from bench.context import BenchContext
from bench.measure import summarize
from bench.plots import PLOTS_MISSING, bar_chart
from bench.report import Section
from runtime.scene import Scene, read_scene
from sdk.detector import Detector
from service.inference import serving_detector

__all__ = ["SceneRequest", "load_requests", "measure_latency", "measure_memory_under_load",
           "measure_throughput", "memory_verdict", "resident_mib", "running_server",
           "running_server_process", "scene_request", "service_section"]

_ROOT = Path(__file__).resolve().parents[1]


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
    with running_server_process(bundle, threads, extra_args, ready_timeout) as (base, _):
        yield base


@contextlib.contextmanager
def running_server_process(bundle: str | Path, threads: int | None = None,
                           extra_args: tuple[str, ...] = (), ready_timeout: float = 300.0
                           ) -> Iterator[tuple[str, subprocess.Popen[bytes]]]:
    """:func:`running_server`, yielding (base URL, the server's process) so that its memory
    can be read."""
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
            yield base, proc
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


def _run_clients(base: str, concurrency: int, requests: list[SceneRequest]
                 ) -> tuple[list[float], list[str], float]:
    """POST ``requests`` from ``concurrency`` client threads (httpx, a connection each), each
    taking the next request when its previous one is answered; the latencies (ms) of the
    answered ones, the errors and the wall time (s)."""
    import httpx

    lat: list[float] = []
    errors: list[str] = []
    lock = threading.Lock()
    todo = iter(requests)

    def worker() -> None:
        with httpx.Client(timeout=600.0) as client:
            while True:
                with lock:
                    req = next(todo, None)
                if req is None:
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
    return lat, errors, time.perf_counter() - t0


def measure_throughput(base: str, req: SceneRequest, concurrency: int,
                       requests: int) -> dict[str, Any]:
    """``requests`` POST /detect calls from ``concurrency`` client threads (each its own
    connection); completed requests per second and their latency."""
    lat, errors, wall = _run_clients(base, concurrency, [req] * requests)
    out: dict[str, Any] = {"concurrency": concurrency, "requests": requests, "ok": len(lat),
                           "errors": errors[:3], "wall_s": wall,
                           "requests_per_s": len(lat) / wall}
    if lat:
        out["latency_ms"] = summarize(lat)
    return out


def resident_mib(pid: int) -> float | None:
    """Resident memory (VmRSS) of a process in MiB, or None where /proc does not tell."""
    try:
        for line in Path(f"/proc/{pid}/status").read_text().splitlines():
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) / 1024.0
    except (OSError, ValueError, IndexError):
        return None
    return None


def load_requests(scenes: list[Path], frames: int, count: int) -> list[SceneRequest]:
    """``count`` different requests of ``frames`` frames: each scene's frames from offsets 0,
    10, 20, ... (as far as the scene reaches), cycling over the scenes, so that consecutive
    requests scatter different points (different tensor sizes in every stage); repeated
    when the scenes hold fewer."""
    parsed = [read_scene(s) for s in scenes]
    out: list[SceneRequest] = []
    offset = 0
    while len(out) < count:
        fresh = [sc for sc in parsed if sc.frames and (offset == 0
                                                       or offset + frames <= len(sc.frames))]
        if not fresh:
            break
        for sc in fresh[: count - len(out)]:
            out.append(SceneRequest(dataclasses.replace(sc, frames=sc.frames[offset:]), frames))
        offset += 10
    return [out[i % len(out)] for i in range(count)] if out else []


SETTLE_S = 1.0
"""Seconds between a burst's last answer and the memory reading after it."""


def measure_memory_under_load(base: str, pid: int, requests: list[SceneRequest], *,
                              bursts: int, clients: int, per_client: int,
                              readings: int = 1) -> dict[str, Any]:
    """The server's resident memory before a load and after each of ``bursts`` bursts: in a
    burst ``clients`` client threads send ``clients x per_client`` POST /detect, each thread
    its next request when the previous is answered, the requests taken in turn from
    ``requests``. Each reading is taken ``SETTLE_S`` after the burst's last answer, the server
    idle (it returns free memory after a response has been sent, not before). MiB, with the
    latencies. ``readings`` > 1 reads that many times per burst, ``SETTLE_S`` apart (all of
    them in ``readings_mib``; ``after_burst_mib`` keeps the first)."""
    per_burst = clients * per_client
    start = resident_mib(pid)
    every: list[list[float | None]] = []  # per burst, its readings
    lat: list[float] = []
    errors: list[str] = []
    t0 = time.perf_counter()
    for b in range(bursts):
        batch = [requests[(b * per_burst + i) % len(requests)] for i in range(per_burst)]
        burst_lat, burst_errors, _ = _run_clients(base, clients, batch)
        lat += burst_lat
        errors += burst_errors
        burst_readings = []
        for _ in range(readings):
            time.sleep(SETTLE_S)
            burst_readings.append(resident_mib(pid))
        every.append(burst_readings)
    out: dict[str, Any] = {"bursts": bursts, "clients": clients, "per_client": per_client,
                           "frames": requests[0].frames if requests else 0,
                           "distinct_requests": len({id(r) for r in requests}),
                           "start_mib": start, "after_burst_mib": [r[0] for r in every],
                           "ok": len(lat),
                           "errors": errors[:3], "wall_s": time.perf_counter() - t0}
    if readings > 1:
        out["readings_mib"] = every
    if lat:
        out["latency_ms"] = summarize(lat)
    return out


def memory_verdict(load: dict[str, Any], limit_mib: float = 600.0,
                   flat_fraction: float = 0.1) -> tuple[bool | None, str]:
    """Whether a load run met the memory target: every reading after a burst at most
    ``limit_mib`` and the last within ``flat_fraction`` of the first (flat across bursts);
    None when the memory could not be read. Also the measurement in words."""
    after = load.get("after_burst_mib") or []
    if not after or any(a is None for a in after) or load.get("start_mib") is None:
        return None, "the server's resident memory could not be read (/proc/<pid>/status)"
    first, last, top = after[0], after[-1], max(after)
    flat = last <= first * (1.0 + flat_fraction)
    text = (f"{load['start_mib']:.0f} MiB at start, {first:.0f} after the first burst, "
            f"{last:.0f} after burst {len(after)} (highest {top:.0f}); {load['bursts']} bursts "
            f"of {load['clients']} clients x {load['per_client']} requests of "
            f"{load['frames']} frames")
    return bool(top <= limit_mib and flat), text


def _memory_rows(ctx: BenchContext, sec: Section) -> dict[str, Any] | None:
    """The memory load run against a fresh server: one row per reading, the verdict in the
    findings; None (and a missing note) when it could not run."""
    bursts, clients, per_client, frames = ctx.sizes.load
    requests = load_requests(list(ctx.scenes), frames, 12)
    if not requests:
        sec.missing.append("memory under load: no scene to send")
        return None
    try:
        with running_server_process(ctx.bundle, ctx.threads,
                                    ("--queue", "16", "--timeout", "600")) as (base, proc):
            load = measure_memory_under_load(base, proc.pid, requests, bursts=bursts,
                                             clients=clients, per_client=per_client)
    except RuntimeError as e:
        sec.missing.append(f"memory under load: the service could not be measured: {e}")
        return None
    if load["errors"]:
        sec.missing.append(f"memory under load: {len(load['errors'])} or more requests failed, "
                           f"e.g. {load['errors'][0]}")
    inputs = (f"{bursts} bursts of {clients} clients x {per_client} requests of {frames} "
              f"frames, {load['distinct_requests']} different requests")
    lat = load.get("latency_ms", {})
    sec.rows.append({"name": "memory: after warm-up", "rss_mib": load["start_mib"],
                     "inputs": inputs})
    for k, mib in enumerate(load["after_burst_mib"]):
        sec.rows.append({"name": f"memory: after burst {k + 1}", "rss_mib": mib,
                         "inputs": inputs, **({"p50_ms": lat["p50"], "p95_ms": lat["p95"],
                                               "requests": load["ok"]}
                                              if k == len(load["after_burst_mib"]) - 1 and lat
                                              else {})})
    met, text = memory_verdict(load)
    load["met"], load["measured"] = met, text
    sec.findings.append(f"Resident memory of the server under load: {text}.")
    return load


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
    # the server's own session settings, so that the difference is the HTTP layer's
    detector = serving_detector(ctx.bundle, threads=ctx.threads)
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
    load = _memory_rows(ctx, sec)
    sec.columns = [("name", "what"), ("p50_ms", "p50 ms"), ("p95_ms", "p95 ms"),
                   ("requests", "requests"), ("requests_per_s", "requests/s"),
                   ("rss_mib", "server resident MiB"), ("inputs", "inputs")]
    sec.data = {"latency": lat, "throughput": tput, "frames": req.frames,
                "overhead_fraction": lat["overhead_fraction"], "memory_load": load}
    sec.method = (
        f"`scatterdet serve` (one uvicorn process on 127.0.0.1, {ctx.threads} onnxruntime "
        f"threads, default limits, inference pool of 1, queue {queue}) and a `Detector` in "
        "this process on the same decoded frames. Latency: POST /detect and Detector.detect "
        f"alternating, {ctx.repeats} rounds after a warm-up. Throughput: "
        f"{max(levels[0], ctx.sizes.requests)}+ requests from 1, 2 and 4 client threads (httpx, "
        "one connection each); requests/s = completed / wall time. The client shares the "
        "machine's cores with the server; the `Detector` is built as the server builds its "
        "own (`service.inference.serving_detector`: onnxruntime's CPU arena off). Memory "
        "under load: a fresh `scatterdet serve` (queue 16), "
        "resident memory (VmRSS) after the warm-up and "
        f"{SETTLE_S:g} s after each of {ctx.sizes.load[0]} bursts of {ctx.sizes.load[1]} "
        f"clients x {ctx.sizes.load[2]} requests of {ctx.sizes.load[3]} frames, the requests "
        "cycling over the scenes and frame offsets 0, 10, 20, ... (different points every time).")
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
