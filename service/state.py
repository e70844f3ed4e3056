"""What one app holds for its whole life: the detector (loaded once), the settings, the
inference limiter, the metrics and the readiness flags. Routers reach it through
:func:`service_state`."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Protocol

from starlette.requests import Request

from sdk.detector import DetectionResult
from service.contract import DetectContract
from service.inference import InferenceLimiter
from service.limits import ServiceSettings
from service.metrics import ServiceMetrics
from service.schemas import ModelManifestSummary


class DetectorLike(Protocol):
    """What the service needs of a detector: :class:`sdk.Detector` (``bundle`` is read when
    present, for ``/v1/model`` and readiness)."""

    classes: tuple[str, ...]
    model_info: dict[str, str]

    def detect(self, scene: Any, *, use_2d_boxes: bool = True, max_frames: int | None = None,
               score_threshold: float | None = None, seed: int = 0,
               meshes: bool = False, refine: bool = True) -> DetectionResult: ...


@dataclass(eq=False)
class ServiceState:
    """detector: loaded once at start-up; contract: what its ``POST /detect`` accepts;
    bundle_verified: it came from a bundle that ``runtime.bundle.load_bundle`` verified
    (manifest, checksums, config hash); ready: that and the warm-up inference passed."""

    detector: DetectorLike
    limiter: InferenceLimiter
    metrics: ServiceMetrics
    model_summary: ModelManifestSummary
    bundle_verified: bool
    image_size: tuple[int, int]
    contract: DetectContract
    warmed_up: bool = False
    warmup_ms: float | None = None
    warmup_error: str | None = None

    @property
    def settings(self) -> ServiceSettings:
        return self.contract.settings

    @property
    def ready(self) -> bool:
        return self.warmed_up and self.warmup_error is None


def service_state(request: Request) -> ServiceState:
    state: ServiceState = request.app.state.service
    return state
