"""``create_app(detector, settings) -> FastAPI``: the detection service over one detector.

    from sdk import Detector
    from service.app import create_app
    app = create_app(Detector("models/scatterdet-synth"))
    # uvicorn.run(app, host="127.0.0.1", port=8000)   or: scatterdet serve --bundle ...

The detector is loaded once by the caller from a local bundle (``load_bundle`` verifies its
checksums); no endpoint loads a model or fetches anything. ``scatterdet serve`` builds it
with ``service.inference.serving_detector`` (no onnxruntime arena: flat memory under
concurrent requests); a caller of ``create_app`` chooses. At start-up one warm-up inference
runs on a small synthetic scene in the inference pool; ``/readyz`` says ready after it.
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import logging
import os
import time
from collections.abc import AsyncIterator
from typing import Any

import anyio
from fastapi import FastAPI
from fastapi.openapi.utils import get_openapi

from service import routes_detect, routes_health, routes_viewer
from service.auth import ApiKeyMiddleware, ApiKeys, load_api_keys
from service.contract import DetectContract
from service.inference import InferenceLimiter, serving_detector, warmup_frames
from service.limits import BodySizeLimitMiddleware, ServiceSettings
from service.metrics import MetricsMiddleware, ServiceMetrics
from service.openapi import finish_openapi
from service.problems import install_problem_handlers
from service.state import DetectorLike, ServiceState

log = logging.getLogger("scatterdet.service")

ENV_CONFIG = "SCATTERDET_SERVICE_CONFIG"
"""Environment variable with the JSON config of :func:`create_app_from_env` (bundle path,
threads, providers, settings, the 2D detector): how ``scatterdet serve --workers N``
configures its workers."""

DEFAULT_IMAGE_SIZE = (64, 48)

WARMUP_TIMEOUT_S = 600.0


def _version() -> str:
    try:
        from importlib.metadata import version

        return version("scatterdet")
    except Exception:  # noqa: BLE001 - not installed as a distribution
        return "0+unknown"


def _image_size(detector: DetectorLike) -> tuple[int, int]:
    """The network input size (width, height) of the detector, for the warm-up scene."""
    glue = getattr(getattr(detector, "pipeline", None), "glue", None)
    size = getattr(glue, "image_size", None)
    if size is None:
        return DEFAULT_IMAGE_SIZE
    return int(size[0]), int(size[1])


async def _warm_up(state: ServiceState) -> None:
    """One inference on a synthetic scene through the inference pool; readiness after it."""
    frames = warmup_frames(state.image_size, state.contract.labels)
    t0 = time.perf_counter()
    try:
        await state.limiter.run(lambda: state.detector.detect(frames, seed=0),
                                time.monotonic() + max(WARMUP_TIMEOUT_S, state.settings.timeout),
                                what="the warm-up inference")
    except asyncio.CancelledError:
        raise
    except Exception as exc:  # noqa: BLE001 - reported by /readyz, logged with traceback
        state.warmup_error = f"{type(exc).__name__}: {exc}"
        log.exception("warm-up inference failed; the service stays not ready")
        return
    state.warmup_ms = round((time.perf_counter() - t0) * 1e3, 3)
    state.warmed_up = True
    log.info("warm-up inference done in %.0f ms; ready", state.warmup_ms)


def create_app(detector: DetectorLike, settings: ServiceSettings | None = None, *,
               api_keys: ApiKeys | None = None) -> FastAPI:
    """The FastAPI app serving ``detector`` (loaded once, by the caller) under ``settings``
    (default :class:`ServiceSettings`): ``POST /detect``, ``GET /healthz``, ``/readyz``,
    ``/v1/model``, ``/metrics``, the browser viewer ``GET /viewer`` (and ``/openapi.json``).
    With ``api_keys`` every path but ``service.auth.OPEN_PATHS`` needs one of them
    (:mod:`service.auth`); the caller chooses: ``scatterdet serve`` reads
    ``--api-key-file`` or ``SCATTERDET_API_KEY``."""
    from runtime.bundle import Bundle

    settings = settings or ServiceSettings()
    bundle = getattr(detector, "bundle", None)
    metrics = ServiceMetrics(detector.model_info)
    limiter = InferenceLimiter(settings.max_concurrency, settings.queue,
                               trim_memory=settings.trim_memory)
    metrics.bind_limiter(lambda: limiter.running, lambda: limiter.waiting)
    state = ServiceState(
        detector=detector, limiter=limiter, metrics=metrics,
        model_summary=routes_health.summarize_manifest(detector),
        bundle_verified=isinstance(bundle, Bundle), image_size=_image_size(detector),
        contract=DetectContract.of(detector, settings))

    @contextlib.asynccontextmanager
    async def lifespan(app: FastAPI) -> AsyncIterator[None]:
        limiter.start()
        task = None
        if not settings.warmup:
            state.warmed_up = True
        elif not state.warmed_up:
            task = asyncio.create_task(_warm_up(state))
        try:
            yield
        finally:
            if task is not None:
                task.cancel()
                with contextlib.suppress(asyncio.CancelledError):
                    await task
            await anyio.to_thread.run_sync(limiter.shutdown)

    app = FastAPI(title="ScatterDet detection service", version=_version(),
                  description="Posed RGB frames in, oriented 3D boxes out (docs/SERVICE.md).",
                  lifespan=lifespan, docs_url=None, redoc_url=None)
    app.state.service = state
    app.include_router(routes_detect.router)
    app.include_router(routes_health.router)
    app.include_router(routes_viewer.router)
    install_problem_handlers(app)
    # outermost last: metrics count every answer, a stranger is refused before the body size
    app.add_middleware(BodySizeLimitMiddleware, max_body_bytes=settings.max_body_bytes)
    if api_keys is not None:
        app.add_middleware(ApiKeyMiddleware, keys=api_keys)
        log.info("%s", api_keys.describe())
    app.add_middleware(MetricsMiddleware, metrics=metrics,
                       known_paths=[getattr(r, "path", "") for r in app.routes])

    def openapi() -> dict[str, Any]:
        if app.openapi_schema is None:
            schema = get_openapi(title=app.title, version=app.version,
                                 description=app.description, routes=app.routes)
            app.openapi_schema = finish_openapi(schema, state.contract,
                                                routes_detect.DETECT_PATH,
                                                bearer=api_keys is not None)
        return app.openapi_schema

    app.openapi = openapi  # type: ignore[method-assign]
    return app


def create_app_from_env() -> FastAPI:
    """:func:`create_app` configured by the JSON of :data:`ENV_CONFIG` (``bundle``,
    ``threads``, ``providers``, ``settings``, ``detector2d``: a
    ``Detector2DChoice.to_dict()``, ``api_key_file``), with the API keys of that file or of
    ``SCATTERDET_API_KEY`` (never in the config); the uvicorn factory of multi-worker
    serving."""
    from sdk.detector2d_choice import Detector2DChoice

    raw = os.environ.get(ENV_CONFIG)
    if not raw:
        raise RuntimeError(f"{ENV_CONFIG} is not set (use `scatterdet serve`)")
    config = json.loads(raw)
    detector = serving_detector(config["bundle"], providers=config.get("providers"),
                                threads=config.get("threads"),
                                detector2d=Detector2DChoice.from_dict(
                                    config.get("detector2d") or {}))
    return create_app(detector, ServiceSettings.from_dict(config.get("settings", {})),
                      api_keys=load_api_keys(config.get("api_key_file")))
