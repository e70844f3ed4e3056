"""The torch path of ``scatterdet eval``: a training checkpoint run in eager PyTorch.

``sdk.eval_cli`` scores bundles and imports nothing above ``runtime/``; this module registers
the same ``eval`` command (its parser is ``sdk.eval_cli``'s) with :func:`load_detector` as the
command's loader, so that ``scatterdet eval RUN/model.safetensors`` works where the ``train``
extra is installed, and a bundle directory still loads without torch. Imports argparse only;
torch loads in :func:`load_detector`, and only for a checkpoint.
"""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import Any


def checkpoint_path(model: str | Path) -> Path | None:
    """The ``.safetensors`` file ``model`` names (a run folder: its ``model.safetensors``), or
    None when ``model`` is no checkpoint."""
    path = Path(model)
    if path.is_dir() and (path / "model.safetensors").exists():
        return path / "model.safetensors"
    return path if path.suffix == ".safetensors" else None


def load_detector(model: str, threads: int | None = None) -> Any:
    """An ``sdk.Detector`` for a bundle directory (onnxruntime) or a training checkpoint
    (``.safetensors`` with its run's ``config.json`` beside it, or the run folder; eager
    PyTorch, needs the ``train`` extra)."""
    path = Path(model)
    if path.is_dir() and (path / "manifest.json").exists():
        from sdk.detector import Detector

        return Detector(path, threads=threads)
    checkpoint = checkpoint_path(path)
    if checkpoint is None:
        raise ValueError(f"{model}: neither a bundle directory (manifest.json) nor a "
                         ".safetensors checkpoint")
    try:
        from export.checkpoint import load_torch_detector
    except ModuleNotFoundError as exc:  # a base install: no torch
        if (exc.name or "").split(".")[0] not in ("torch", "safetensors"):
            raise
        raise ValueError(f"{model}: a checkpoint runs in eager PyTorch, which needs the train "
                         f"extra (pip install 'scatterdet[train]'): {exc}") from None
    return load_torch_detector(checkpoint, threads=threads)


def add_parser(sub: argparse._SubParsersAction) -> None:
    """``sdk.eval_cli``'s ``eval`` command with :func:`load_detector` as its loader."""
    from sdk.eval_cli import add_parser as add_eval_parser

    add_eval_parser(sub)
    sub.choices["eval"].set_defaults(load_detector=load_detector)
