"""Shared fixtures of the export tests: small configs and bundles exported once per session
(the dynamo exporter takes a few seconds per stage)."""

from __future__ import annotations

from dataclasses import replace
from types import SimpleNamespace

import numpy as np
import pytest

from export.bundle import export_bundle
from export.wrappers import ImageEncoderExport, synthetic_cameras
from train.config import ModelConfig
from train.model import ScatterDet

SMALL = ModelConfig(
    image_size=(64, 48),
    min_spacing=0.08,
    max_points=400,
    voxel_size=0.08,
    num_proposals=32,
    vote_nsample=8,
    # the shipped recipe: normals and viewing directions into the backbone, canonical frame,
    # centroid offsets into the backbone, vote groups spread over the ball, the multi-view
    # refinement of the detections, the aggregation's occlusion test
    point_geometry=True,
    canonical_yaw=True,
    centroid_radii=(0.3, 0.8),
    vote_spread=True,
    refine={},
    visibility=0.2,
)
CONFIGS = {
    "default": SMALL,
    # the paper's ablations: no multi-view features and no surface filter; dense grid points
    "single_view": replace(SMALL, multiview=False, surface_filter=False),
    "grid": replace(SMALL, point_sampling="grid", grid_spacing=0.3),
}


def synthetic_scene(cfg: ModelConfig, frames: int = 3, seed: int = 0) -> SimpleNamespace:
    """Synthetic-looking frames: smooth images, cameras on an arc, the depth they would see
    (feature resolution, usable as oracle depth), and 2D boxes with labels (network pixels)."""
    rng = np.random.default_rng(seed)
    depth, intr, poses = synthetic_cameras(cfg, frames, rng)
    s = cfg.feature_stride
    K = intr[0].copy()
    K[:2] *= s
    w, h = cfg.image_size
    images = ImageEncoderExport.dummy_inputs(cfg, scale=frames - 2, seed=seed)["images"]
    boxes, labels = [], []
    for _ in range(frames):
        x0 = rng.uniform(0, 0.3 * w, size=2)
        y0 = rng.uniform(0, 0.3 * h, size=2)
        b = np.stack([x0, y0, x0 + rng.uniform(0.4, 0.7) * w, y0 + rng.uniform(0.4, 0.7) * h],
                     axis=1)
        boxes.append(b.astype(np.float32))
        labels.append(rng.integers(0, cfg.num_classes, size=2))
    return SimpleNamespace(images=images, K=K, poses=poses, boxes=boxes, labels=labels,
                           depth=depth)


@pytest.fixture(scope="session")
def bundles(tmp_path_factory, model_factory):
    """Exported bundles by config name ("default", "single_view"): (model, dir, manifest)."""
    cache: dict[str, tuple[ScatterDet, object, dict]] = {}

    def get(name: str):
        if name not in cache:
            cfg = CONFIGS[name]
            model = model_factory(cfg)
            out = tmp_path_factory.mktemp(f"bundle_{name}")
            manifest = export_bundle(
                model, out, train_config={"steps": 0, "note": "random init"},
                data_info={"data": "synthetic"}, metrics={"map25": float("nan")},
                parity_scene=synthetic_scene(cfg, seed=5))
            cache[name] = (model, out, manifest)
        return cache[name]

    return get


@pytest.fixture(scope="session")
def configs():
    """The test configs by name (see CONFIGS)."""
    return CONFIGS


@pytest.fixture(scope="session")
def scene_factory():
    """synthetic_scene(cfg, frames=3, seed=0): synthetic frames, depth, boxes."""
    return synthetic_scene
