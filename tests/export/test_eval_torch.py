"""``export.eval_torch``: the torch path of ``scatterdet eval`` (a training checkpoint), wired
into the command that ``sdk.eval_cli`` defines, which itself imports nothing above runtime."""

from __future__ import annotations

import pytest

from export.eval_torch import checkpoint_path, load_detector


def test_the_eval_command_loads_models_through_export():
    from sdk.cli import build_parser

    args = build_parser().parse_args(["eval", "runs/x/model.safetensors"])
    assert args.load_detector is load_detector
    assert args.run.__module__ == "sdk.eval_cli"


def test_checkpoint_path_takes_a_file_or_a_run_folder(tmp_path):
    (tmp_path / "model.safetensors").write_bytes(b"")
    assert checkpoint_path(tmp_path) == tmp_path / "model.safetensors"
    assert checkpoint_path(tmp_path / "snap_100.safetensors") == tmp_path / "snap_100.safetensors"
    assert checkpoint_path(tmp_path / "model.onnx") is None


def test_load_detector_rejects_a_path_that_is_no_model(tmp_path):
    with pytest.raises(ValueError, match="neither a bundle directory"):
        load_detector(str(tmp_path))


def test_load_detector_loads_a_bundle_directory_with_onnxruntime():
    from sdk.detector import Detector, default_bundle_path

    detector = load_detector(str(default_bundle_path()), threads=1)
    assert isinstance(detector, Detector) and not detector.model_info["version"].startswith("torch")
