"""The HTTP layer: a FastAPI app over one :class:`sdk.Detector` (``POST /detect``).

    from sdk import Detector
    from service.app import create_app
    app = create_app(Detector("models/scatterdet-synth"))   # serve with uvicorn

Modules: ``app`` (the factory), ``routes_detect`` / ``routes_health`` (routers), ``schemas``
(pydantic models), ``inputs`` (multipart form -> validated frames), ``inference`` (the
threadpool behind a concurrency limit and a wait queue), ``limits`` (settings and the body
size middleware), ``problems`` (application/problem+json errors), ``metrics`` (Prometheus),
``cli`` (``scatterdet serve``). Torch-free, like ``sdk`` and ``runtime``.
"""
