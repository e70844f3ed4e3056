"""Pydantic models of the service's requests and responses (they make its OpenAPI schema).

The ``POST /detect`` body is multipart/form-data (images are files) whose rules depend on the
app (its limits and model), so its schema is built per app by
:func:`service.openapi.detect_request_body`. Arrays are nested lists: ``center`` (3,) world
frame, metres; ``corners`` (8, 3).
"""

from __future__ import annotations

from typing import Annotated, Any, Literal

from pydantic import BaseModel, ConfigDict, Field

Vector3 = Annotated[list[float], Field(min_length=3, max_length=3)]


class ModelIdentity(BaseModel):
    name: str
    version: str


class DetectedObject3D(BaseModel):
    """One detected object: an oriented box in the world frame (z up, metres)."""

    label: str
    score: float
    center: Vector3 = Field(description="geometric centre of the box")
    size: Vector3 = Field(description="full extents (dx, dy, dz) along the box's own axes")
    yaw: float = Field(description="radians about world +z, counter-clockwise from above")
    corners: Annotated[list[Vector3], Field(min_length=8, max_length=8)]


BoxSource = Literal["given", "bundle", "user", "none"]
"""Where a detection's 2D boxes came from (``sdk.detector.BOX_SOURCES``)."""


class DetectedBox2D(BaseModel):
    """One 2D box a 2D detector found in a keyframe (pixels of that image)."""

    label: str = Field(description="one of the model's classes")
    bbox: Annotated[list[float], Field(min_length=4, max_length=4)] = Field(
        description="[x0, y0, x1, y1] pixels of the image")
    score: float = Field(ge=0.0, le=1.0)


class DetectionResponse(BaseModel):
    """What ``POST /detect`` answers in JSON."""

    model: ModelIdentity
    detections: list[DetectedObject3D] = Field(description="highest score first")
    keyframes: list[int] = Field(description="indices of the images used")
    used_2d_boxes: bool
    box_source: BoxSource = Field(
        description="where the 2D boxes came from: given with the request, the bundle's 2D "
                    "detector, the 2D detector the server was started with (--detector2d), "
                    "or none (whole images scattered)")
    boxes2d: dict[str, list[DetectedBox2D]] | None = Field(
        None, description="when box_source is bundle or user: per keyframe (its image index "
                          "as a string) the 2D boxes the detector found and the run used")
    warnings: list[str] = Field(description="frames skipped (NaN/inf poses) and why")
    timings_ms: dict[str, float] = Field(description="milliseconds per stage, in order")
    points: list[Vector3] | None = Field(
        None, description="scattered points, world frame, metres (with return_points)")
    surface_scores: list[float] | None = Field(
        None, description="surface score of each point in (0, 1) (with return_points)")


class ProblemDetails(BaseModel):
    """An error (RFC 9457 ``application/problem+json``)."""

    model_config = ConfigDict(extra="allow")

    type: str = Field(description="urn:scatterdet:problem:<kind>")
    title: str
    status: int
    detail: str = Field(description="what is wrong, and where")
    limit: str | None = Field(None, description="the limit crossed (413)")
    limit_value: float | None = None
    actual: float | None = None
    frame: int | None = Field(None, description="index of the offending image / camera")
    field: str | None = Field(None, description="the offending field (image, K, pose, ...)")
    retry_after: int | None = Field(None, description="seconds (503), as in Retry-After")


class HealthStatus(BaseModel):
    status: Literal["ok"]


class ReadinessStatus(BaseModel):
    status: Literal["ready", "not_ready"]
    bundle_verified: bool = Field(description="bundle loaded through load_bundle (checksums)")
    warmed_up: bool
    warmup_ms: float | None = None
    reason: str | None = None


class Detector2DSummary(BaseModel):
    """What finds 2D boxes in requests that come without them."""

    source: Literal["user", "bundle", "none"] = Field(
        description="user: the 2D detector the server was started with (--detector2d); "
                    "bundle: the bundle's own 2D detector stage; none: whole images")
    user: dict[str, Any] | None = Field(
        default=None, description="the user's 2D detector (kind, file name, layout, class map "
                                  "size, thresholds) when source is user")


class ModelManifestSummary(BaseModel):
    """The served bundle's manifest without internals (no files, paths or hashes)."""

    name: str
    version: str
    format_version: str | None = None
    created: str | None = None
    producer: dict[str, str] | None = None
    classes: list[str]
    image_size: list[int] | None = None
    feature_size: list[int] | None = None
    keyframes: int | None = None
    glue: dict[str, Any] = Field(default_factory=dict)
    decode: dict[str, Any] = Field(default_factory=dict)
    metrics: dict[str, Any] | None = None
    detector2d: Detector2DSummary = Field(
        default_factory=lambda: Detector2DSummary(source="none"),
        description="the 2D detector of requests without 2D boxes")
