"""A run whose config has a plane sweep exports it; export.mvdepth sets and removes it; the
training config refuses a malformed one before a run starts."""

from __future__ import annotations

import json
import shutil

import pytest

from export.mvdepth import main, set_multiview_depth
from runtime.bundle import MANIFEST_NAME, load_bundle
from runtime.mvdepth import MultiViewDepthParams
from tests.conftest import TINY_SWEEP
from train.config import TrainConfig


def test_a_run_with_a_sweep_exports_it_and_the_tool_changes_or_removes_it(tiny_bundle,
                                                                         tmp_path):
    # the tiny bundle's run config has TINY_SWEEP (tests/conftest.py): export wrote it
    assert load_bundle(tiny_bundle).multiview_depth_params == MultiViewDepthParams.from_mapping(
        TINY_SWEEP)
    src = tmp_path / "src"
    shutil.copytree(tiny_bundle, src)
    params = MultiViewDepthParams(neighbours=3)
    out = tmp_path / "other_sweep"
    section = set_multiview_depth(src, params, out)
    assert section == params.to_mapping()
    assert load_bundle(out).multiview_depth_params == params
    # the source is left as it was
    assert load_bundle(src).multiview_depth_params.neighbours == TINY_SWEEP["neighbours"]
    with pytest.raises(FileExistsError, match="exists"):
        set_multiview_depth(src, params, out)
    assert main([str(out), "--off"]) == 0
    assert load_bundle(out).multiview_depth_params is None
    assert "multiview_depth" not in json.loads((out / MANIFEST_NAME).read_text())


def test_malformed_params_on_the_command_line_exit_with_the_field(tiny_bundle, tmp_path):
    src = tmp_path / "b"
    shutil.copytree(tiny_bundle, src)
    before = (src / MANIFEST_NAME).read_text()
    with pytest.raises(SystemExit, match=r"--params: --params.hypotheses must be an integer"):
        main([str(src), "--params", '{"hypotheses": 1}'])
    assert (src / MANIFEST_NAME).read_text() == before


def test_the_training_config_refuses_a_malformed_sweep():
    cfg = TrainConfig.from_dict({"multiview_depth": {"neighbours": 3}})
    assert cfg.multiview_depth_params() == MultiViewDepthParams(neighbours=3)
    assert TrainConfig.from_dict({}).multiview_depth_params() is None
    with pytest.raises(ValueError, match=r"unknown parameters \['depth'\]"):
        TrainConfig.from_dict({"multiview_depth": {"depth": 1}})
