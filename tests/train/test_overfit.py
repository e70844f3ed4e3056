"""Every loss of the three stages decreases when the model overfits one tiny scene."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from runtime.preprocess import resize_depth, resize_image, scale_boxes
from runtime.scene import scale_intrinsics
from synth.generate import generate_scene
from train.config import ModelConfig
from train.data import CachedScene, make_sample
from train.model import ScatterDet

SIZE = (96, 72)


def _tiny_scene() -> CachedScene:
    g = generate_scene(seed=3, frames=8, size=(192, 144), scene_points=20000)
    images, depth, poses, boxes, labels = [], [], [], [], []
    for f in g.frames:
        images.append(resize_image(f.image, SIZE))
        depth.append(resize_depth(f.depth, (SIZE[0] // 4, SIZE[1] // 4)))
        poses.append(f.pose)
        b = f.boxes2d or ()
        boxes.append(scale_boxes(np.array([x.bbox for x in b]).reshape(-1, 4), 0.5, 0.5))
        labels.append(np.array([x.class_id for x in b], dtype=np.int64))
    gt_boxes = g.boxes
    return CachedScene(scene_id="tiny", images=np.stack(images), depth=np.stack(depth),
                       K=scale_intrinsics(g.frames[0].K, 0.5, 0.5), poses=np.stack(poses),
                       boxes=tuple(boxes), labels=tuple(labels), gt_boxes=gt_boxes,
                       gt_labels=np.array([a.class_id for a in g.annotations]),
                       surface=g.scene_points)


@pytest.fixture(scope="module")
def tiny() -> CachedScene:
    return _tiny_scene()


def _fit(model: ScatterDet, sample, stage: str, steps: int) -> tuple[dict, dict]:
    """Train on one sample; the mean of each loss over the first and the last 5 steps."""
    opt = torch.optim.Adam(model.parameters(), lr=2e-3)
    history = []
    for _ in range(steps):
        out = model.forward_sample(sample, stage, np.random.default_rng(0), oracle_depth=True)
        opt.zero_grad()
        out.loss.backward()
        opt.step()
        history.append(out.parts)

    def mean(rows: list[dict]) -> dict:
        keys = set().union(*rows)
        return {k: float(np.mean([r[k] for r in rows if k in r])) for k in keys}

    return mean(history[:5]), mean(history[-5:])


@pytest.mark.slow
def test_every_loss_decreases_on_a_tiny_overfit_case(tiny):
    torch.manual_seed(0)
    cfg = ModelConfig(image_size=SIZE, num_proposals=256, encoder_channels=(16, 24, 32, 48),
                      unet_channels=(16, 24, 32), max_points=4000)
    model = ScatterDet(cfg)
    sample = make_sample(tiny, 8, np.random.default_rng(0), cfg=cfg, rotation=0.0)
    first, last = _fit(model, sample, "depth", 30)
    for key in ("ordinal", "depth_l1"):
        assert last[key] < first[key], (key, first[key], last[key])
    first, last = _fit(model, sample, "surface", 30)
    assert last["surface"] < first["surface"]
    first, last = _fit(model, sample, "detect", 50)
    assert first["positives"] > 0
    for key in ("vote", "objectness", "center", "heading", "size", "sem"):
        assert last[key] < first[key], (key, first[key], last[key])
