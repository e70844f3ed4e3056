"""Stage 3 on cached point features: the bank, its reload, and a step that trains only the
backbone and the head."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from train.config import ModelConfig, StageConfig, TrainConfig
from train.feature_bank import BankDraw, bank_step, build_bank, pick_draw
from train.model import ScatterDet

from .test_overfit import SIZE, _tiny_scene


@pytest.fixture(scope="module")
def tiny():
    return _tiny_scene()


def _cfg() -> TrainConfig:
    model = ModelConfig(image_size=SIZE, num_proposals=64, encoder_channels=(16, 24, 32, 48),
                        unet_channels=(16, 24, 32), max_points=4000, point_geometry=True,
                        canonical_yaw=True)
    return TrainConfig(keyframes=6, cache_draws=3, no_box_fraction=0.34, train_max_points=3000,
                       stages=(StageConfig("detect", 1),), model=model)


def test_bank_draws_reload_equal_and_keep_no_box_draws(tiny, tmp_path):
    torch.manual_seed(0)
    cfg = _cfg()
    model = ScatterDet(cfg.model)
    bank = build_bank(model, [tiny], cfg, tmp_path, progress=False)
    draws = bank[0]
    assert [d.boxes for d in draws] == [True, True, False]
    for d in draws:
        assert len(d.points) > 0
        assert d.features.shape == (len(d.points), cfg.model.point_channels)
        assert d.geometry is not None and d.geometry.shape == (len(d.points), 6)
    again = build_bank(ScatterDet(cfg.model), [tiny], cfg, tmp_path, progress=False)[0]
    for a, b in zip(draws, again):  # read back from disk, not recomputed by the other model
        np.testing.assert_array_equal(a.points, b.points)
        np.testing.assert_array_equal(a.features, b.features)
        np.testing.assert_array_equal(a.gt_boxes, b.gt_boxes)


def test_sharded_bank_equals_one_pass(tiny, tmp_path):
    """n processes each computing every n-th scene (scripts/build_bank.py) write the files one
    pass writes: each scene's draws come from its own seeded rng."""
    import dataclasses

    torch.manual_seed(0)
    cfg = _cfg()
    model = ScatterDet(cfg.model)
    scenes = [tiny, dataclasses.replace(tiny, scene_id="second")]
    one = build_bank(model, scenes, cfg, tmp_path / "one", progress=False)
    first = build_bank(model, scenes, cfg, tmp_path / "shards", progress=False, shard=(0, 2))
    assert len(first) == 1 and sorted(p.name for p in (tmp_path / "shards").iterdir()) == [
        f"{tiny.scene_id}.npz"]
    build_bank(model, scenes, cfg, tmp_path / "shards", progress=False, shard=(1, 2))
    both = build_bank(ScatterDet(cfg.model), scenes, cfg, tmp_path / "shards", progress=False)
    assert len(both) == 2
    for a_scene, b_scene in zip(one, both):
        for a, b in zip(a_scene, b_scene):
            np.testing.assert_array_equal(a.points, b.points)
            np.testing.assert_array_equal(a.features, b.features)


def test_bank_step_trains_only_the_backbone_and_head(tiny, tmp_path):
    torch.manual_seed(0)
    cfg = _cfg()
    model = ScatterDet(cfg.model)
    draw = build_bank(model, [tiny], cfg, tmp_path, progress=False)[0][0]
    model.train()
    loss, parts = bank_step(model, draw, cfg, np.random.default_rng(0))
    assert torch.isfinite(loss) and parts["positives"] > 0
    loss.backward()
    assert all(p.grad is None for p in model.image.parameters())
    assert all(p.grad is None for p in model.points.parameters())
    assert any(p.grad is not None and p.grad.abs().sum() > 0
               for p in model.backbone.parameters())


@pytest.mark.slow
def test_heading_learns_under_any_world_yaw(tiny, tmp_path):
    """The small overfit case of the shipped recipe: cached features, every step in a world of
    random yaw (and mirror), the 3D stages in the canonical frame. The heading classifier must
    leave chance (ln 12 = 2.48) on its own scene; before the canonical frame and the point
    geometry it stayed there under this augmentation. The curve is noisy (one scene, a new
    world every step) and its sums differ between CPUs, so the test runs 400 steps and
    compares the first 20 logged values with the last 60 (on this project's machines: 2.56
    -> about 2.1; at 200 steps one CPU type happened to sit on a bump at 2.51)."""
    torch.manual_seed(0)
    threads = torch.get_num_threads()
    torch.set_num_threads(1)  # one thread: the same sums in the same order, run after run
    cfg = _cfg()
    model = ScatterDet(cfg.model)
    draws = build_bank(model, [tiny], cfg, tmp_path, progress=False)[0]
    model.train()
    params = [*model.backbone.parameters(), *model.proposal.parameters()]
    opt = torch.optim.Adam(params, lr=2e-3)
    rng = np.random.default_rng(0)
    heading = []
    try:
        for step in range(400):
            loss, parts = bank_step(model, draws[step % 2], cfg, rng)
            opt.zero_grad()
            loss.backward()
            opt.step()
            if "heading" in parts:
                heading.append(parts["heading"])
    finally:
        torch.set_num_threads(threads)
    first, last = np.mean(heading[:20]), np.mean(heading[-60:])
    assert last < first - 0.2, (first, last)


def test_turned_samples_keep_rigid_poses_and_scatter(tiny):
    """The world augmentation of image samples turns, never mirrors: the scattering refuses a
    mirrored (improper) camera pose."""
    from runtime.glue import build_point_inputs
    from train.data import make_sample

    cfg = _cfg()
    model = ScatterDet(cfg.model)
    rng = np.random.default_rng(3)
    for _ in range(6):
        sample = make_sample(tiny, 6, rng, cfg=cfg.model, rotation=np.pi)
        np.testing.assert_allclose(np.linalg.det(sample.poses[:, :3, :3]), 1.0, atol=1e-9)
        intr, _, fboxes = model.frame_inputs(sample)
        pin = build_point_inputs(sample.depth, intr, sample.poses, fboxes, model.glue, rng)
        assert len(pin.points) > 0


def test_init_from_a_model_without_centroid_inputs_keeps_its_votes(tiny, tmp_path):
    """A model whose backbone takes centroid offsets too starts from a checkpoint without them
    (the stem's new input columns zero) and votes as it did; then those columns train."""
    import dataclasses

    from train.trainer import load_weights, save_checkpoint

    torch.manual_seed(1)
    cfg = _cfg()
    old = ScatterDet(cfg.model)
    draw = build_bank(old, [tiny], cfg, tmp_path / "bank", progress=False)[0][0]
    save_checkpoint(tmp_path / "old.safetensors", old)
    wide_cfg = dataclasses.replace(cfg, model=dataclasses.replace(cfg.model,
                                                                  centroid_radii=(0.3, 0.8)))
    wide = ScatterDet(wide_cfg.model)
    load_weights(wide, tmp_path / "old.safetensors", strict=False)
    stem = wide.backbone.unet.stem[0].weight
    assert stem.shape[1] == old.backbone.unet.stem[0].weight.shape[1] + 6
    assert torch.all(stem[:, -6:] == 0)
    old.eval()
    wide.eval()
    feats = torch.tensor(draw.features.astype(np.float32))
    with torch.no_grad():
        a = old.votes(draw.points, feats, draw.geometry)
        b = wide.votes(draw.points, feats, draw.geometry)
    assert b.frame.centroids is not None and np.abs(b.frame.centroids).max() > 0
    torch.testing.assert_close(a.vote_xyz, b.vote_xyz)
    wide.train()
    loss, _ = bank_step(wide, draw, wide_cfg, np.random.default_rng(0))
    loss.backward()
    assert stem.grad is not None and stem.grad[:, -6:].abs().sum() > 0


def test_depth_head_only_stage_leaves_the_encoder_and_its_statistics_alone(tiny, tmp_path):
    import dataclasses

    from train.trainer import _run_stage

    cfg = dataclasses.replace(_cfg(), depth_batch=4, depth_head_only=True, cache_draws=0)
    torch.manual_seed(0)
    model = ScatterDet(cfg.model)
    before = {k: v.clone() for k, v in model.state_dict().items()}
    with (tmp_path / "log.jsonl").open("a") as log:
        _run_stage(model, cfg, StageConfig("depth", 2, 1e-2), [tiny], tmp_path, {}, log, False)
    after = {k: v.clone() for k, v in model.state_dict().items()}
    changed = {k for k in before if not torch.equal(before[k], after[k])}
    assert changed and all(k.startswith("image.depth.") for k in changed), sorted(changed)[:5]
    # the next stage trains everything again (the freeze does not leak)
    full = dataclasses.replace(cfg, depth_head_only=False)
    with (tmp_path / "log.jsonl").open("a") as log:
        _run_stage(model, full, StageConfig("depth", 1, 1e-2), [tiny], tmp_path, {}, log, False)
    assert not torch.equal(after["image.encoder.stem.0.0.weight"],
                           model.state_dict()["image.encoder.stem.0.0.weight"])


def test_anchored_depth_stage_keeps_statistics_and_holds_the_features(tiny, tmp_path):
    import dataclasses
    import json

    from train.depth import feature_drift
    from train.trainer import _run_stage

    base = dataclasses.replace(_cfg(), depth_batch=4, cache_draws=0)
    images = torch.from_numpy(tiny.images[:4]).permute(0, 3, 1, 2).float() / 255.0

    def run(anchor: float, tag: str) -> float:
        torch.manual_seed(0)
        model = ScatterDet(base.model)
        before = {k: v.clone() for k, v in model.state_dict().items()}
        model.eval()
        with torch.no_grad():
            ref = model.image.encoder(images)
        cfg = dataclasses.replace(base, feature_anchor=anchor)
        folder = tmp_path / tag
        folder.mkdir()
        with (folder / "log.jsonl").open("a") as log:
            _run_stage(model, dataclasses.replace(cfg, log_every=1),
                       StageConfig("depth", 6, 3e-2), [tiny], folder, {}, log, False)
        after = model.state_dict()
        changed = {k for k in before if not torch.equal(before[k], after[k])}
        if anchor:
            # the encoder's and the depth head's weights train, no BatchNorm statistic moves,
            # nothing outside the image stage's encoder and depth head changes
            assert any(k.startswith("image.encoder.") for k in changed)
            assert any(k.startswith("image.depth.") for k in changed)
            assert all(k.startswith(("image.encoder.", "image.depth.")) for k in changed)
            assert not [k for k in changed if k.endswith(("running_mean", "running_var"))]
            rows = [json.loads(x) for x in (folder / "log.jsonl").read_text().splitlines()]
            assert rows[0]["anchor"] == pytest.approx(0.0, abs=1e-9)  # starts at its reference
            assert rows[-1]["anchor"] > 0
        model.eval()
        with torch.no_grad():
            return float(feature_drift(model.image.encoder(images), ref))

    held, free = run(1e3, "held"), run(1e-6, "free")
    assert held < 0.5 * free, (held, free)
    with pytest.raises(ValueError, match="feature_anchor"):
        cfg = dataclasses.replace(base, feature_anchor=1.0, depth_head_only=True)
        _run_stage(ScatterDet(cfg.model), cfg, StageConfig("depth", 1), [tiny], tmp_path, {},
                   None, False)


def test_pick_draw_follows_the_no_box_share():
    def draw(boxes: bool) -> BankDraw:
        return BankDraw(np.zeros((1, 3), np.float32), np.zeros((1, 2), np.float16), None,
                        np.zeros((0, 7)), np.zeros(0, np.int64), boxes)

    draws = [draw(True), draw(True), draw(True), draw(True), draw(False)]
    rng = np.random.default_rng(0)

    def share(value: float) -> float:
        return float(np.mean([not pick_draw(draws, value, rng).boxes for _ in range(4000)]))

    assert abs(share(-1.0) - 0.2) < 0.03  # uniform over the draws
    assert abs(share(0.5) - 0.5) < 0.03
    assert share(1.0) == 1.0 and share(0.0) == 0.0
    only_boxes = draws[:4]
    assert all(pick_draw(only_boxes, 1.0, rng).boxes for _ in range(20))  # falls back
    with pytest.raises(ValueError, match="bank_no_box_share"):
        pick_draw(draws, 1.5, rng)
    # a draw without a point (its boxes covered no depth) is never picked
    empty = BankDraw(np.zeros((0, 3), np.float32), np.zeros((0, 2), np.float16), None,
                     np.zeros((0, 7)), np.zeros(0, np.int64), False)
    for value in (-1.0, 0.5, 1.0):
        assert all(len(pick_draw([empty, draws[0]], value, rng).points) for _ in range(50))
        assert pick_draw([empty, empty], value, rng) is None


def test_stage_3_passes_over_a_scene_whose_draws_are_all_empty(tiny, tmp_path, monkeypatch):
    import dataclasses

    import train.feature_bank as feature_bank
    from train.trainer import _run_stage

    cfg = _cfg()
    torch.manual_seed(0)
    model = ScatterDet(cfg.model)
    draws = build_bank(model, [tiny], cfg, tmp_path / "bank", progress=False)[0]
    empty = [dataclasses.replace(d, points=d.points[:0], features=d.features[:0],
                                 geometry=None) for d in draws]
    scenes = [dataclasses.replace(tiny, scene_id="empty"), tiny]
    stage = StageConfig("detect", 4, 1e-3)
    monkeypatch.setattr(feature_bank, "build_bank", lambda *a, **k: [empty, draws])
    with (tmp_path / "log.jsonl").open("a") as log:  # the empty cloud crashed the U-Net
        _run_stage(model, cfg, stage, scenes, tmp_path / "run", {}, log, False)
    monkeypatch.setattr(feature_bank, "build_bank", lambda *a, **k: [empty, empty])
    with (tmp_path / "log.jsonl").open("a") as log, \
            pytest.raises(ValueError, match="no scene of the feature bank has a draw"):
        _run_stage(model, cfg, stage, scenes, tmp_path / "run2", {}, log, False)


def test_predicted_box_draws_scatter_inside_the_detectors_boxes(tiny, tmp_path):
    """The last bank_predicted_draws of the draws with boxes take the stored 2D detector's
    boxes as they are: one small box a frame gives far fewer points than the ground truth's;
    the flag survives the reload, and a bank laid out otherwise is recomputed."""
    import dataclasses

    from train.predicted_boxes import save_predicted, with_predicted

    w, h = SIZE
    box = np.array([[w / 2 - 4, h / 2 - 4, w / 2 + 4, h / 2 + 4]], np.float32)
    n = tiny.num_frames
    save_predicted(tmp_path / f"{tiny.scene_id}.npz", [box] * n, [np.array([3])] * n,
                   [np.array([0.9], np.float32)] * n, threshold=0.3)
    moved = with_predicted(tiny, tmp_path)
    assert all(lab.tolist() == [3] for lab in moved.labels)
    np.testing.assert_array_equal(moved.boxes[0], box)
    cfg = dataclasses.replace(_cfg(), bank_predicted_boxes=str(tmp_path),
                              bank_predicted_draws=1)
    torch.manual_seed(0)
    model = ScatterDet(cfg.model)
    draws = build_bank(model, [tiny], cfg, tmp_path / "bank", progress=False)[0]
    assert [(d.boxes, d.predicted) for d in draws] == [(True, False), (True, True),
                                                        (False, False)]
    assert 0 < len(draws[1].points) < len(draws[0].points) / 4
    again = build_bank(ScatterDet(cfg.model), [tiny], cfg, tmp_path / "bank",
                       progress=False)[0]
    assert again[1].predicted
    np.testing.assert_array_equal(again[1].points, draws[1].points)
    plain = build_bank(model, [tiny], _cfg(), tmp_path / "bank", progress=False)[0]
    assert not any(d.predicted for d in plain)
    with pytest.raises(ValueError, match="bank_predicted_boxes"):
        build_bank(model, [tiny], dataclasses.replace(cfg, bank_predicted_boxes=""),
                   tmp_path / "other", progress=False)
    with pytest.raises(ValueError, match="no predicted 2D boxes"):
        with_predicted(dataclasses.replace(tiny, scene_id="absent"), tmp_path)
