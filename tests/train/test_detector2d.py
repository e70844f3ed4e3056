"""train.detector2d: TTFNet targets, the head's outputs, and a small overfit case that the
runtime's decoding reads back."""

from __future__ import annotations

import dataclasses
import json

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
    (tmp_path / "c" / "train").mkdir(parents=True)
    with pytest.raises(ValueError, match=r"no train scenes \(--extra-data\)"):
        fit(dataclasses.replace(cfg, extra_data=(str(tmp_path / "c"),)), progress=False)
    with pytest.raises(ValueError, match=r"no train scenes \(--probe\)"):
        fit(dataclasses.replace(cfg, probe=(str(tmp_path / "c"),)), progress=False)


def test_fit_thins_frames_starts_from_a_head_and_scores_the_probe(tmp_path):
    from safetensors.torch import load_file

    from synth.generate import generate_dataset
    from train.detector2d_fit import FitConfig, fit, spaced_frames

    assert spaced_frames(50, 25).tolist() == list(range(0, 50, 2))
    assert spaced_frames(5, 0).tolist() == spaced_frames(5, 9).tolist() == [0, 1, 2, 3, 4]
    assert spaced_frames(5, 3).tolist() == [0, 1, 3]
    kw = dict(size=(160, 120), progress=False, workers=1)
    generate_dataset(tmp_path / "a", scenes=3, seed=1, val_fraction=0.34, frames=3, **kw)
    generate_dataset(tmp_path / "p", scenes=1, seed=2, val_fraction=0.0, style="broad",
                     frames=2, **kw)
    cfg = FitConfig(data=str(tmp_path / "a"), out=str(tmp_path / "r1"), steps=1, batch=4,
                    eval_every=1, threads=1, train_frames_per_scene=2,
                    probe=(str(tmp_path / "p"),))
    first = fit(cfg, progress=False)
    # 2 train scenes, 2 of their 3 frames, each twice; the probe is scored, not trained on
    assert first["train_frames"] == 8
    assert set(first["probe"]) == {str(tmp_path / "p")}
    assert 0.0 <= first["probe"][str(tmp_path / "p")]["mAP@0.5"] <= 1.0
    log = [json.loads(line) for line in (tmp_path / "r1" / "log.jsonl").read_text().splitlines()]
    assert "probe_mAP@0.5" in log[-1]
    w1 = tmp_path / "r1" / "detector2d.safetensors"
    # a learning rate of 0: the run from --init keeps the first head's learned weights (only
    # the batch-norm statistics move)
    fit(dataclasses.replace(cfg, out=str(tmp_path / "r2"), init=str(w1), lr=0.0), progress=False)
    a, b = load_file(str(w1)), load_file(str(tmp_path / "r2" / "detector2d.safetensors"))
    learned = [k for k in a if k.endswith(("weight", "bias"))]
    assert learned and all(torch.equal(a[k], b[k]) for k in learned)
    fresh = fit(dataclasses.replace(cfg, out=str(tmp_path / "r3"), lr=0.0), progress=False)
    c = load_file(str(tmp_path / "r3" / "detector2d.safetensors"))
    assert fresh["train_frames"] == 8 and not all(torch.equal(a[k], c[k]) for k in learned)
