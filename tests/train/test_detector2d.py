"""train.detector2d: TTFNet targets, the head's outputs, and a small overfit case that the
runtime's decoding reads back."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import torch

from runtime.boxes2d import decode_boxes2d
from train.detector2d import (
    Detector2DConfig,
    Detector2DHead,
    cell_boxes,
    detector2d_loss,
    make_targets,
    stack_targets,
)

CFG = Detector2DConfig(num_classes=3, feature_channels=8, image_size=(64, 48),
                       channels=(8, 16, 16, 16))


def test_targets_peak_on_the_centre_cell_and_regress_the_box():
    boxes = np.array([[8, 4, 40, 36], [44, 20, 60, 44]], np.float32)
    t = make_targets(boxes, np.array([1, 2]), CFG)
    assert t.heat.shape == (3, 12, 16) and t.num_objects == 2
    # box 0's centre (24, 20) lies in cell (v=5, u=6); box 1's (52, 32) in (8, 13)
    assert t.heat[1, 5, 6] == pytest.approx(1.0) and t.heat[2, 8, 13] == pytest.approx(1.0)
    assert t.heat[0].max() == 0.0 and t.heat[1].max() == pytest.approx(1.0)
    np.testing.assert_allclose(t.boxes[:, 5, 6], boxes[0])
    np.testing.assert_allclose(t.boxes[:, 8, 13], boxes[1])
    assert t.weight[5, 6] == pytest.approx(1.0)
    assert t.weight[0, 0] == 0.0  # outside every box
    assert (t.weight > 0).sum() > 4  # cells around the centre regress the box too


def test_targets_skip_tiny_boxes_and_give_overlaps_to_the_smaller():
    big = [0, 0, 64, 48]
    small = [20, 16, 36, 32]
    t = make_targets(np.array([big, small, [5, 5, 6, 30]], np.float32), np.array([0, 1, 2]), CFG)
    assert t.num_objects == 2 and t.heat[2].max() == 0.0
    np.testing.assert_allclose(t.boxes[:, 6, 7], small)  # the small box's centre cell


def test_cell_boxes_decode_distances_around_cell_centres():
    log_ltrb = torch.log(torch.full((1, 4, 2, 3), 2.0))
    b = cell_boxes(log_ltrb, 4)
    # cell (v=1, u=2): centre (10, 6); 2 cells = 8 px to every side
    np.testing.assert_allclose(b[0, :, 1, 2].numpy(), [2, -2, 18, 14])


def test_head_overfits_one_frame_and_decodes_its_boxes():
    torch.manual_seed(0)
    head = Detector2DHead(CFG)
    rng = np.random.default_rng(0)
    images = torch.from_numpy(rng.uniform(0, 1, (2, 3, 48, 64)).astype(np.float32))
    feats = torch.from_numpy(rng.normal(0, 1, (2, 8, 12, 16)).astype(np.float32))
    boxes = [np.array([[8, 4, 40, 36]], np.float32), np.array([[30, 10, 62, 46]], np.float32)]
    labels = [np.array([1]), np.array([0])]
    t = stack_targets([make_targets(b, lab, CFG) for b, lab in zip(boxes, labels)])
    args = [torch.from_numpy(t[k]) for k in ("heat", "boxes", "weight", "num_objects")]
    opt = torch.optim.Adam(head.parameters(), 5e-3)
    first = None
    for _ in range(150):
        loss, _ = detector2d_loss(head, images, feats, *args)
        first = float(loss.detach()) if first is None else first
        opt.zero_grad()
        loss.backward()
        opt.step()
    assert float(loss) < 0.2 * first
    head.eval()
    with torch.no_grad():
        heat, cells = head(images, feats)
    found = decode_boxes2d(heat.numpy(), cells.numpy(), 0.3, 4, image_size=CFG.image_size)
    for fb, b, lab in zip(found, boxes, labels):
        assert len(fb) >= 1 and fb.labels[0] == lab[0]
        np.testing.assert_allclose(fb.boxes[0], b[0], atol=4.0)  # within a cell


def test_config_round_trips_through_a_dict():
    assert Detector2DConfig.from_dict(CFG.to_dict()) == CFG
    assert CFG.feature_size == (16, 12)


def test_fit_trains_on_every_frame_of_the_dataset_and_the_extra_ones(tmp_path):
    from synth.generate import generate_dataset
    from train.detector2d_fit import FitConfig, fit

    kw = dict(frames=2, size=(160, 120), progress=False, workers=1)
    generate_dataset(tmp_path / "a", scenes=3, seed=1, val_fraction=0.34, **kw)
    generate_dataset(tmp_path / "b", scenes=2, seed=2, val_fraction=0.0, style="broad", **kw)
    cfg = FitConfig(data=str(tmp_path / "a"), out=str(tmp_path / "run"), steps=2, batch=4,
                    eval_every=1, threads=1, extra_data=(str(tmp_path / "b"),))
    metrics = fit(cfg, progress=False)
    # 2 + 2 train scenes of 2 frames, each frame and its mirrored copy; the 1 val scene as is
    assert (metrics["train_frames"], metrics["val_frames"]) == (16, 2)
    assert (tmp_path / "run" / "detector2d.safetensors").is_file()
    with pytest.raises(ValueError, match=r"no train scenes to add \(--extra-data\)"):
        (tmp_path / "c" / "train").mkdir(parents=True)
        fit(dataclasses.replace(cfg, extra_data=(str(tmp_path / "c"),)), progress=False)
