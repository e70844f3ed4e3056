"""Write a deployment bundle: the four verified ``.onnx`` stages (and ``shape_decoder.onnx``
when the model has the reconstruction branch) and ``manifest.json``
(DESIGN.md "Bundle"; read back by ``runtime.bundle.load_bundle``).

Parameters travel with the model (STYLE.md rule 5): the manifest carries every glue
parameter, the class list, mean sizes, heading bins, depth bins and thresholds, the full model
config and the training config, data and metrics it came from, and the parity of every stage
(onnxruntime vs PyTorch). The key fields are mirrored into each ``.onnx`` file's
``metadata_props``.
"""

from __future__ import annotations

import dataclasses
import datetime as _dt
import importlib.metadata
import json
import math
import platform
import tomllib
from collections.abc import Mapping
from pathlib import Path
from types import SimpleNamespace
from typing import Any

import numpy as np
import onnx
import onnxruntime
import torch

from export.onnx_export import OPSET, PARITY_RTOL, export_stage
from export.torch_runner import TorchStageRunner
from export.wrappers import model_stages
from runtime.bundle import (
    FORMAT_VERSION,
    MANIFEST_NAME,
    MULTIVIEW_DEPTH,
    NO_BOX_STAGES,
    PREDICTED_BOX_STAGES,
    SessionSettings,
    config_sha256,
    write_manifest,
)
from runtime.meshing import DEFAULT_MESH_GRID, GRID_MARGIN
from runtime.mvdepth import MultiViewDepthParams
from runtime.pipeline import Pipeline, RecordingRunner
from train.model import ScatterDet

__all__ = ["MODEL_NAME", "export_bundle", "producer_version", "scene_stage_inputs"]

STAGE3_STAGES: tuple[str, ...] = tuple(NO_BOX_STAGES)
"""The stages of stage 3 (backbone, proposal): what every stage-3 detector of a bundle has."""

MODEL_NAME = "scatterdet"
_ROOT = Path(__file__).resolve().parents[1]


def producer_version() -> str:
    """The scatterdet package version (installed metadata, else pyproject.toml)."""
    try:
        return importlib.metadata.version("scatterdet")
    except importlib.metadata.PackageNotFoundError:
        pass
    try:
        data = tomllib.loads((_ROOT / "pyproject.toml").read_text(encoding="utf-8"))
        return str(data["project"]["version"])
    except (OSError, KeyError, tomllib.TOMLDecodeError):
        return "unknown"


def _jsonable(value: Any) -> Any:
    """Plain JSON data: tuples to lists, numpy scalars to Python, Paths to str, non-finite
    floats to None (strict JSON has no NaN)."""
    if dataclasses.is_dataclass(value) and not isinstance(value, type):
        value = dataclasses.asdict(value)
    if isinstance(value, Mapping):
        return {str(k): _jsonable(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_jsonable(v) for v in value]
    if isinstance(value, np.ndarray):
        return _jsonable(value.tolist())
    if isinstance(value, np.generic):
        value = value.item()
    if isinstance(value, float) and not math.isfinite(value):
        return None
    if isinstance(value, (str, int, float, bool)) or value is None:
        return value
    if isinstance(value, Path):
        return str(value)
    raise TypeError(f"cannot write {type(value).__name__} into the manifest: {value!r}")


def scene_stage_inputs(model: ScatterDet, scene: Any, seed: int = 0
                       ) -> dict[str, dict[str, np.ndarray]]:
    """The inputs every stage sees when ``model`` (eager PyTorch) runs the pipeline on a real
    scene, for the export's parity check.

    scene: anything with ``images`` (F, 3, H, W) float32 at network size, ``K`` (3, 3) or
    (F, 3, 3) network-image intrinsics, ``poses`` (F, 4, 4) and optional ``boxes`` /
    ``labels`` per frame (network pixels), e.g. a ``train.data.Sample``.
    Stages the run did not reach (no points scattered) are absent.
    """
    rec = RecordingRunner(TorchStageRunner(model))
    Pipeline.with_params(model.glue, model.cfg.num_classes, rec).run(
        np.asarray(scene.images, dtype=np.float32), np.asarray(scene.K), np.asarray(scene.poses),
        getattr(scene, "boxes", None), getattr(scene, "labels", None),
        rng=np.random.default_rng(seed))
    return rec.inputs


def export_bundle(
    model: ScatterDet,
    out_dir: str | Path,
    *,
    train_config: Mapping[str, Any] | None = None,
    data_info: Mapping[str, Any] | None = None,
    metrics: Mapping[str, Any] | None = None,
    parity_scene: Any = None,
    model_name: str = MODEL_NAME,
    model_version: str | None = None,
    keyframes: int = 50,
    opset: int = OPSET,
    rtol: float = PARITY_RTOL,
    no_box: ScatterDet | None = None,
    no_box_info: Mapping[str, Any] | None = None,
    predicted: ScatterDet | None = None,
    predicted_info: Mapping[str, Any] | None = None,
) -> dict[str, Any]:
    """Export ``model`` as a bundle in ``out_dir``; returns the manifest written.

    no_box: the no-box detector (``export.no_box.no_box_model``: ``model`` with other stage-3
    weights), exported as the stages of ``runtime.bundle.NO_BOX_STAGES`` with float16 weight
    storage and checked as the others (its real-scene case: ``parity_scene`` without its 2D
    boxes); no_box_info: where its weights come from, stored as the manifest's
    ``no_box_detector``. predicted / predicted_info: the predicted-box detector, likewise
    (``runtime.bundle.PREDICTED_BOX_STAGES``, the manifest's ``predicted_box_detector``; its
    real-scene case: ``parity_scene`` with its boxes). The base model's backbone and proposal
    are stored in float16 too where their weights are exactly float16
    (``export.onnx_export.store_weights_fp16``; float32 weights stay float32).

    Every stage is exported, checked and held equal to PyTorch on its example inputs at two
    sizes (and on ``parity_scene``'s real stage inputs when given, see
    :func:`scene_stage_inputs`); a stage over ``rtol`` raises ``ParityError`` and no manifest
    is written. train_config / data_info / metrics: JSON-able records of the run the weights
    came from (a ``TrainConfig.to_dict()``, the data split, the scores), stored verbatim.
    model_version defaults to the producing code's version; keyframes: frames per scene the
    runtime should select (the paper evaluates with 50). The model's train/eval flags are
    restored afterwards.
    """
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    manifest_path = out / MANIFEST_NAME
    manifest_path.unlink(missing_ok=True)  # a failed export must not leave a stale manifest

    cfg = model.cfg
    cfg_dict = _jsonable(cfg.to_dict())
    csha = config_sha256(cfg_dict)
    version = producer_version()
    mversion = model_version or version
    meta = {
        "format_version": FORMAT_VERSION,
        "model_name": model_name,
        "model_version": mversion,
        "producer": f"scatterdet {version}",
        "classes": json.dumps(list(cfg.classes)),
        "image_size": json.dumps(list(cfg.image_size)),
        "config_sha256": csha,
    }

    extra: dict[str, list[tuple[str, Mapping[str, np.ndarray]]]] = {}
    if parity_scene is not None:
        training = {m: m.training for m in model.modules()}
        try:
            for stage, arrays in scene_stage_inputs(model, parity_scene).items():
                extra[stage] = [("scene", arrays)]
        finally:
            for m, t in training.items():
                m.training = t

    stages = {}
    for stage in model_stages(cfg):
        stages[stage] = export_stage(model, stage, out / f"{stage}.onnx", opset=opset,
                                     metadata=meta, extra_cases=extra.get(stage, ()), rtol=rtol,
                                     weights_fp16=stage in STAGE3_STAGES)
    # the alternate stage-3 detectors: (model, stages, parity case, scene scattered whole,
    # manifest section, its weights' record, use)
    alternates = [
        (no_box, NO_BOX_STAGES, "scene_no_box", True, "no_box_detector", no_box_info,
         "run in place of backbone and proposal when no 2D boxes are used"),
        (predicted, PREDICTED_BOX_STAGES, "scene_predicted", False, "predicted_box_detector",
         predicted_info, "run in place of backbone and proposal on the bundle's own 2D "
         "detector's boxes (images only)")]
    for alt_model, alt_stages, case, whole, *_ in alternates:
        if alt_model is None:
            continue
        inputs: dict[str, dict[str, np.ndarray]] = {}
        if parity_scene is not None:
            inputs = scene_stage_inputs(alt_model, SimpleNamespace(
                images=parity_scene.images, K=parity_scene.K, poses=parity_scene.poses)
                if whole else parity_scene)
        for base, alt in alt_stages.items():
            cases = [(case, inputs[base])] if base in inputs else []
            stages[alt] = export_stage(alt_model, base, out / f"{alt}.onnx", opset=opset,
                                       metadata=meta, extra_cases=cases, rtol=rtol, name=alt,
                                       weights_fp16=True)

    glue = model.glue
    manifest: dict[str, Any] = {
        "format_version": FORMAT_VERSION,
        "model": {"name": model_name, "version": mversion},
        "producer": {"name": "scatterdet", "version": version},
        "created": _dt.datetime.now(_dt.UTC).isoformat(timespec="seconds"),
        "versions": {
            "python": platform.python_version(),
            "torch": torch.__version__,
            "onnx": onnx.__version__,
            "onnxruntime": onnxruntime.__version__,
            "numpy": np.__version__,
            "opset": opset,
        },
        "config_sha256": csha,
        "classes": list(cfg.classes),
        "image_size": list(cfg.image_size),
        "feature_size": list(cfg.feature_size),
        "glue": _jsonable(dataclasses.asdict(glue)),
        "depth": {"bins": cfg.depth_bins, "min": cfg.depth_min, "max": cfg.depth_max,
                  "discretisation": "linear"},
        "head": {"num_classes": cfg.num_classes, "mean_sizes": _jsonable(cfg.mean_sizes),
                 "heading_bins": cfg.heading_bins},
        "inference": {"keyframes": int(keyframes), "session": SessionSettings().to_dict(),
                      **({"mesh_grid": min(cfg.shape_grid, DEFAULT_MESH_GRID)}
                         if cfg.shape_code_dim else {})},
        "decode": {"nms_iou": glue.nms_iou, "score_threshold": glue.score_threshold,
                   "max_detections": glue.max_detections},
        "reconstruction": None if not cfg.shape_code_dim else {
            "code_dim": cfg.shape_code_dim, "grid": cfg.shape_grid, "grid_margin": GRID_MARGIN,
            "level": 0.0, "frame": "unit box: the box's local axes (x forward, y left, z up), "
            "centre at the origin, each axis divided by the box size, box = [-0.5, 0.5]^3",
            "decoder": "occupancy logits (> 0 inside), auto-decoder trained on the synth "
                       "shape library; meshed with marching cubes"},
        "model_config": cfg_dict,
        "train_config": None if train_config is None else _jsonable(train_config),
        "data": None if data_info is None else _jsonable(data_info),
        "metrics": None if metrics is None else _jsonable(metrics),
        "parity": {
            "definition": "max_rel = max|onnx - torch| / max(max|torch|, 1e-6), per output; "
                          "a stage's figure is the maximum over its outputs and cases",
            "rtol": rtol,
            "stages": {s: e.parity_dict(rtol) for s, e in stages.items()},
        },
        "stages": {s: {**e.spec.to_dict(), "exporter": e.exporter, "opset": e.opset}
                   for s, e in stages.items()},
    }
    sweep = None if train_config is None else train_config.get(MULTIVIEW_DEPTH)
    if sweep is not None:  # the plane sweep the run's detection stage was trained on
        manifest[MULTIVIEW_DEPTH] = MultiViewDepthParams.from_mapping(sweep).to_mapping()
    for alt_model, alt_stages, _case, _whole, section, info, use in alternates:
        if alt_model is not None:
            manifest[section] = {
                "stages": dict(alt_stages), "use": f"{use}; image and point stages shared",
                "weights": "stored float16 (exactly), computed float32",
                **_jsonable(dict(info or {}))}
    write_manifest(out, manifest)
    return manifest
