"""Errors as ``application/problem+json`` (RFC 9457) and the app's exception handlers.

Every refusal of the service is one :class:`ServiceProblem` subclass with its status code
and problem type; the handlers installed by :func:`install_problem_handlers` turn them (and
Starlette's 404 / 405, and request validation errors) into a JSON problem document. Anything
else that escapes a route is a bug: it is logged with its traceback and answered with a bare
500 problem that leaks nothing of the exception.
"""

from __future__ import annotations

import json
import logging
import re
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:  # kept light: service.limits (and so `scatterdet --help`) imports this
    from fastapi import FastAPI, Request
    from fastapi.responses import JSONResponse

    from runtime.scene import SceneError

PROBLEM_JSON = "application/problem+json"
"""Media type of every error response."""

PROBLEM_TYPE_PREFIX = "urn:scatterdet:problem:"

log = logging.getLogger("scatterdet.service")


class ServiceProblem(Exception):
    """A request the service refuses; ``status`` and ``kind`` say how, ``detail`` why.

    extra: more members of the problem document (``limit``, ``frame``, ``field`` ...);
    headers: response headers (``Retry-After``, ``Connection``).
    """

    status = 400
    kind = "bad-request"
    title = "Bad request"

    def __init__(self, detail: str, *, headers: dict[str, str] | None = None,
                 **extra: Any) -> None:
        super().__init__(detail)
        self.detail = detail
        self.headers = dict(headers or {})
        self.extra = {k: v for k, v in extra.items() if v is not None}

    def document(self) -> dict[str, Any]:
        return problem_document(self.status, self.kind, self.title, self.detail, **self.extra)


class MalformedRequest(ServiceProblem):
    """The body cannot be parsed at all (broken multipart framing, missing boundary)."""

    status = 400
    kind = "malformed-request"
    title = "Malformed request body"


class NotAcceptable(ServiceProblem):
    status = 406
    kind = "not-acceptable"
    title = "No acceptable response type"


class LimitExceeded(ServiceProblem):
    """A request over one of the limits of :class:`service.limits.ServiceSettings`.

    limit: the setting's name (``max_body_bytes`` ...); limit_value: its value; actual: what
    the request had, when known; frame: the frame index, for per-frame limits.
    """

    status = 413
    kind = "limit-exceeded"
    title = "Request exceeds a limit"

    def __init__(self, detail: str, *, limit: str, limit_value: int | float,
                 actual: int | float | None = None, frame: int | None = None,
                 headers: dict[str, str] | None = None) -> None:
        super().__init__(detail, headers=headers, limit=limit, limit_value=limit_value,
                         actual=actual, frame=frame)


class UnsupportedMediaType(ServiceProblem):
    status = 415
    kind = "unsupported-media-type"
    title = "Unsupported media type"


class InvalidInput(ServiceProblem):
    """Input outside the scene contract; frame: index of the frame (order of the images),
    field: what in it (``image``, ``K``, ``pose``, ``boxes2d``, ``cameras``, a form field)."""

    status = 422
    kind = "invalid-input"
    title = "Invalid input"

    def __init__(self, detail: str, *, frame: int | None = None, field: str | None = None,
                 headers: dict[str, str] | None = None) -> None:
        super().__init__(detail, headers=headers, frame=frame, field=field)


class Overloaded(ServiceProblem):
    """The wait queue of the inference limiter is full."""

    status = 503
    kind = "overloaded"
    title = "Service overloaded"

    def __init__(self, detail: str, *, retry_after: int) -> None:
        super().__init__(detail, headers={"Retry-After": str(int(retry_after))},
                         retry_after=int(retry_after))


class NotReady(ServiceProblem):
    """The model has not finished its warm-up (or the warm-up failed)."""

    status = 503
    kind = "not-ready"
    title = "Service not ready"

    def __init__(self, detail: str, *, retry_after: int = 1) -> None:
        super().__init__(detail, headers={"Retry-After": str(int(retry_after))},
                         retry_after=int(retry_after))


class DeadlineExceeded(ServiceProblem):
    status = 504
    kind = "deadline-exceeded"
    title = "Request deadline exceeded"


_SCENE_WHERE = re.compile(r"^frame (\d+)\.(\w+)")


def invalid_input_from_scene_error(exc: SceneError) -> InvalidInput:
    """An :class:`InvalidInput` from a validator's SceneError ("frame 3.pose: ..."), with the
    frame index and field parsed from the message when it names them."""
    message = str(exc)
    m = _SCENE_WHERE.match(message)
    if m is None:
        return InvalidInput(message)
    return InvalidInput(message, frame=int(m.group(1)), field=m.group(2))


def problem_document(status: int, kind: str, title: str, detail: str,
                     **extra: Any) -> dict[str, Any]:
    doc: dict[str, Any] = {"type": PROBLEM_TYPE_PREFIX + kind, "title": title,
                           "status": status, "detail": detail}
    doc.update({k: v for k, v in extra.items() if v is not None})
    return doc


def problem_response(status: int, kind: str, title: str, detail: str, *,
                     headers: dict[str, str] | None = None, **extra: Any) -> JSONResponse:
    from fastapi.responses import JSONResponse

    return JSONResponse(problem_document(status, kind, title, detail, **extra),
                        status_code=status, headers=headers, media_type=PROBLEM_JSON)


def problem_bytes(status: int, kind: str, title: str, detail: str, **extra: Any) -> bytes:
    """A problem document as bytes, for the ASGI middleware that answers without FastAPI."""
    return json.dumps(problem_document(status, kind, title, detail, **extra)).encode()


_HTTP_KINDS = {404: ("not-found", "Not found"), 405: ("method-not-allowed",
                                                       "Method not allowed")}


async def _service_problem(request: Request, exc: Exception) -> JSONResponse:
    from fastapi.responses import JSONResponse

    assert isinstance(exc, ServiceProblem)
    return JSONResponse(exc.document(), status_code=exc.status, headers=exc.headers,
                        media_type=PROBLEM_JSON)


async def _http_exception(request: Request, exc: Exception) -> JSONResponse:
    from starlette.exceptions import HTTPException as StarletteHTTPException

    assert isinstance(exc, StarletteHTTPException)
    kind, title = _HTTP_KINDS.get(exc.status_code, ("http-error", "HTTP error"))
    detail = exc.detail if isinstance(exc.detail, str) else title
    return problem_response(exc.status_code, kind, title, detail,
                            headers=dict(exc.headers or {}))


async def _validation_error(request: Request, exc: Exception) -> JSONResponse:
    from fastapi.exceptions import RequestValidationError

    assert isinstance(exc, RequestValidationError)
    errors = [{"loc": [str(p) for p in e.get("loc", ())], "msg": str(e.get("msg", ""))}
              for e in exc.errors()]
    where = ", ".join(".".join(e["loc"]) for e in errors) or "request"
    return problem_response(422, "invalid-input", "Invalid input",
                            f"invalid request parameters: {where}", errors=errors)


async def _unhandled(request: Request, exc: Exception) -> JSONResponse:
    log.error("unhandled error on %s %s", request.method, request.url.path,
              exc_info=(type(exc), exc, exc.__traceback__))
    return problem_response(500, "internal-error", "Internal server error",
                            "the service failed on this request; the error was logged")


def install_problem_handlers(app: FastAPI) -> None:
    """Problem documents for ServiceProblem, HTTP errors (404, 405 with Allow) and request
    validation errors; a logged, bare 500 for everything else."""
    from fastapi.exceptions import RequestValidationError
    from starlette.exceptions import HTTPException as StarletteHTTPException

    app.add_exception_handler(ServiceProblem, _service_problem)
    app.add_exception_handler(StarletteHTTPException, _http_exception)
    app.add_exception_handler(RequestValidationError, _validation_error)
    app.add_exception_handler(Exception, _unhandled)
