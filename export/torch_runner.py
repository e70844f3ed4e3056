"""Eager-PyTorch backend of ``runtime.pipeline``: the same four stage callables as
``OnnxStageRunner``, computed by the export wrappers (``export.wrappers``) of a ``ScatterDet``
in eval mode, for parity checks and benchmarks. Torch stays here and in ``train/``.
"""

from __future__ import annotations

from collections.abc import Mapping

import numpy as np
import torch

from export.onnx_export import run_torch, stage_spec
from export.wrappers import make_wrapper, model_stages
from runtime.bundle import NO_BOX_STAGES, check_stage_inputs
from runtime.pipeline import Pipeline, StageDispatch
from train.model import ScatterDet

__all__ = ["TorchStageRunner", "torch_pipeline"]

Arrays = dict[str, np.ndarray]


class TorchStageRunner(StageDispatch):
    """A ``runtime.pipeline.StageRunner`` running ``model``'s stages in eager PyTorch.

    The model is put in eval mode (BatchNorm on running statistics) for good; inputs are
    checked against the same specs as the ONNX graphs' (names, dtypes, ranks, static sizes).
    threads: torch intra-op threads (a process-wide setting), None to leave it; no_box_model:
    the no-box detector (``export.no_box.no_box_model``), whose backbone and proposal run as
    the stages ``backbone_no_box`` and ``proposal_no_box``.
    """

    def __init__(self, model: ScatterDet, threads: int | None = None,
                 no_box_model: ScatterDet | None = None) -> None:
        self.model = model.eval()
        self.specs = {s: stage_spec(model.cfg, s) for s in model_stages(model.cfg)}
        self.wrappers = {s: make_wrapper(model, s) for s in model_stages(model.cfg)}
        if no_box_model is not None:
            for base, alt in NO_BOX_STAGES.items():
                self.specs[alt] = self.specs[base]
                self.wrappers[alt] = make_wrapper(no_box_model.eval(), base)
        if threads is not None:
            torch.set_num_threads(int(threads))

    def _run(self, stage: str, inputs: Mapping[str, np.ndarray]) -> Arrays:
        spec = self.specs[stage]
        return run_torch(self.wrappers[stage], spec, check_stage_inputs(spec, inputs))


def torch_pipeline(model: ScatterDet, threads: int | None = None) -> Pipeline:
    """A ``runtime.pipeline.Pipeline`` over ``model`` in eager PyTorch (no bundle needed)."""
    return Pipeline.with_params(model.glue, model.cfg.num_classes,
                                TorchStageRunner(model, threads))
