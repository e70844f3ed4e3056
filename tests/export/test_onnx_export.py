"""Each stage exports to ONNX, passes the checker, keeps its named dynamic axes and is
reproduced by onnxruntime within relative error 1e-4 of PyTorch at several input sizes, for
the default config and the paper's ablations."""

from __future__ import annotations

import warnings
from dataclasses import replace

import numpy as np
import onnx
import onnxruntime as ort
import pytest
import torch

from export import onnx_export
from export.onnx_export import (
    PARITY_RTOL,
    ParityError,
    export_stage,
    ort_session,
    relative_error,
    run_torch,
    stage_spec,
)
from export.wrappers import WRAPPERS, PointFeaturesExport, make_wrapper
from runtime.bundle import STAGES, load_bundle

pytestmark = pytest.mark.slow  # the session's bundle exports take ~15 s per config


def _graph_shape(value):
    return tuple(d.dim_param if d.HasField("dim_param") else d.dim_value
                 for d in value.type.tensor_type.shape.dim)


def _ort_vs_torch(model, stage, path, arrays):
    spec = stage_spec(model.cfg, stage)
    feed = {t.name: arrays[t.name] for t in spec.inputs}
    got = dict(zip(spec.output_names, ort_session(path).run(list(spec.output_names), feed)))
    ref = run_torch(make_wrapper(model, stage), spec, feed)
    return got, ref


@pytest.mark.parametrize("config", ["default", "single_view"])
@pytest.mark.parametrize("stage", STAGES)
def test_stage_exports_checks_and_matches_torch_at_two_sizes(bundles, config, stage):
    model, root, manifest = bundles(config)
    path = root / f"{stage}.onnx"
    onnx.checker.check_model(str(path), full_check=True)
    graph = onnx.load(str(path))
    spec = stage_spec(model.cfg, stage)
    assert [i.name for i in graph.graph.input] == list(spec.input_names)
    assert [o.name for o in graph.graph.output] == list(spec.output_names)
    for value, t in zip(graph.graph.input, spec.inputs):
        assert _graph_shape(value) == t.shape, t.name
    assert graph.opset_import[0].version >= 17
    assert manifest["stages"][stage]["exporter"] == "dynamo"

    # the export's own parity report: both example sizes, distinct sizes on every dynamic axis
    cases = {c["case"]: c for c in manifest["parity"]["stages"][stage]["cases"]}
    assert {"dummy", "dummy_resized", "scene"} <= set(cases)
    small, large = cases["dummy"]["sizes"], cases["dummy_resized"]["sizes"]
    assert small.keys() == large.keys() and all(small[k] != large[k] for k in small)
    assert max(c["max_rel"] for c in cases.values()) <= PARITY_RTOL

    # and independently here, at a third size
    cls = WRAPPERS[stage]
    for scale, seed in ((1, 0), (3, 7)):
        got, ref = _ort_vs_torch(model, stage, path, cls.dummy_inputs(model.cfg, scale=scale,
                                                                      seed=seed))
        for name in spec.output_names:
            assert got[name].shape == ref[name].shape
            assert relative_error(got[name], ref[name]) <= PARITY_RTOL, (stage, name, scale)


@pytest.mark.parametrize("config", ["single_view", "default"])
def test_point_stage_takes_a_view_mask(bundles, config):
    """The no-multi-view ablation's one-view mask, and the occlusion test's (the default,
    as shipped): an input of the graph, (points, frames)."""
    _, root, manifest = bundles(config)
    names = [i["name"] for i in manifest["stages"]["point_features"]["inputs"]]
    assert names[-1] == "view_mask"
    graph = onnx.load(str(root / "point_features.onnx"))
    assert _graph_shape(graph.graph.input[-1]) == ("points", "frames")


def test_every_view_needs_no_mask(configs):
    names = [s.name for s in PointFeaturesExport.input_specs(replace(configs["default"],
                                                                     visibility=0.0))]
    assert "view_mask" not in names


def test_grid_points_stage_matches_torch(tmp_path, configs, model_factory):
    """The dense-grid baseline changes only the glue: its point stage, fed grid points,
    exports and matches like the default's."""
    model = model_factory(configs["grid"])
    out = export_stage(model, "point_features", tmp_path / "pf.onnx")
    assert out.exporter == "dynamo"
    assert out.max_rel <= PARITY_RTOL
    sizes = [p.sizes["points"] for p in out.parity]
    assert len(set(sizes)) == len(sizes)


def test_no_stage_sums_with_scatter_nd(bundles):
    """onnxruntime's CPU ScatterND(add) races on repeated indices with more than one thread
    (train/rows.py), so no graph may use it; the backbone's voxel means are ScatterElements."""
    _, root, _ = bundles("default")
    for stage in STAGES:
        graph = onnx.load(str(root / f"{stage}.onnx"))
        assert "ScatterND" not in [n.op_type for n in graph.graph.node], stage
        assert {n.domain for n in graph.graph.node} <= {"", "ai.onnx"}
    backbone = onnx.load(str(root / "backbone.onnx"))
    assert "ScatterElements" in [n.op_type for n in backbone.graph.node]


def test_point_stage_samples_the_pairs_in_view(bundles):
    """The point stage lists the (frame, point) pairs in view (NonZero), gathers their taps and
    sums them per point as differences of running sums (CumSum): no GridSample over every
    frame x point, no scatter."""
    _, root, _ = bundles("default")
    graph = onnx.load(str(root / "point_features.onnx"))
    ops = [n.op_type for n in graph.graph.node]
    assert "GridSample" not in ops
    assert ops.count("NonZero") == 1
    assert ops.count("CumSum") >= 2  # the mean, then the variance


@pytest.mark.parametrize("stage", ["point_features", "backbone"])
def test_stage_is_deterministic_with_two_threads(bundles, stage):
    """The same inputs, eight runs with two intra-op threads on one session: the same outputs
    every time, and the eager module's within the parity tolerance. Points share views and
    voxels here, so a scatter with repeated indices would race (one did: up to 0.15 apart)."""
    model, root, _ = bundles("default")
    spec = stage_spec(model.cfg, stage)
    inputs = WRAPPERS[stage].dummy_inputs(model.cfg, scale=20, seed=5)
    so = ort.SessionOptions()
    so.intra_op_num_threads = 2
    sess = ort.InferenceSession(str(root / f"{stage}.onnx"), so,
                                providers=["CPUExecutionProvider"])
    feed = {t.name: inputs[t.name] for t in spec.inputs}
    runs = [sess.run(list(spec.output_names), feed) for _ in range(8)]
    ref = run_torch(make_wrapper(model, stage), spec, feed)
    for out in runs:
        for name, got, first in zip(spec.output_names, out, runs[0]):
            np.testing.assert_array_equal(got, first, err_msg=name)
            assert relative_error(got, ref[name]) <= PARITY_RTOL, name


def test_onnx_files_mirror_the_manifest_key_fields(bundles):
    _, root, manifest = bundles("default")
    bundle = load_bundle(root)
    for stage in STAGES:
        props = {p.key: p.value for p in onnx.load(str(root / f"{stage}.onnx")).metadata_props}
        assert props["format_version"] == manifest["format_version"] == "scatterdet-bundle/1"
        assert props["config_sha256"] == manifest["config_sha256"] == bundle.config_sha256
        assert props["model_name"] == manifest["model"]["name"]
        assert props["model_version"] == manifest["model"]["version"]
        assert props["classes"] == '["' + '", "'.join(manifest["classes"]) + '"]'
        assert props["image_size"] == "[64, 48]"
        assert props["stage"] == stage


def test_torchscript_exporter_gives_equal_graphs(tmp_path, configs, model_factory):
    model = model_factory(configs["default"])
    for stage in STAGES:
        out = export_stage(model, stage, tmp_path / f"{stage}.onnx", exporters=["torchscript"])
        assert out.exporter == "torchscript"
        assert out.max_rel <= PARITY_RTOL, stage


def test_falls_back_to_torchscript_when_dynamo_fails(tmp_path, monkeypatch, configs, model_factory):
    def broken(*args, **kwargs):
        raise RuntimeError("dynamo cannot trace this")

    monkeypatch.setitem(onnx_export._EXPORT_FNS, "dynamo", broken)
    model = model_factory(configs["default"])
    with pytest.warns(RuntimeWarning, match="dynamo cannot trace this"):
        out = export_stage(model, "proposal", tmp_path / "proposal.onnx")
    assert out.exporter == "torchscript"
    props = {p.key: p.value for p in onnx.load(str(out.path)).metadata_props}
    assert props["exporter"] == "torchscript"


def test_parity_over_tolerance_raises(tmp_path, configs, model_factory):
    model = model_factory(configs["default"])
    with pytest.raises(ParityError, match=r"(?s)stage .image_encoder.*rtol=0"):
        export_stage(model, "image_encoder", tmp_path / "ie.onnx", rtol=0.0,
                     exporters=["torchscript"])


def test_parity_catches_a_graph_that_differs_from_the_model(tmp_path, configs, model_factory):
    """A case whose PyTorch reference is computed by a changed model must fail loudly."""
    model = model_factory(configs["default"])
    out = export_stage(model, "proposal", tmp_path / "p.onnx", exporters=["torchscript"])
    with torch.no_grad():
        model.proposal.out.bias.add_(0.5)
    arrays = WRAPPERS["proposal"].dummy_inputs(model.cfg)
    got, ref = _ort_vs_torch(model, "proposal", out.path, arrays)
    assert max(relative_error(got[k], ref[k]) for k in ref) > 1e-2


def test_export_restores_training_flags(tmp_path, configs, model_factory):
    model = model_factory(configs["default"]).train()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        export_stage(model, "proposal", tmp_path / "p.onnx", exporters=["torchscript"])
    assert all(m.training for m in model.modules())


def test_relative_error_is_scaled_by_the_reference_magnitude():
    ref = np.array([0.0, 10.0, -20.0], dtype=np.float32)
    got = ref + np.array([1e-3, 0.0, 0.0], dtype=np.float32)
    assert relative_error(got, ref) == pytest.approx(1e-3 / 20.0, rel=1e-3)
    assert relative_error(np.zeros(3), np.zeros(3)) == 0.0
    assert relative_error(np.zeros(0), np.zeros(0)) == 0.0


def test_depth_flips_by_whole_bins_are_counted_not_failed():
    from export.onnx_export import FLIP_FRACTION, ParityError, compare_outputs

    ref = np.full((1, 40, 50), 2.0, dtype=np.float32)
    got = ref.copy()
    got[0, 0, 0] += 0.121  # one pixel moved one bin (7.75 m / 64 bins)
    got[0, 1, 1] += 1e-6
    parity = compare_outputs("image_encoder", "x", {}, {"depth": got}, {"depth": ref},
                             {"depth": 7.75 / 64})
    (out,) = parity.outputs
    assert out.flips == 1
    assert out.max_abs < 1e-5
    too_many = ref.copy()
    too_many[0, :3] += 0.121  # 150 of 2000 pixels
    assert 150 > FLIP_FRACTION * ref.size
    with pytest.raises(ParityError, match="a whole step apart"):
        compare_outputs("image_encoder", "x", {}, {"depth": too_many}, {"depth": ref},
                        {"depth": 7.75 / 64})


def test_dummy_point_inputs_keep_their_cap_when_whole_images_have_a_budget(configs):
    import dataclasses

    cfg = configs["default"]
    for scale in (1, 2):
        cap = min(cfg.max_points, 150 * scale + 7)
        budgeted = dataclasses.replace(cfg, no_box_max_points=cfg.max_points)
        got = WRAPPERS["point_features"].dummy_inputs(budgeted, scale=scale, seed=3)["points"]
        plain = WRAPPERS["point_features"].dummy_inputs(cfg, scale=scale, seed=3)["points"]
        assert len(got) == len(plain) == cap
