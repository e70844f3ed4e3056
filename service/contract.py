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
from dataclasses import dataclass
from typing import Any

from runtime.reach import ModelReach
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

IMAGE_FORMATS = {"JPEG": "JPEG", "MPO": "JPEG", "PNG": "PNG"}
"""PIL format names accepted (MPO: multi-picture JPEG, as phones write), and what they are."""

IMAGE_MEDIA_TYPES = {"JPEG": "image/jpeg", "PNG": "image/png"}
"""The media type of each accepted image format (the ``frames`` parts' encoding)."""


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
