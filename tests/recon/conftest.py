"""Fixtures of the reconstruction tests: a small random model with the reconstruction branch
(the SMALL config of tests/conftest.py plus a tiny shape decoder) and its bundle, exported
once per session."""

from __future__ import annotations

from pathlib import Path

import pytest

RECON = dict(shape_code_dim=8, shape_hidden=32, shape_layers=2, shape_frequencies=2,
             shape_grid=12)
"""The tiny reconstruction branch of these tests, as ModelConfig keywords."""


@pytest.fixture(scope="session")
def recon_model(model_factory):
    import torch

    from train.config import ModelConfig

    small = dict(image_size=(64, 48), min_spacing=0.08, max_points=400, voxel_size=0.08,
                 num_proposals=32, vote_nsample=8)
    model = model_factory(ModelConfig(**small, **RECON), seed=3)
    with torch.no_grad():  # a decoder whose zero level set crosses the unit box
        model.shape_decoder.out.bias.fill_(0.0)
    return model


@pytest.fixture(scope="session")
def recon_bundle(recon_model, tmp_path_factory: pytest.TempPathFactory) -> Path:
    from export.bundle import export_bundle

    out = tmp_path_factory.mktemp("recon_bundle")
    export_bundle(recon_model, out, train_config={"steps": 0, "note": "random init"})
    return out


@pytest.fixture(scope="session")
def recon_scene():
    """A generated scene (6 frames of 160x120, with 2D boxes and object meshes)."""
    from synth.generate import generate_scene

    return generate_scene(5, frames=6, size=(160, 120), scene_points=2000)
