"""``POST /detect``: posed RGB frames (multipart) in, oriented 3D boxes (JSON or GLB) out.

On the event loop: content negotiation, readiness and queue checks, then the form is parsed
and checked (:mod:`service.inputs`) under the request deadline. In an inference thread
(:mod:`service.inference`): decoding, ``Detector.detect`` and encoding the response.
"""

from __future__ import annotations

import asyncio
import re
import time
from collections.abc import Awaitable
from dataclasses import dataclass
from functools import partial
from typing import Any, TypeVar

import anyio
from fastapi import APIRouter, Request, Response
from starlette.background import BackgroundTask

from runtime.scene import SceneError
from service.inputs import DetectRequest, build_scene, read_detect_request
from service.openapi import required_headers
from service.problems import (
    PROBLEM_JSON,
    DeadlineExceeded,
    InvalidInput,
    NotAcceptable,
    NotReady,
    Overloaded,
    invalid_input_from_scene_error,
)
from service.schemas import DetectionResponse, ProblemDetails
from service.state import DetectorLike, service_state

JSON = "application/json"
GLB = "model/gltf-binary"
OFFERED = (JSON, GLB)

router = APIRouter(tags=["detection"])


DETECT_PATH = "/detect"


def _problem(description: str, **headers: str) -> dict[str, Any]:
    """A problem response of the OpenAPI document, with required ``headers`` (name ->
    description)."""
    response: dict[str, Any] = {"model": ProblemDetails, "description": description}
    if headers:
        response["headers"] = required_headers(**headers)
    return response


RESPONSES: dict[int | str, dict[str, Any]] = {
    200: {"model": DetectionResponse, "description": "the detections (JSON), or the scene "
          "as binary glTF with Accept: model/gltf-binary",
          "content": {GLB: {"schema": {"type": "string", "format": "binary"}}}},
    400: _problem("the multipart body cannot be parsed"),
    406: _problem("Accept allows neither application/json nor model/gltf-binary"),
    413: _problem("a limit is exceeded (the problem's 'limit' names it)"),
    415: _problem("the body is not multipart/form-data"),
    422: _problem("invalid input (the problem's 'frame' and 'field' say where)"),
    500: _problem("a bug of the service (logged)"),
    503: _problem("not ready yet (kind not-ready), or the wait queue is full (overloaded)",
                  **{"Retry-After": "seconds after which to try again"}),
    504: _problem("the request deadline passed"),
}

_Q = re.compile(r"^(0(\.\d{0,3})?|1(\.0{0,3})?)$")


def negotiate(accept: str | None) -> str:
    """The response type for an ``Accept`` header: application/json (also when the header
    is absent or ties) or model/gltf-binary; NotAcceptable when it allows neither."""
    if accept is None or not accept.strip():
        return JSON
    best: dict[str, tuple[int, float]] = {}  # offered -> (specificity, q) of its best range
    for item in accept.split(","):
        parts = [p.strip() for p in item.split(";")]
        media = parts[0].lower()
        if "/" not in media:
            continue
        q = 1.0
        for p in parts[1:]:
            if p.lower().startswith("q="):
                value = p[2:].strip()
                q = float(value) if _Q.match(value) else 1.0
        kind, _, sub = media.partition("/")
        for offered in OFFERED:
            o_kind, o_sub = offered.split("/")
            if media == offered:
                spec = 2
            elif kind == o_kind and sub == "*":
                spec = 1
            elif media == "*/*":
                spec = 0
            else:
                continue
            if offered not in best or spec > best[offered][0]:
                best[offered] = (spec, q)
    ranked = sorted(OFFERED, key=lambda o: -best.get(o, (0, 0.0))[1])
    choice = ranked[0]
    if best.get(choice, (0, 0.0))[1] <= 0.0:
        raise NotAcceptable(f"Accept {accept[:100]!r} allows neither {JSON} nor {GLB}")
    return choice


@dataclass(frozen=True)
class DetectionOutcome:
    """A served detection: the encoded body, its media type, the stage timings (ms), where
    its 2D boxes came from (``DetectionResult.box_source``)."""

    body: bytes
    media_type: str
    timings_ms: dict[str, float]
    detections: int
    warnings: int
    box_source: str


def serve_detection(detector: DetectorLike, req: DetectRequest, media_type: str,
                    parse_ms: float, submitted: float) -> DetectionOutcome:
    """Decode, detect and encode one checked request (runs in an inference thread)."""
    t0 = time.perf_counter()
    queue_ms = (t0 - submitted) * 1e3
    scene = build_scene(req)
    decode_ms = (time.perf_counter() - t0) * 1e3
    o = req.options
    # detectors without meshes or the refinement need not know of them
    extra: dict[str, bool] = {"meshes": True} if o.meshes else {}
    if not o.refine:
        extra["refine"] = False
    try:
        result = detector.detect(scene, use_2d_boxes=o.use_2d_boxes, max_frames=o.max_frames,
                                 score_threshold=o.score_threshold, seed=o.seed, **extra)
    except SceneError as exc:  # the checks before should have caught it; still the caller's
        raise invalid_input_from_scene_error(exc) from None
    timings = {"parse": parse_ms, "queue": queue_ms, "decode": decode_ms, **result.timings}
    warnings = list(result.skipped)
    t1 = time.perf_counter()
    if media_type == GLB:
        from sdk.io import scene_glb_bytes

        body = scene_glb_bytes(result)
    else:
        payload = result.to_dict(include_points=o.return_points)
        payload["warnings"] = warnings
        payload["timings_ms"] = {k: round(v, 3) for k, v in timings.items()}
        body = DetectionResponse.model_validate(payload).model_dump_json(
            exclude_none=True).encode()
    timings["encode"] = (time.perf_counter() - t1) * 1e3
    return DetectionOutcome(body=body, media_type=media_type, timings_ms=timings,
                            detections=len(result.detections), warnings=len(warnings),
                            box_source=result.box_source)


T = TypeVar("T")

CLIENT_CLOSED = 499
"""The status logged for a request whose client went away before its answer (nginx's
convention; nobody receives it)."""


class ClientGone(Exception):
    """The client closed the connection while its request waited for an inference."""


async def _until_disconnected(request: Request) -> None:
    """Return once the client has gone: the body has been read, so the next ASGI message is
    ``http.disconnect`` (uvicorn sends it when the connection closes; test clients once the
    response is complete)."""
    while (await request.receive())["type"] != "http.disconnect":
        pass


async def unless_disconnected(request: Request, work: Awaitable[T]) -> T:
    """Await ``work`` unless the client goes first; then cancel it (a job still waiting for a
    slot is dropped, never run: ``InferenceLimiter.run``) and raise :class:`ClientGone`."""
    job = asyncio.ensure_future(work)
    gone = asyncio.ensure_future(_until_disconnected(request))
    try:
        done, _ = await asyncio.wait({job, gone}, return_when=asyncio.FIRST_COMPLETED)
    except BaseException:  # this request cancelled: take both with it
        job.cancel()
        gone.cancel()
        raise
    gone.cancel()
    if job in done:
        return job.result()
    job.cancel()
    try:
        return await job  # it may have ended before the cancellation reached it
    except asyncio.CancelledError:
        task = asyncio.current_task()
        if task is not None and task.cancelling():
            raise  # this request itself is being cancelled, not only its job
        raise ClientGone from None


def _server_timing(timings: dict[str, float]) -> str:
    return ", ".join(f"{re.sub(r'[^A-Za-z0-9_]', '_', k)};dur={v:.1f}"
                     for k, v in timings.items())


@router.post(DETECT_PATH, response_model=None, responses=RESPONSES,
             summary="Detect oriented 3D boxes in posed RGB frames")
async def detect(request: Request) -> Response:
    """Multipart form: ``frames`` (image files, JPEG or PNG, in order), ``cameras`` (JSON
    list, one ``{K, pose, boxes2d?}`` per image), optional ``score_threshold``,
    ``max_frames``, ``return_points``, ``use_2d_boxes``, ``seed``, ``meshes`` (GLB only:
    a reconstructed mesh per detection, for bundles with the reconstruction branch),
    ``refine`` (false: the boxes as the detection head decoded them, without the multi-view
    refinement)."""
    state = service_state(request)
    settings = state.settings
    deadline = time.monotonic() + settings.timeout
    media_type = negotiate(request.headers.get("accept"))
    close = {"Connection": "close"}  # refused before the body was read: drop the upload
    if not state.ready:
        problem = NotReady("the model is not ready (warm-up inference not done"
                           + (f"; it failed: {state.warmup_error})" if state.warmup_error
                              else ")"))
        problem.headers.update(close)
        raise problem
    if state.limiter.full:
        overloaded = Overloaded(
            f"all {state.limiter.max_concurrency} inference slot(s) are busy and the wait "
            f"queue of {state.limiter.queue} is full",
            retry_after=state.limiter.retry_after_s())
        overloaded.headers.update(close)
        raise overloaded

    t0 = time.perf_counter()
    with anyio.move_on_after(deadline - time.monotonic()) as scope:
        req = await read_detect_request(request, state.contract)
    if scope.cancelled_caught:
        raise DeadlineExceeded("request deadline passed while reading the request body")
    parse_ms = (time.perf_counter() - t0) * 1e3
    if req.options.meshes:
        if media_type != GLB:
            raise InvalidInput("meshes=true needs the GLB response (Accept: model/gltf-binary); "
                               "JSON carries no meshes", field="meshes")
        if not getattr(state.detector, "has_reconstruction", False):
            raise InvalidInput("meshes=true: the served model has no reconstruction branch "
                               "(no shape_decoder stage in its bundle)", field="meshes")

    job = partial(serve_detection, state.detector, req, media_type, parse_ms,
                  time.perf_counter())
    try:
        timed = await unless_disconnected(request, state.limiter.run(job, deadline))
    except ClientGone:
        return Response(status_code=CLIENT_CLOSED)
    outcome = timed.value
    state.metrics.observe_stages(outcome.timings_ms)
    headers = {"Server-Timing": _server_timing(outcome.timings_ms),
               "X-ScatterDet-Detections": str(outcome.detections),
               "X-ScatterDet-Warnings": str(outcome.warnings),
               "X-ScatterDet-Box-Source": outcome.box_source}
    # after the answer has gone out: the heap's free memory back to the system when idle
    return Response(content=outcome.body, media_type=outcome.media_type, headers=headers,
                    background=BackgroundTask(state.limiter.trim_if_idle))


__all__ = ["DETECT_PATH", "GLB", "JSON", "PROBLEM_JSON", "negotiate", "router",
           "serve_detection"]
