"""``GET /viewer``: the browser viewer (:mod:`sdk.viewer`) with an upload form that posts
images and a cameras.json to ``POST /detect`` and shows the answer in 3D.

The page is rendered once per class list and kept; it needs nothing else from the server
(three.js and the viewer's script are inlined) and, by its Content-Security-Policy, may
fetch nothing but this origin. Not part of the API's OpenAPI schema.
"""

from __future__ import annotations

from functools import lru_cache

from fastapi import APIRouter, Request
from fastapi.responses import HTMLResponse

from sdk.viewer import ViewerNotBuilt, upload_page
from service.problems import ServiceProblem
from service.state import service_state

router = APIRouter(tags=["viewer"])

CONTENT_SECURITY_POLICY = ("default-src 'none'; script-src 'unsafe-inline'; "
                           "style-src 'unsafe-inline'; img-src data: blob:; connect-src 'self'; "
                           "base-uri 'none'; form-action 'none'; frame-ancestors 'none'")
"""What the served page may load: its own inline script and style, images it makes, and
requests to this origin (POST /detect)."""


class ViewerUnavailable(ServiceProblem):
    """The server's checkout has no built viewer page (``viewer/dist/viewer.html``)."""

    status = 404
    kind = "viewer-not-built"
    title = "The viewer page is not built on this server"


@lru_cache(maxsize=4)
def _page(classes: tuple[str, ...]) -> str:
    return upload_page(classes)


@router.get("/viewer", response_class=HTMLResponse, include_in_schema=False)
async def viewer(request: Request) -> HTMLResponse:
    """The viewer page with its upload form."""
    state = service_state(request)
    try:
        page = _page(tuple(state.detector.classes))
    except ViewerNotBuilt as exc:
        raise ViewerUnavailable(str(exc)) from None
    return HTMLResponse(page, headers={"Content-Security-Policy": CONTENT_SECURITY_POLICY,
                                       "X-Content-Type-Options": "nosniff",
                                       "Cache-Control": "no-cache"})


__all__ = ["CONTENT_SECURITY_POLICY", "ViewerUnavailable", "router"]
