"""export.detector2d: the 2D detector added to a bundle, held equal to PyTorch, scored on a
split, then run by the SDK on frames without 2D boxes; the loader refuses a bad section."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest
import torch

from export.detector2d import CONFIG_NAME, add_detector2d, fused_fp16
from runtime.bundle import DETECTOR2D, BundleError, load_bundle
from train.detector2d import Detector2DConfig, Detector2DHead
from train.detector2d_fit import save_fp16


def _head_file(tmp: Path, cfg: Detector2DConfig) -> Path:
    torch.manual_seed(0)
    head = Detector2DHead(cfg)
    with torch.no_grad():  # a confident head: some cells pass any threshold
        head.heat.bias.fill_(2.0)
    weights = tmp / "detector2d.safetensors"
    save_fp16(head, weights)
    (tmp / CONFIG_NAME).write_text(json.dumps(cfg.to_dict()))
    return weights


@pytest.fixture(scope="module")
def bundle_2d(tiny_bundle: Path, tiny_scene_dir: Path, tmp_path_factory) -> dict:
    tmp = tmp_path_factory.mktemp("det2d")
    base = load_bundle(tiny_bundle)
    feats = next(t for t in base.stages["image_encoder"].outputs if t.name == "features")
    cfg = Detector2DConfig(num_classes=base.num_classes, feature_channels=feats.shape[1],
                           image_size=tuple(base.glue.image_size), channels=(8, 16, 16, 16))
    data = tmp / "data"
    (data / "val").mkdir(parents=True)
    shutil.copytree(tiny_scene_dir, data / "val" / tiny_scene_dir.name)
    weights = _head_file(tmp, cfg)
    out = tmp / "bundle"
    summary = add_detector2d(tiny_bundle, weights, out=out, data=data, frames=6,
                             score_threshold=0.4, max_per_frame=3, progress=False)
    return {"summary": summary, "out": out, "data": data, "cfg": cfg}


def test_added_stage_is_verified_and_recorded(bundle_2d, tiny_bundle: Path):
    s = bundle_2d["summary"]
    assert s["parity_max_rel"] < 1e-4
    b = load_bundle(bundle_2d["out"])
    assert b.has_detector2d and not load_bundle(tiny_bundle).has_detector2d
    p = b.detector2d_params
    assert (p.score_threshold, p.max_per_frame) == (0.4, 3)
    m = b.manifest[DETECTOR2D]
    assert m["head"]["channels"] == [8, 16, 16, 16]
    assert {c["case"] for c in b.manifest["parity"][DETECTOR2D]} == {"dummy", "dummy_resized",
                                                                     "scene"}
    assert m["val_ap"]["frames"] == 6
    assert b.manifest["metrics"][DETECTOR2D]["evaluation"]["images_only"] is True
    # the other stages are the base bundle's files, unchanged
    for stage in ("image_encoder", "backbone"):
        assert b.stages[stage].sha256 == load_bundle(tiny_bundle).stages[stage].sha256


def test_sdk_runs_the_bundle_detector_on_frames_without_boxes(bundle_2d, tiny_scene_dir):
    from sdk import Detector, load_scene
    from sdk.evaluate import without_boxes2d

    det = Detector(bundle_2d["out"])
    assert det.detector2d_source == "bundle"
    scene = load_scene(tiny_scene_dir)
    res = det.detect(without_boxes2d(scene), score_threshold=0.0)
    assert res.box_source == "bundle" and "detector2d" in res.timings
    assert res.boxes2d is not None and len(res.boxes2d) == len(res.keyframes)
    n = [len(b or ()) for b in res.boxes2d]
    assert max(n) >= 1 and max(n) <= 3  # the confident head finds boxes, at most max_per_frame
    w, h = scene.frames[0].image_size
    for boxes in res.boxes2d:
        for b in boxes or ():
            x0, y0, x1, y1 = b.bbox
            assert 0 <= x0 < x1 <= w and 0 <= y0 < y1 <= h and b.score >= 0.4
    assert res.to_dict()["box_source"] == "bundle"
    # given boxes win; no detector or use_2d_boxes=False: whole images
    assert det.detect(scene).box_source == "given"
    assert det.detect(without_boxes2d(scene), use_2d_boxes=False).box_source == "none"
    plain = Detector(bundle_2d["out"], detector2d=None)
    assert plain.detect(without_boxes2d(scene)).box_source == "none"


def test_loader_refuses_a_bundle_without_its_decoding_section(bundle_2d, tmp_path: Path):
    bad = tmp_path / "bad"
    shutil.copytree(bundle_2d["out"], bad)
    manifest = json.loads((bad / "manifest.json").read_text())
    manifest[DETECTOR2D]["score_threshold"] = 1.5
    (bad / "manifest.json").write_text(json.dumps(manifest))
    with pytest.raises(BundleError, match="detector2d.score_threshold"):
        load_bundle(bad)
    del manifest[DETECTOR2D]
    (bad / "manifest.json").write_text(json.dumps(manifest))
    with pytest.raises(BundleError, match="'detector2d' object"):
        load_bundle(bad)


def test_head_that_does_not_fit_the_bundle_is_refused(bundle_2d, tiny_bundle, tmp_path: Path):
    cfg = bundle_2d["cfg"]
    wrong = Detector2DConfig(**{**cfg.to_dict(), "image_size": (160, 120)})
    weights = _head_file(tmp_path, wrong)
    with pytest.raises(ValueError, match="image size"):
        add_detector2d(tiny_bundle, weights, out=tmp_path / "x", data=bundle_2d["data"],
                       frames=6, progress=False)
    assert not (tmp_path / "x").exists()


def test_decoded_boxes_match_between_onnx_and_torch(bundle_2d, tiny_scene_dir):
    from runtime.boxes2d import decode_boxes2d
    from sdk import Detector
    from train.detector2d_fit import load_head

    det = Detector(bundle_2d["out"])
    net = det.prepare(tiny_scene_dir, max_frames=6)
    enc = det.pipeline.encode([net.images])
    onnx_boxes, _ = det.pipeline.detect_boxes2d(net.images, enc, score_threshold=0.1)
    head = fused_fp16(load_head(Path(bundle_2d["out"]).parent / "detector2d.safetensors",
                                bundle_2d["cfg"]))
    with torch.no_grad():
        heat, cells = head(torch.from_numpy(net.images),
                           torch.from_numpy(enc.outputs["features"]))
    ref = decode_boxes2d(heat.numpy(), cells.numpy(), 0.1, 3,
                         image_size=bundle_2d["cfg"].image_size)
    for a, b in zip(onnx_boxes, ref):
        np.testing.assert_array_equal(a.labels, b.labels)
        np.testing.assert_allclose(a.boxes, b.boxes, atol=1e-3)


def test_predicted_boxes_of_a_split_are_the_bundles_own(bundle_2d, tmp_path: Path):
    """train.predicted_boxes stores, per cached frame, what the bundle's detector finds at its
    own threshold, and reads them back in place of a scene's 2D boxes."""
    from runtime.preprocess import images_to_tensor
    from sdk import Detector
    from train.config import ModelConfig
    from train.data import build_cache, load_split
    from train.predicted_boxes import main, with_predicted

    out = tmp_path / "pred"
    main([str(bundle_2d["out"]), "--data", str(bundle_2d["data"]), "--split", "val",
          "--out", str(out), "--workers", "1"])
    size = tuple(load_bundle(bundle_2d["out"]).glue.image_size)
    cache = build_cache(bundle_2d["data"], "val", ModelConfig(image_size=size))
    scene = load_split(cache)[0]
    moved = with_predicted(scene, out)
    det = Detector(bundle_2d["out"])
    images = images_to_tensor(scene.images)
    found, _ = det.pipeline.detect_boxes2d(images, det.pipeline.encode([images]))
    assert len(moved.boxes) == scene.num_frames == len(found)
    assert sum(len(b) for b in moved.boxes) > 0  # the confident head finds boxes
    for fb, b, lab in zip(found, moved.boxes, moved.labels):
        np.testing.assert_allclose(b, fb.boxes, atol=1e-4)
        np.testing.assert_array_equal(lab, fb.labels)
    with np.load(out / f"{scene.scene_id}.npz") as z:
        assert float(z["threshold"]) == pytest.approx(0.4)
