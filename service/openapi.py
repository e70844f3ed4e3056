"""The app's OpenAPI document: FastAPI's, from the routes and the pydantic models of
:mod:`service.schemas`, plus what those cannot say.

- The multipart body of ``POST /detect`` (:func:`detect_request_body`), built from the app's
  :class:`~service.contract.DetectContract`: the limits of its settings, its model's labels,
  reach and meshes, and the scene contract's tolerances (``runtime.scene``), the same values
  the form's checks use. What JSON Schema cannot express (one camera per image, a rigid
  rotation, 2D boxes inside their image, a camera view inside the voxel grid) the
  descriptions say.
- Error bodies as ``application/problem+json``.
- With API keys (:mod:`service.auth`), the bearer scheme and its 401 on every operation that
  needs a key.
"""

from __future__ import annotations

from typing import Any

from runtime.scene import (
    BOTTOM_ROW_TOLERANCE,
    BOX_TOLERANCE_PX,
    INTRINSICS_TOLERANCE,
    MAX_INTRINSICS_PX,
    MIN_IMAGE_SIDE,
    RIGID_TOLERANCE,
)
from service.auth import OPEN_PATHS, REALM, SECURITY_SCHEME
from service.contract import (
    IMAGE_MEDIA_TYPES,
    MAX_FRAMES_MAX,
    SEED_MAX,
    DetectContract,
    closed_interval,
)
from service.problems import PROBLEM_JSON

PROBLEM_REF = "#/components/schemas/ProblemDetails"


def _number(**keywords: Any) -> dict[str, Any]:
    return {"type": "number", **keywords}


def _within(centre: float, tolerance: float) -> dict[str, Any]:
    """A number the validators take for ``centre`` (``abs(v - centre) <= tolerance``)."""
    lowest, highest = closed_interval(centre, tolerance)
    return _number(minimum=lowest, maximum=highest)


def _row(*items: dict[str, Any], **extra: Any) -> dict[str, Any]:
    """An array of exactly ``len(items)`` entries, the i-th following ``items[i]``."""
    return {"type": "array", "prefixItems": list(items), "minItems": len(items),
            "maxItems": len(items), **extra}


def intrinsics_schema() -> dict[str, Any]:
    """``K``: [[fx, s, cx], [0, fy, cy], [0, 0, 1]] pixels with fx, fy > 0, or 4x4 whose
    top-left 3x3 is that (``runtime.scene.validate_intrinsics``)."""
    focal = _number(exclusiveMinimum=0, maximum=MAX_INTRINSICS_PX)
    pixels = _number(minimum=-MAX_INTRINSICS_PX, maximum=MAX_INTRINSICS_PX)
    zero, one = _within(0.0, INTRINSICS_TOLERANCE), _within(1.0, INTRINSICS_TOLERANCE)
    rows = ((focal, pixels, pixels), (zero, focal, pixels), (zero, zero, one))
    free = _number()  # the unused entries of a 4x4
    return {"anyOf": [_row(*(_row(*r) for r in rows)),
                      _row(*(_row(*r, free) for r in rows), _row(free, free, free, free))],
            "description": "intrinsics [[fx, s, cx], [0, fy, cy], [0, 0, 1]] in pixels of its "
                           "image, fx and fy > 0; or 4x4 whose top-left 3x3 is that"}


def pose_schema(contract: DetectContract) -> dict[str, Any]:
    """``pose``: 4x4 camera-to-world with a rotation block (each entry of a rotation lies in
    [-1, 1]; ``RIGID_TOLERANCE`` of slack), the translation inside the voxel grid's reach
    when known, and the bottom row 0 0 0 1 (``runtime.scene.validate_pose``)."""
    rotation = _number(minimum=-(1.0 + RIGID_TOLERANCE), maximum=1.0 + RIGID_TOLERANCE)
    reach = contract.reach
    translation = (_number() if reach is None else
                   _number(minimum=-reach.coordinate_limit_m, maximum=reach.coordinate_limit_m))
    zero, one = _within(0.0, BOTTOM_ROW_TOLERANCE), _within(1.0, BOTTOM_ROW_TOLERANCE)
    seen = ("" if reach is None else
            f" The camera's view out to {reach.depth_max_m:g} m (the model's largest depth) "
            f"must stay within {reach.coordinate_limit_m:g} m of the world origin (the voxel "
            "grid): |translation| + depth_max x |ray through the farthest image corner|.")
    return _row(*[_row(rotation, rotation, rotation, translation)] * 3,
                _row(zero, zero, zero, one),
                description="4x4 camera-to-world (OpenCV camera; world z up, metres): "
                            f"R t; 0 0 0 1 with R a rotation (|R^T R - I| < {RIGID_TOLERANCE:g}"
                            ", det R > 0)." + seen + " A pose holding NaN or inf (JSON NaN / "
                            "Infinity / null entries) marks its frame invalid: it is "
                            "skipped with a warning.")


def boxes2d_schema(contract: DetectContract) -> dict[str, Any]:
    """``boxes2d``: up to ``max_boxes_per_frame`` boxes labelled with the model's classes
    (``runtime.scene.validate_boxes2d``), or null."""
    coordinate = _number(minimum=-BOX_TOLERANCE_PX)
    box = {"type": "object", "additionalProperties": False, "required": ["label", "bbox"],
           "properties": {
               "label": {"type": "string", "enum": list(contract.labels)},
               "bbox": _row(coordinate, coordinate, coordinate, coordinate,
                            description="[x0, y0, x1, y1] pixels of the image, x0 < x1 and "
                                        f"y0 < y1, inside it ({BOX_TOLERANCE_PX:g} px of "
                                        "slack, clipped)"),
               "score": _number(minimum=0.0, maximum=1.0, default=1.0)}}
    limit = contract.settings.max_boxes_per_frame if contract.labels else 0
    boxes = {"type": "array", "maxItems": limit, "items": box}
    return {"anyOf": [boxes, {"type": "null"}],
            "description": "2D detections of the frame; at most max_boxes_total="
                           f"{contract.settings.max_boxes_total} in all frames together"}


def camera_schema(contract: DetectContract) -> dict[str, Any]:
    return {"type": "object", "additionalProperties": False, "required": ["K", "pose"],
            "properties": {"K": intrinsics_schema(), "pose": pose_schema(contract),
                           "boxes2d": boxes2d_schema(contract)},
            "description": "the camera of one image"}


def detect_request_body(contract: DetectContract) -> dict[str, Any]:
    """The OpenAPI ``requestBody`` of ``POST /detect`` under ``contract``."""
    s = contract.settings
    formats = list(IMAGE_MEDIA_TYPES.values())
    meshes: dict[str, Any] = {
        "type": "boolean", "default": False,
        "description": "add a reconstructed mesh per detection to the GLB response (needs "
                       "Accept: model/gltf-binary)"}
    if not contract.meshes:
        meshes.update(enum=[False], description="meshes need a model with the "
                                                "reconstruction branch; this one has none")
    properties: dict[str, Any] = {
        "frames": {"type": "array", "minItems": 1, "maxItems": s.max_frames,
                   "items": {"type": "string", "format": "binary"},
                   "description": f"the images ({' or '.join(formats)}), one file part each, "
                                  f"in frame order; each at least {MIN_IMAGE_SIDE}x"
                                  f"{MIN_IMAGE_SIDE} and at most max_image_pixels="
                                  f"{s.max_image_pixels} pixels and max_file_bytes="
                                  f"{s.max_file_bytes}; all together at most "
                                  f"max_total_pixels={s.max_total_pixels}"},
        "cameras": {"type": "array", "minItems": 1, "maxItems": s.max_frames,
                    "items": camera_schema(contract),
                    "description": "JSON: one camera per image, in image order (as many "
                                   "cameras as frames)"},
        "score_threshold": _number(minimum=0.0, maximum=1.0,
                                   description="keep detections scoring at least this "
                                               "(default: the bundle's)"),
        "max_frames": {"type": "integer", "minimum": 1, "maximum": MAX_FRAMES_MAX,
                       "description": "keyframes used (default: the bundle's)"},
        "return_points": {"type": "boolean", "default": False,
                          "description": "add the scattered points"},
        "use_2d_boxes": {"type": "boolean", "default": True,
                         "description": "scatter inside the 2D boxes"},
        "seed": {"type": "integer", "minimum": 0, "maximum": SEED_MAX, "default": 0,
                 "description": "seed of the point sampling"},
        "meshes": meshes,
        "refine": {"type": "boolean", "default": True,
                   "description": "fit the detections to the frames' 2D boxes and rescore "
                                  "them (bundles with the multi-view refinement); false: the "
                                  "boxes as the detection head decoded them"},
    }
    return {"required": True, "content": {"multipart/form-data": {
        "schema": {"type": "object", "required": ["frames", "cameras"],
                   "additionalProperties": False, "properties": properties},
        "encoding": {"frames": {"contentType": ", ".join(formats)},
                     "cameras": {"contentType": "application/json"}}}}}


def required_headers(**headers: str) -> dict[str, Any]:
    """The ``headers`` of an OpenAPI response that always carries them (name ->
    description)."""
    return {name: {"required": True, "schema": {"type": "string"}, "description": text}
            for name, text in headers.items()}


UNAUTHORIZED: dict[str, Any] = {
    "description": "no API key, or not one of the service's: send 'Authorization: Bearer "
                   "<key>'",
    "headers": required_headers(**{"WWW-Authenticate": f'Bearer realm="{REALM}"'}),
    "content": {PROBLEM_JSON: {"schema": {"$ref": PROBLEM_REF}}}}


def _problem_content(schema: dict[str, Any]) -> None:
    """Error responses that FastAPI gave application/json carry application/problem+json."""
    for path in schema.get("paths", {}).values():
        for op in path.values():
            for code, resp in op.get("responses", {}).items():
                content = resp.get("content", {})
                body = content.get("application/json")
                ref = (body or {}).get("schema", {}).get("$ref", "")
                if str(code)[0] in "45" and ref == PROBLEM_REF:
                    content[PROBLEM_JSON] = content.pop("application/json")


def _declare_bearer(schema: dict[str, Any]) -> None:
    """The bearer scheme, required by every operation outside ``auth.OPEN_PATHS``."""
    schema.setdefault("components", {}).setdefault("securitySchemes", {})[SECURITY_SCHEME] = {
        "type": "http", "scheme": "bearer",
        "description": "one of the service's API keys (scatterdet serve --api-key-file or "
                       "SCATTERDET_API_KEY)"}
    for path, item in schema.get("paths", {}).items():
        if path in OPEN_PATHS:
            continue
        for op in item.values():
            op["security"] = [{SECURITY_SCHEME: []}]
            op.setdefault("responses", {})["401"] = UNAUTHORIZED


def finish_openapi(schema: dict[str, Any], contract: DetectContract, detect_path: str,
                   bearer: bool) -> dict[str, Any]:
    """FastAPI's document of the app completed (see module doc): the request body of
    ``detect_path`` from ``contract``, problem+json errors, and the bearer scheme when the
    app has keys."""
    schema["paths"][detect_path]["post"]["requestBody"] = detect_request_body(contract)
    _problem_content(schema)
    if bearer:
        _declare_bearer(schema)
    return schema
