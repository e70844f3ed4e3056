"""The spot check's scene regeneration and modes (the figures themselves are reproduced on the
shipped bundle by tests/sdk/test_shipped_model.py)."""

from __future__ import annotations

import json
from types import SimpleNamespace

import numpy as np
import pytest

from runtime.scene import read_scene
from sdk.spot_check import MODES, main, regenerate_val_scenes, spot_check_modes
from synth.generate import generate_scene, scene_seed

DATA = {"scenes": ["synth_000300", "synth_000301"], "generator_seed": 4,
        "generator_frames": 6, "generator_size": [160, 120]}


def test_a_regenerated_scene_is_the_generators_val_scene_of_that_index(tmp_path):
    (path,) = regenerate_val_scenes({"data": DATA}, ["synth_000301"], tmp_path)
    assert path.name == "synth_000301"
    again = generate_scene(scene_seed(4, "val", 1), frames=6, size=(160, 120))
    scene = read_scene(path)
    assert len(scene.frames) == 6
    np.testing.assert_allclose(scene.frames[0].pose, again.frames[0].pose, atol=1e-6)


def test_a_manifest_that_cannot_regenerate_its_scenes_is_refused_by_field(tmp_path):
    with pytest.raises(ValueError, match=r"no \['generator_seed'"):
        regenerate_val_scenes({"data": {"scenes": ["a"]}}, ["a"], tmp_path)
    with pytest.raises(ValueError, match="'synth_000999' is not a val scene"):
        regenerate_val_scenes({"data": DATA}, ["synth_000999"], tmp_path)


def test_images_only_is_checked_only_where_the_bundle_has_a_2d_detector():
    def det(has):
        return SimpleNamespace(pipeline=SimpleNamespace(has_detector2d=has))

    assert spot_check_modes(det(True)) == list(MODES)
    assert spot_check_modes(det(False)) == ["given", "whole_images"]


def test_the_command_refuses_a_manifest_without_val_scenes(tmp_path):
    (tmp_path / "manifest.json").write_text(json.dumps({"metrics": {}}))
    with pytest.raises(SystemExit, match="metrics.evaluation.scenes holds no val scenes"):
        main([str(tmp_path)])
