"""Prometheus metrics of the service (text exposition format at ``GET /metrics``).

- ``scatterdet_http_requests_total{route, method, status}``: requests answered, by status.
- ``scatterdet_http_request_duration_seconds{route}``: latency histogram of every request.
- ``scatterdet_http_requests_in_flight``: requests being handled now.
- ``scatterdet_stage_duration_seconds{stage}``: latency histogram per pipeline stage of the
  detections served (parse, queue, decode, preprocess, image_encoder, ..., total, encode).
- ``scatterdet_inference_running`` / ``scatterdet_inference_waiting``: the limiter's slots.
- ``scatterdet_model_info{name, version}``: 1, labelled with the model served.

Each app owns its registry (several apps in one process do not collide).
"""

from __future__ import annotations

import time
from collections.abc import Callable, Iterable, Mapping
from typing import Any

from prometheus_client import (
    CONTENT_TYPE_LATEST,
    CollectorRegistry,
    Counter,
    Gauge,
    Histogram,
    generate_latest,
)

LATENCY_BUCKETS = (0.001, 0.0025, 0.005, 0.01, 0.025, 0.05, 0.1, 0.25, 0.5, 1.0, 2.5, 5.0,
                   10.0, 30.0, 60.0, 120.0)
"""Histogram buckets in seconds, for requests and stages alike."""

UNMATCHED_ROUTE = "unmatched"


class ServiceMetrics:
    """The service's collectors in their own registry."""

    def __init__(self, model_info: Mapping[str, str]) -> None:
        self.registry = CollectorRegistry()
        r = self.registry
        self.requests = Counter("scatterdet_http_requests", "HTTP requests answered",
                                ("route", "method", "status"), registry=r)
        self.latency = Histogram("scatterdet_http_request_duration_seconds",
                                 "HTTP request latency", ("route",), buckets=LATENCY_BUCKETS,
                                 registry=r)
        self.in_flight = Gauge("scatterdet_http_requests_in_flight",
                               "HTTP requests being handled", registry=r)
        self.stages = Histogram("scatterdet_stage_duration_seconds",
                                "Latency per pipeline stage of served detections",
                                ("stage",), buckets=LATENCY_BUCKETS, registry=r)
        self.running = Gauge("scatterdet_inference_running", "Inferences running", registry=r)
        self.waiting = Gauge("scatterdet_inference_waiting",
                             "Requests waiting for an inference slot", registry=r)
        info = Gauge("scatterdet_model_info", "The model served", ("name", "version"),
                     registry=r)
        info.labels(name=str(model_info.get("name", "")),
                    version=str(model_info.get("version", ""))).set(1)

    def bind_limiter(self, running: Callable[[], float], waiting: Callable[[], float]) -> None:
        self.running.set_function(running)
        self.waiting.set_function(waiting)

    def observe_request(self, route: str, method: str, status: int, seconds: float) -> None:
        self.requests.labels(route=route, method=method, status=str(status)).inc()
        self.latency.labels(route=route).observe(seconds)

    def observe_stages(self, timings_ms: Mapping[str, float]) -> None:
        for stage, ms in timings_ms.items():
            self.stages.labels(stage=stage).observe(max(float(ms), 0.0) / 1e3)

    def render(self) -> tuple[bytes, str]:
        """(body, content type) of the text exposition format."""
        return generate_latest(self.registry), CONTENT_TYPE_LATEST


class MetricsMiddleware:
    """Counts every HTTP request by route template, method and status, and times it.

    known_paths: the app's route paths; a request to any other path is labelled
    ``unmatched`` so that fuzzed URLs cannot blow up the label set.
    """

    def __init__(self, app: Any, metrics: ServiceMetrics, known_paths: Iterable[str]) -> None:
        self.app = app
        self.metrics = metrics
        self.known_paths = frozenset(known_paths)

    async def __call__(self, scope: dict[str, Any], receive: Any, send: Any) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        t0 = time.perf_counter()
        status = 500
        observed = False

        def observe() -> None:
            # once, when the answer is complete: work the app does after it (a response's
            # background task, such as the service's memory trim) is not the request's time
            nonlocal observed
            if observed:
                return
            observed = True
            self.metrics.in_flight.dec()
            route = getattr(scope.get("route"), "path", None)
            if route is None:
                path = scope.get("path", "")
                route = path if path in self.known_paths else UNMATCHED_ROUTE
            method = str(scope.get("method", ""))
            if method not in ("GET", "POST", "HEAD", "PUT", "DELETE", "PATCH", "OPTIONS"):
                method = "other"
            self.metrics.observe_request(route, method, status, time.perf_counter() - t0)

        async def status_send(message: dict[str, Any]) -> None:
            nonlocal status
            if message["type"] == "http.response.start":
                status = int(message["status"])
            last = message["type"] == "http.response.body" and not message.get("more_body")
            if last:
                observe()  # before the send: a client that has the answer sees it counted
            await send(message)

        self.metrics.in_flight.inc()
        try:
            await self.app(scope, receive, status_send)
        finally:
            observe()
