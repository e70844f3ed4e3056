"""What the service accepts: :class:`ServiceSettings` (limits with safe defaults, the
concurrency limit, the wait queue and the request deadline) and the ASGI middleware that
refuses an oversize body without reading it.

Every limit, when crossed, answers 413 ``application/problem+json`` whose ``limit`` member is
the setting's name (see ``docs/SERVICE.md``).
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, fields
from typing import Any

from service.problems import PROBLEM_JSON, problem_bytes

MiB = 1024 * 1024

SETTING_HELP: dict[str, str] = {
    "max_body_bytes": "largest request body in bytes (Content-Length or counted while "
                      "streaming)",
    "max_file_bytes": "largest image part in bytes",
    "max_cameras_bytes": "largest 'cameras' JSON part in bytes",
    "max_frames": "most images in one request",
    "max_image_pixels": "most pixels of one image (width x height, from its header)",
    "max_total_pixels": "most pixels of all images of one request together",
    "max_boxes_per_frame": "most 2D boxes of one frame",
    "max_boxes_total": "most 2D boxes of one request",
    "max_concurrency": "inferences run at once (threads of the inference pool)",
    "queue": "requests that may wait for an inference slot; beyond that 503 + Retry-After",
    "timeout": "request deadline in seconds (body, queue and inference); beyond it 504",
    "warmup": "run one warm-up inference at start-up before /readyz says ready",
    "trim_memory": "after a response has gone out and no inference runs or waits, collect "
                   "garbage and hand the C heap's free memory back (glibc malloc_trim)",
}


@dataclass(frozen=True)
class ServiceSettings:
    """Limits and scheduling of the detection service; the defaults are safe for a public
    loopback deployment on a CPU host. Sizes in bytes, pixels are width x height."""

    max_body_bytes: int = 64 * MiB
    max_file_bytes: int = 8 * MiB
    max_cameras_bytes: int = 4 * MiB
    max_frames: int = 100
    max_image_pixels: int = 12_000_000
    max_total_pixels: int = 60_000_000
    max_boxes_per_frame: int = 100
    max_boxes_total: int = 5_000
    max_concurrency: int = 1
    queue: int = 4
    timeout: float = 60.0
    warmup: bool = True
    trim_memory: bool = True

    def __post_init__(self) -> None:
        for f in fields(self):
            value = getattr(self, f.name)
            if isinstance(f.default, bool):  # the switches (warmup, trim_memory)
                if not isinstance(value, bool):
                    raise ValueError(f"{f.name} must be a bool, got {value!r}")
                continue
            if isinstance(value, bool) or not isinstance(value, (int, float)):
                raise ValueError(f"{f.name} must be a number, got {value!r}")
            if f.name == "timeout":
                if not (math.isfinite(value) and value > 0):
                    raise ValueError(f"timeout must be a positive number of seconds, got "
                                     f"{value!r}")
            elif not isinstance(value, int):
                raise ValueError(f"{f.name} must be an int, got {value!r}")
            elif value < (0 if f.name == "queue" else 1):
                raise ValueError(f"{f.name} must be >= {0 if f.name == 'queue' else 1}, got "
                                 f"{value}")

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> ServiceSettings:
        names = {f.name for f in fields(cls)}
        unknown = sorted(set(data) - names)
        if unknown:
            raise ValueError(f"unknown service settings {unknown}; known: {sorted(names)}")
        return cls(**data)


class _BodyTooLarge(Exception):
    def __init__(self, received: int) -> None:
        super().__init__(received)
        self.received = received


def _limit_response(limit: int, detail: str, actual: int | None) -> tuple[dict[str, Any], bytes]:
    body = problem_bytes(413, "limit-exceeded", "Request exceeds a limit", detail,
                         limit="max_body_bytes", limit_value=limit, actual=actual)
    start = {"type": "http.response.start", "status": 413,
             "headers": [(b"content-type", PROBLEM_JSON.encode()),
                         (b"content-length", str(len(body)).encode()),
                         (b"connection", b"close")]}
    return start, body


class BodySizeLimitMiddleware:
    """Refuse request bodies over ``max_body_bytes`` without reading them.

    A declared ``Content-Length`` over the limit is answered 413 before a byte of the body is
    read (uvicorn sends ``100 Continue`` only when the app first reads, so a client that
    waits for it never uploads). A body without a length (chunked) is counted while the app
    reads it; the read that crosses the limit aborts the request with the same 413. Either
    way the response says ``Connection: close`` so the rest of the upload is never taken.
    """

    def __init__(self, app: Any, max_body_bytes: int) -> None:
        self.app = app
        self.max_body_bytes = int(max_body_bytes)

    async def __call__(self, scope: dict[str, Any], receive: Any, send: Any) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        limit = self.max_body_bytes
        declared = None
        for name, value in scope.get("headers", ()):
            if name == b"content-length":
                declared = value
                break
        if declared is not None:
            try:
                length = int(declared)
            except ValueError:
                length = -1
            if length < 0:
                body = problem_bytes(400, "malformed-request", "Malformed request body",
                                     "Content-Length is not a non-negative integer")
                await send({"type": "http.response.start", "status": 400,
                            "headers": [(b"content-type", PROBLEM_JSON.encode()),
                                        (b"content-length", str(len(body)).encode()),
                                        (b"connection", b"close")]})
                await send({"type": "http.response.body", "body": body})
                return
            if length > limit:
                start, body = _limit_response(
                    limit, f"request body of {length} bytes exceeds max_body_bytes={limit}",
                    length)
                await send(start)
                await send({"type": "http.response.body", "body": body})
                return

        received = 0
        response_started = False

        async def counting_receive() -> dict[str, Any]:
            nonlocal received
            message: dict[str, Any] = await receive()
            if message["type"] == "http.request":
                received += len(message.get("body", b""))
                if received > limit:
                    raise _BodyTooLarge(received)
            return message

        async def tracking_send(message: dict[str, Any]) -> None:
            nonlocal response_started
            if message["type"] == "http.response.start":
                response_started = True
            await send(message)

        try:
            await self.app(scope, counting_receive, tracking_send)
        except _BodyTooLarge as exc:
            if response_started:  # nothing sensible left to say; the server closes
                return
            start, body = _limit_response(
                limit, f"request body exceeds max_body_bytes={limit} (read {exc.received} "
                       "bytes before stopping)", None)
            await send(start)
            await send({"type": "http.response.body", "body": body})
