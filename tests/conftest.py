"""Fixtures shared across the test packages: one tiny random-weight bundle and one small
generated scene, each built once per session (an export takes ~15 s of the dynamo exporter).

Tests may use torch to BUILD the bundle; what the sdk / service tests then exercise runs on
onnxruntime alone."""

from __future__ import annotations

from pathlib import Path

import pytest

SCENE_SIZE = (160, 120)  # (width, height) of the small generated scene


SMALL = dict(image_size=(64, 48), min_spacing=0.08, max_points=400, voxel_size=0.08,
             num_proposals=32, vote_nsample=8)
"""The small model config of the tests (64x48 network images), as ModelConfig keywords."""


def make_model(cfg=None, seed: int = 0):
    """A randomly initialised model (default: the SMALL config) in eval mode, with non-trivial
    BatchNorm statistics and a proposal head whose outputs vary between proposals."""
    import torch

    from train.config import ModelConfig
    from train.model import ScatterDet

    cfg = cfg if cfg is not None else ModelConfig(**SMALL)
    torch.manual_seed(seed)
    model = ScatterDet(cfg)
    gen = torch.Generator().manual_seed(seed + 1)
    with torch.no_grad():
        for m in model.modules():
            if isinstance(m, (torch.nn.BatchNorm1d, torch.nn.BatchNorm2d)):
                m.running_mean.normal_(0.0, 0.1, generator=gen)
                m.running_var.uniform_(0.5, 1.5, generator=gen)
                m.weight.uniform_(0.8, 1.2, generator=gen)
                m.bias.normal_(0.0, 0.1, generator=gen)
        # spread the head's outputs so that labels, scores and boxes differ between proposals
        for m in model.proposal.modules():
            if isinstance(m, torch.nn.Linear):
                m.weight.mul_(3.0)
    return model.eval()


@pytest.fixture(scope="session")
def model_factory():
    """make_model(cfg=None, seed=0): a randomly initialised model in eval mode."""
    return make_model


@pytest.fixture(scope="session")
def tiny_bundle(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A random-weight bundle directory (its metrics hold a fake path, which the service
    must never reveal)."""
    from export.bundle import export_bundle

    out = tmp_path_factory.mktemp("tiny_bundle")
    export_bundle(make_model(), out, train_config={"steps": 0, "note": "random init"},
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
