"""ScatterDet's public API: multi-view 3D detection from posed RGB frames, torch-free."""

from sdk.detector import Detection, DetectionResult, Detector, default_bundle_path, load_scene

__all__ = ["Detection", "DetectionResult", "Detector", "default_bundle_path", "load_scene"]
