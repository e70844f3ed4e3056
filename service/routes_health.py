"""``GET /healthz``, ``/readyz``, ``/v1/model`` and ``/metrics``: answered on the event loop
from state held in memory, so they stay responsive while inferences run in their threads."""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

from fastapi import APIRouter, Request, Response
from fastapi.responses import JSONResponse, PlainTextResponse

from service.schemas import (
    Detector2DSummary,
    HealthStatus,
    ModelManifestSummary,
    ReadinessStatus,
)
from service.state import DetectorLike, service_state

router = APIRouter(tags=["health"])


@router.get("/healthz", response_model=HealthStatus, summary="Liveness: the process answers")
async def healthz() -> HealthStatus:
    return HealthStatus(status="ok")


@router.get("/readyz", response_model=ReadinessStatus,
            summary="Readiness: bundle verified and warm-up inference done",
            responses={503: {"model": ReadinessStatus, "description": "not ready yet"}})
async def readyz(request: Request) -> JSONResponse:
    state = service_state(request)
    reason = None
    if state.warmup_error is not None:
        reason = f"warm-up inference failed: {state.warmup_error}"
    elif not state.warmed_up:
        reason = "warm-up inference still running"
    body = ReadinessStatus(status="ready" if state.ready else "not_ready",
                           bundle_verified=state.bundle_verified, warmed_up=state.warmed_up,
                           warmup_ms=state.warmup_ms, reason=reason)
    return JSONResponse(body.model_dump(exclude_none=True),
                        status_code=200 if state.ready else 503)


@router.get("/v1/model", response_model=ModelManifestSummary,
            summary="The model served: manifest without internals")
async def model(request: Request) -> ModelManifestSummary:
    return service_state(request).model_summary


@router.get("/metrics", response_class=PlainTextResponse,
            summary="Prometheus metrics (text exposition format)")
async def metrics(request: Request) -> Response:
    body, content_type = service_state(request).metrics.render()
    return Response(content=body, media_type=content_type)


def _numbers_only(value: Any) -> Any:
    """Numbers, booleans and None of a nested record (strings, which may hold paths, are
    dropped)."""
    if isinstance(value, Mapping):
        out = {str(k): _numbers_only(v) for k, v in value.items()}
        return {k: v for k, v in out.items() if v is not _DROP}
    if isinstance(value, (list, tuple)):
        return [v for v in (_numbers_only(v) for v in value) if v is not _DROP]
    if value is None or isinstance(value, (bool, int, float)):
        return value
    return _DROP


_DROP = object()


def summarize_manifest(detector: DetectorLike) -> ModelManifestSummary:
    """The public part of the detector's bundle manifest: name, version, format, producer,
    classes, sizes, keyframes, glue and decode parameters, and the numeric metrics; and its
    2D detector (:func:`summarize_detector2d`). Stage files, checksums, configs, the training
    record and data paths stay private."""
    info = detector.model_info
    bundle = getattr(detector, "bundle", None)
    manifest: Mapping[str, Any] = getattr(bundle, "manifest", None) or {}
    producer = manifest.get("producer")
    metrics = manifest.get("metrics")
    inference = manifest.get("inference") or {}
    keyframes = inference.get("keyframes") if isinstance(inference, Mapping) else None
    glue = manifest.get("glue")
    decode = manifest.get("decode")
    return ModelManifestSummary(
        name=str(info.get("name", "")),
        version=str(info.get("version", "")),
        format_version=manifest.get("format_version"),
        created=manifest.get("created"),
        producer={str(k): str(v) for k, v in producer.items()}
        if isinstance(producer, Mapping) else None,
        classes=list(detector.classes),
        image_size=manifest.get("image_size"),
        feature_size=manifest.get("feature_size"),
        keyframes=keyframes,
        glue=dict(glue) if isinstance(glue, Mapping) else {},
        decode=dict(decode) if isinstance(decode, Mapping) else {},
        metrics=_numbers_only(metrics) if isinstance(metrics, Mapping) else None,
        detector2d=summarize_detector2d(detector),
    )


def summarize_detector2d(detector: DetectorLike) -> Detector2DSummary:
    """Which 2D detector the served detector runs on requests without 2D boxes
    (``Detector.detector2d_source``; a detector that does not say has none) and, for the
    user's, its ``describe()`` (file name, not path)."""
    source = getattr(detector, "detector2d_source", "none")
    user = getattr(detector, "user_detector2d", None)
    describe = getattr(user, "describe", None)
    return Detector2DSummary.model_validate(
        {"source": source,
         "user": dict(describe()) if source == "user" and callable(describe) else None})
