"""An app served by uvicorn in a thread of the test process, on a free loopback port: quicker
to start than a ``scatterdet serve`` process, for tests that need a real HTTP server over
an app they build (schemathesis runs, logs captured with caplog)."""

from __future__ import annotations

import contextlib
import threading
import time
from collections.abc import Iterator
from typing import Any

import httpx
import uvicorn


@contextlib.contextmanager
def served(app: Any, ready_timeout: float = 120.0, **config: Any) -> Iterator[str]:
    """``app`` served until the block ends, once ``/readyz`` answers 200 (the warm-up);
    yields its base URL. config: more ``uvicorn.Config`` arguments (default: warnings only,
    no access log; ``log_config=None`` leaves logging to the caller, as caplog wants)."""
    options = {"log_level": "warning", "access_log": False, **config}
    server = uvicorn.Server(uvicorn.Config(app, host="127.0.0.1", port=0, **options))
    thread = threading.Thread(target=server.run, daemon=True)
    thread.start()
    deadline = time.monotonic() + ready_timeout
    while not server.started:
        if not thread.is_alive() or time.monotonic() > deadline:
            raise RuntimeError("uvicorn did not start")
        time.sleep(0.05)
    url = f"http://127.0.0.1:{server.servers[0].sockets[0].getsockname()[1]}"
    try:
        while httpx.get(url + "/readyz", timeout=10).status_code != 200:
            if time.monotonic() > deadline:
                raise RuntimeError(f"{url} not ready after {ready_timeout} s")
            time.sleep(0.1)
        yield url
    finally:
        server.should_exit = True
        thread.join(timeout=60)
