"""Fixtures shared across the test packages: one tiny random-weight bundle and one small
generated scene, each built once per session (an export takes ~15 s of the dynamo exporter).

Tests may use torch to BUILD the bundle; what the sdk / service tests then exercise runs on
onnxruntime alone."""

from __future__ import annotations

from pathlib import Path

import pytest

SCENE_SIZE = (160, 120)  # (width, height) of the small generated scene


def _random_model():
    """A SMALL-config model (64x48 network images) in eval mode with non-trivial BatchNorm
    statistics and a proposal head whose outputs vary between proposals."""
    import torch

    from train.config import ModelConfig
    from train.model import ScatterDet

    cfg = ModelConfig(image_size=(64, 48), min_spacing=0.08, max_points=400, voxel_size=0.08,
                      num_proposals=32, vote_nsample=8)
    torch.manual_seed(0)
    model = ScatterDet(cfg)
    gen = torch.Generator().manual_seed(1)
    with torch.no_grad():
        for m in model.modules():
            if isinstance(m, (torch.nn.BatchNorm1d, torch.nn.BatchNorm2d)):
                m.running_mean.normal_(0.0, 0.1, generator=gen)
                m.running_var.uniform_(0.5, 1.5, generator=gen)
                m.weight.uniform_(0.8, 1.2, generator=gen)
                m.bias.normal_(0.0, 0.1, generator=gen)
        for m in model.proposal.modules():
            if isinstance(m, torch.nn.Linear):
                m.weight.mul_(3.0)
    return model.eval()


@pytest.fixture(scope="session")
def tiny_bundle(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A random-weight bundle directory (its metrics hold a fake path, which the service
    must never reveal)."""
    from export.bundle import export_bundle

    out = tmp_path_factory.mktemp("tiny_bundle")
    export_bundle(_random_model(), out, train_config={"steps": 0, "note": "random init"},
                  data_info={"data": "synthetic", "root": str(out / "data")},
                  metrics={"map25": 0.0, "note": "/secret/path"}, model_version="test-1")
    return out


@pytest.fixture(scope="session")
def tiny_scene_dir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A generated scene directory: 6 frames of 160x120 with depth, 2D boxes, ground truth."""
    from synth.generate import generate_scene

    root = tmp_path_factory.mktemp("tiny_scene") / "synth_test"
    generate_scene(3, frames=6, size=SCENE_SIZE).write(root, "synth_test")
    return root
