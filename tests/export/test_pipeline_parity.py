"""The onnxruntime pipeline over an exported bundle gives the detections of the same
pipeline over the eager PyTorch stages (randomly initialised model, eval mode)."""

from __future__ import annotations

import json

import numpy as np
import pytest

from export.bundle import producer_version
from export.torch_runner import TorchStageRunner, torch_pipeline
from runtime.boxes import box_iou_3d
from runtime.bundle import STAGES, create_sessions, load_bundle
from runtime.pipeline import OnnxStageRunner, Pipeline

pytestmark = pytest.mark.slow  # exports a bundle (~15 s) unless another test module did

TIMED = ("image_encoder", "build_point_inputs", "class_maps", "point_features",
         "point_geometry", "backbone_frame", "build_voxel_inputs", "overlap_wait", "backbone",
         "build_proposal_inputs", "proposal",
         "select_detections", "refine_detections", "total")  # the shipped recipe refines


def _assert_same_detections(a, b):
    da, db = a.detections, b.detections
    assert len(da.boxes) > 0
    assert len(da.boxes) == len(db.boxes)
    # proposals come in FPS order in both backends: match detections by proposal index
    assert sorted(da.proposal.tolist()) == sorted(db.proposal.tolist())
    ia, ib = np.argsort(da.proposal), np.argsort(db.proposal)
    np.testing.assert_array_equal(da.labels[ia], db.labels[ib])
    iou = box_iou_3d(da.boxes[ia], db.boxes[ib])
    assert np.diag(iou).min() >= 0.9
    np.testing.assert_allclose(da.scores[ia], db.scores[ib], atol=1e-4)


@pytest.mark.parametrize("config", ["default", "single_view"])
@pytest.mark.parametrize("oracle", [False, True], ids=["predicted_depth", "oracle_depth"])
def test_onnx_pipeline_matches_torch_pipeline(bundles, scene_factory, config, oracle):
    model, root, _ = bundles(config)
    bundle = load_bundle(root)
    onnx_pipe = Pipeline(bundle, create_sessions(bundle, threads=2))
    torch_pipe = torch_pipeline(model)
    scene = scene_factory(model.cfg, frames=4, seed=11)
    kw = dict(boxes=scene.boxes, labels=scene.labels,
              oracle_depth=scene.depth if oracle else None)
    a = onnx_pipe.run(scene.images, scene.K, scene.poses, rng=np.random.default_rng(3), **kw)
    b = torch_pipe.run(scene.images, scene.K, scene.poses, rng=np.random.default_rng(3), **kw)
    assert len(a.points) == len(b.points) > 0
    np.testing.assert_allclose(a.points, b.points, atol=1e-4)
    np.testing.assert_allclose(a.surface_score, b.surface_score, atol=1e-4)
    np.testing.assert_allclose(a.depth, b.depth, rtol=1e-4, atol=1e-4)
    _assert_same_detections(a, b)
    assert tuple(a.timings) == TIMED
    assert all(v >= 0 for v in a.timings.values())


def test_pipeline_without_boxes_scatters_whole_images(bundles, scene_factory):
    model, root, _ = bundles("default")
    bundle = load_bundle(root)
    scene = scene_factory(model.cfg, frames=3, seed=2)
    a = Pipeline(bundle, OnnxStageRunner(bundle)).run(scene.images, scene.K, scene.poses,
                                                      oracle_depth=scene.depth)
    b = Pipeline(bundle, TorchStageRunner(model)).run(scene.images, scene.K, scene.poses,
                                                      oracle_depth=scene.depth)
    assert len(a.points) == len(b.points) == model.cfg.max_points
    _assert_same_detections(a, b)


def test_pipeline_with_empty_boxes_returns_no_detections(bundles, scene_factory):
    model, root, _ = bundles("default")
    bundle = load_bundle(root)
    scene = scene_factory(model.cfg, frames=2)
    empty = [np.zeros((0, 4), np.float32)] * 2
    res = Pipeline(bundle, create_sessions(bundle)).run(scene.images, scene.K, scene.poses,
                                                        boxes=empty)
    assert len(res.points) == 0 and len(res.detections.boxes) == 0
    assert res.detections.class_probs.shape == (0, model.cfg.num_classes)
    assert res.depth.shape == (2, 12, 16)


def test_pipeline_rejects_images_of_another_size(bundles, scene_factory):
    model, root, _ = bundles("default")
    bundle = load_bundle(root)
    scene = scene_factory(model.cfg, frames=2)
    pipe = Pipeline(bundle, create_sessions(bundle))
    with pytest.raises(ValueError, match=r"images must have shape \(F, 3, 48, 64\)"):
        pipe.run(scene.images[:, :, :40], scene.K, scene.poses)
    with pytest.raises(ValueError, match="poses must have shape"):
        pipe.run(scene.images, scene.K, scene.poses[:1])


def test_bundle_manifest_records_what_the_runtime_needs(bundles):
    model, root, manifest = bundles("default")
    on_disk = json.loads((root / "manifest.json").read_text())
    assert on_disk == manifest
    cfg = model.cfg
    assert manifest["format_version"] == "scatterdet-bundle/1"
    assert manifest["producer"]["version"] == producer_version() != "unknown"
    assert {"torch", "onnx", "onnxruntime", "opset"} <= set(manifest["versions"])
    assert manifest["classes"] == list(cfg.classes)
    assert manifest["image_size"] == [64, 48]
    assert manifest["glue"]["voxel_size"] == cfg.voxel_size
    assert manifest["glue"]["max_points"] == cfg.max_points
    assert manifest["glue"]["min_spacing"] == cfg.min_spacing
    assert manifest["depth"] == {"bins": cfg.depth_bins, "min": cfg.depth_min,
                                 "max": cfg.depth_max, "discretisation": "linear"}
    assert manifest["head"]["mean_sizes"] == [list(m) for m in cfg.mean_sizes]
    assert manifest["head"]["heading_bins"] == cfg.heading_bins
    assert manifest["decode"]["nms_iou"] == cfg.nms_iou
    assert manifest["decode"]["score_threshold"] == cfg.score_threshold
    assert manifest["train_config"] == {"steps": 0, "note": "random init"}
    assert manifest["data"] == {"data": "synthetic"}
    assert manifest["metrics"] == {"map25": None}  # NaN is not JSON
    for stage in STAGES:
        s = manifest["stages"][stage]
        assert s["file"] == f"{stage}.onnx" and len(s["sha256"]) == 64
        for t in s["inputs"] + s["outputs"]:
            assert t["dtype"] in ("float32", "int64")
            assert {int(k): v for k, v in t["dynamic_axes"].items()} == {
                i: d for i, d in enumerate(t["shape"]) if isinstance(d, str)}
        assert manifest["parity"]["stages"][stage]["max_rel"] <= 1e-4
    bundle = load_bundle(root)
    assert bundle.glue == model.glue
    assert bundle.classes == cfg.classes
    assert bundle.model_name == "scatterdet" and bundle.model_version == producer_version()
    assert bundle.keyframes == 50


def test_export_bundle_parity_includes_the_scene(bundles):
    _, _, manifest = bundles("default")
    for stage in STAGES:
        cases = [c["case"] for c in manifest["parity"]["stages"][stage]["cases"]]
        assert cases == ["dummy", "dummy_resized", "scene"]
