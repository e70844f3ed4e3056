"""Glue replay: the PyTorch stages on the ONNX run's glue decisions reproduce its boxes, and a
reference chain that computes something else is caught."""

from __future__ import annotations

import numpy as np
import pytest

from export.replay import ReplayRunner, replay_parity
from export.torch_runner import TorchStageRunner
from runtime.bundle import load_bundle
from runtime.pipeline import OnnxStageRunner, StageDispatch
from sdk.detector import Detector
from sdk.evaluate import evaluate

GLUE = {"score_threshold": 0.05, "max_detections": 128, "nms_iou": 0.25}


class _ShiftVotes(StageDispatch):
    """A reference whose backbone puts every vote 0.5 m off in x."""

    def __init__(self, inner):
        self.inner = inner

    def _run(self, stage, inputs):
        out = dict(getattr(self.inner, stage)(**inputs))
        if stage == "backbone":
            out["vote_xyz"] = out["vote_xyz"] + np.array([0.5, 0.0, 0.0], np.float32)
        return out


def _replay(bundle_dir, model, scene_dir, reference=None):
    bundle = load_bundle(bundle_dir)
    ref = reference or TorchStageRunner(model)
    runner = ReplayRunner(OnnxStageRunner(bundle), ref, bundle.glue, len(model.cfg.classes))
    det = Detector.from_runner(runner, bundle.glue, model.cfg.classes)
    ev = evaluate(det, [scene_dir, scene_dir], max_frames=6, progress=False)
    return runner, replay_parity(list(ev.scenes), list(ev.results), runner.results, **GLUE,
                                 errors=runner.errors)


@pytest.fixture(scope="module")
def model(model_factory):
    return model_factory()  # the weights of the session's tiny_bundle


def test_replay_of_the_exported_model_matches_every_box(tiny_bundle, tiny_scene_dir, model):
    runner, rep = _replay(tiny_bundle, model, tiny_scene_dir)
    assert rep["passed"], rep["failures"]
    t = rep["totals"]
    assert t["onnx"] == t["torch"] == t["matched"] > 0 and t["unexcused"] == 0
    assert len(runner.results) == 2  # one per pipeline run
    assert set(rep["stage_errors"]) == {"image_encoder", "point_features", "backbone",
                                        "proposal"}
    assert rep["stage_errors"]["proposal"]["center"]["max_rel"] < 1e-4
    assert rep["stage_errors"]["backbone"]["vote_xyz"]["max_abs"] < 1e-4


def test_replay_catches_a_reference_that_computes_something_else(tiny_bundle, tiny_scene_dir,
                                                                 model):
    runner, rep = _replay(tiny_bundle, model, tiny_scene_dir,
                          reference=_ShiftVotes(TorchStageRunner(model)))
    assert not rep["passed"]
    assert rep["failures"] and "unmatched on the same glue" in rep["failures"][0]
    assert rep["stage_errors"]["backbone"]["vote_xyz"]["max_abs"] == pytest.approx(0.5, abs=1e-4)


def test_replay_parity_refuses_misaligned_results():
    with pytest.raises(ValueError, match="2 scenes, 1 primary"):
        replay_parity(["a", "b"], [object()], [object(), object()], **GLUE)
