"""What ``POST /detect`` accepts, defined once: the numbers and rules that the form's checks
(:mod:`service.inputs`) enforce and that its OpenAPI schema (:func:`service.schemas.
detect_request_body`) publishes.

:class:`DetectContract` is one app's: its limits (``ServiceSettings``), the 2D-box labels its
model knows, how far its voxel grid reaches (:class:`ModelReach`) and whether it can build
meshes. The tolerances of the scene contract come from ``runtime.scene``; :func:`closed_interval`
turns a tolerance into the exact bounds of the validators' float64 test, so that a number on
either side of a published bound is judged by the server as the schema says.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

from runtime.scene import CLASS_TO_ID
from service.limits import ServiceSettings

DETECT_FORM_FIELDS = ("frames", "cameras", "score_threshold", "max_frames", "return_points",
                      "use_2d_boxes", "seed", "meshes", "refine")
"""The parts of the ``POST /detect`` form; any other is refused."""

CAMERA_KEYS = ("K", "pose", "boxes2d")
BOX_KEYS = ("label", "bbox", "score")
MAX_FORM_FIELDS = 16
SEED_MAX = 2**32 - 1
MAX_FRAMES_MAX = 2**31 - 1

MAX_INTRINSICS_PX = 1e12
"""The largest magnitude of an entry of K (pixels): far beyond any camera, and small enough
that scaling K to the network's image size cannot overflow."""

IMAGE_FORMATS = {"JPEG": "JPEG", "MPO": "JPEG", "PNG": "PNG"}
"""PIL format names accepted (MPO: multi-picture JPEG, as phones write), and what they are."""

IMAGE_MEDIA_TYPES = {"JPEG": "image/jpeg", "PNG": "image/png"}
"""The media type of each accepted image format (the ``frames`` parts' encoding)."""


@dataclass(frozen=True)
class ModelReach:
    """How far from the world origin the model can place points: ``coordinate_limit_m`` =
    the voxel grid's reach (``runtime.voxelize.COORD_LIMIT`` x voxel_size), and the largest
    depth it predicts, ``depth_max_m`` (the manifest's depth range)."""

    coordinate_limit_m: float
    depth_max_m: float

    @classmethod
    def of(cls, detector: Any) -> ModelReach | None:
        """The reach of a bundle-backed detector; None when it has no bundle to say."""
        from runtime.voxelize import COORD_LIMIT

        bundle = getattr(detector, "bundle", None)
        glue = getattr(bundle, "glue", None)
        depth = (getattr(bundle, "manifest", None) or {}).get("depth") or {}
        if glue is None or not isinstance(depth, Mapping) or "max" not in depth:
            return None
        return cls(COORD_LIMIT * float(glue.voxel_size), float(depth["max"]))

    def frustum_extent(self, K: Any, size: tuple[int, int], translation: Any) -> float:
        """How far from the world origin (metres) a camera of intrinsics ``K`` (3, 3) pixels,
        image ``size`` = (width, height) and centre ``translation`` (3,) world frame sees, out
        to ``depth_max_m`` at most: |centre| + depth_max x a bound of the widest ray."""
        w, h = size
        fx, s, cx, fy, cy = (float(K[i][j]) for i, j in ((0, 0), (0, 1), (0, 2), (1, 1), (1, 2)))
        # the ray through pixel (u, v) is (x, y, 1) with y = (v - cy) / fy and
        # x = (u - cx - s y) / fx; over the image |y| <= dy and |x| <= dx (inf on overflow)
        dy = max(abs(cy), abs(h - cy)) / fy
        dx = (max(abs(cx), abs(w - cx)) + abs(s) * dy) / fx
        ray = math.hypot(dx, dy, 1.0)
        return math.hypot(*(float(v) for v in translation)) + self.depth_max_m * ray


@dataclass(frozen=True)
class DetectContract:
    """One app's ``POST /detect`` contract: settings (the limits), labels (the 2D-box labels
    its model knows: its classes that are in the scene contract's ``runtime.scene.CLASSES``),
    reach (None: not known, not checked) and meshes (the model can build meshes)."""

    settings: ServiceSettings
    labels: tuple[str, ...]
    reach: ModelReach | None = None
    meshes: bool = False

    @classmethod
    def of(cls, detector: Any, settings: ServiceSettings) -> DetectContract:
        return cls(settings=settings, labels=known_labels(tuple(detector.classes)),
                   reach=ModelReach.of(detector),
                   meshes=bool(getattr(detector, "has_reconstruction", False)))


def known_labels(classes: tuple[str, ...]) -> tuple[str, ...]:
    """The classes that the 2D-box contract knows (``runtime.scene.CLASSES``), in order."""
    return tuple(c for c in classes if c in CLASS_TO_ID)


def closed_interval(centre: float, tolerance: float) -> tuple[float, float]:
    """(lowest, highest) float64 v with ``abs(v - centre) <= tolerance`` as float64 computes
    it: the test of the scene validators, so that a schema bound and the server agree on the
    last bit (1 + 1e-6 rounds up, past what the test accepts)."""

    def accepted(v: float) -> bool:
        return abs(v - centre) <= tolerance

    bounds = []
    for direction in (-math.inf, math.inf):
        v = centre + math.copysign(tolerance, direction)
        while not accepted(v):
            v = math.nextafter(v, centre)
        while accepted(math.nextafter(v, direction)):
            v = math.nextafter(v, direction)
        bounds.append(v)
    return bounds[0], bounds[1]
