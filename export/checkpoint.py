"""Training checkpoints as models: a run's ``.safetensors`` weights with its ``config.json``."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

from train.config import ModelConfig, TrainConfig
from train.model import ScatterDet


def run_config(checkpoint: Path) -> TrainConfig:
    """The TrainConfig saved beside a checkpoint (its run directory's config.json; for a
    snapshot in the run's ``snapshots/``, the one a folder up)."""
    parent = Path(checkpoint).parent
    for path in (parent / "config.json", parent.parent / "config.json"):
        if path.exists():
            return TrainConfig.load(path)
    raise ValueError(f"{checkpoint}: no config.json beside it (is it a run directory?)")


def load_model(checkpoint: str | Path, model_config: ModelConfig | None = None) -> ScatterDet:
    """A ScatterDet in eval mode with the checkpoint's weights."""
    from train.trainer import load_weights

    path = Path(checkpoint)
    cfg = model_config or run_config(path).model
    model = ScatterDet(cfg)
    load_weights(model, path)
    return model.eval()


def load_torch_detector(checkpoint: str | Path, threads: int | None = None) -> Any:
    """An ``sdk.Detector`` that runs a checkpoint in eager PyTorch (evaluation, benchmarks)."""
    from export.torch_runner import TorchStageRunner
    from sdk.detector import Detector

    model = load_model(checkpoint)
    info = {"name": "scatterdet", "version": f"torch:{Path(checkpoint).name}"}
    return Detector.from_runner(TorchStageRunner(model, threads), model.glue,
                                model.cfg.classes, info,
                                shape_grid=model.cfg.shape_grid if model.cfg.shape_code_dim
                                else None,
                                multiview_depth=run_config(checkpoint).multiview_depth_params())


def describe(checkpoint: str | Path) -> dict[str, Any]:
    """The run record of a checkpoint: its config and, when present, its metrics."""
    path = Path(checkpoint)
    rec: dict[str, Any] = {"checkpoint": str(path), "config": run_config(path).to_dict()}
    metrics = path.parent / "metrics.json"
    if metrics.exists():
        rec["metrics"] = json.loads(metrics.read_text())
    return rec
