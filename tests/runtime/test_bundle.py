"""Loading and verifying a bundle, building its sessions and checking stage inputs.

The bundle here is hand-made (``bundle_dir``: tiny onnx graphs from onnx.helper, no torch, in
tests/runtime/conftest.py), so these tests exercise runtime/bundle.py alone; tests/export
covers real exported bundles."""

from __future__ import annotations

import dataclasses
import json
import shutil

import numpy as np
import pytest

from runtime.bundle import (
    FORMAT_VERSION,
    NO_BOX_STAGES,
    PREDICTED_BOX_STAGES,
    STAGES,
    BundleError,
    SessionSettings,
    config_sha256,
    create_sessions,
    file_sha256,
    load_bundle,
    resolve_providers,
    run_stage,
    stage_run_options,
)
from runtime.pipeline import OnnxStageRunner


def _edit_manifest(root, fn):
    path = root / "manifest.json"
    m = json.loads(path.read_text())
    fn(m)
    path.write_text(json.dumps(m))


def test_load_bundle_reads_a_valid_bundle(bundle_dir):
    b = load_bundle(bundle_dir)
    assert b.root == bundle_dir
    assert b.format_version == FORMAT_VERSION
    assert tuple(b.stages) == STAGES
    assert b.glue.image_size == (64, 48) and b.glue.unet_levels == 4
    assert b.classes[0] == "chair" and b.num_classes == 9
    spec = b.stages["backbone"]
    assert spec.input_names == ("x", "idx") and spec.inputs[0].shape == ("points", 3)
    assert spec.inputs[0].dynamic_axes == {0: "points"}
    assert load_bundle(bundle_dir / "manifest.json").root == bundle_dir


def test_load_bundle_refuses_a_wrong_checksum(bundle_dir):
    with open(bundle_dir / "backbone.onnx", "ab") as f:
        f.write(b"\0")
    with pytest.raises(BundleError, match=r"stage 'backbone': checksum mismatch for "
                                          r"'backbone.onnx'"):
        load_bundle(bundle_dir)


def test_load_bundle_refuses_an_unknown_format_version(bundle_dir):
    _edit_manifest(bundle_dir, lambda m: m.update(format_version="scatterdet-bundle/99"))
    with pytest.raises(BundleError,
                       match=r"unknown bundle format version 'scatterdet-bundle/99'"):
        load_bundle(bundle_dir)


def test_load_bundle_refuses_a_manifest_without_a_stage(bundle_dir):
    _edit_manifest(bundle_dir, lambda m: m["stages"].pop("proposal"))
    with pytest.raises(BundleError, match=r"misses stage\(s\) \['proposal'\]"):
        load_bundle(bundle_dir)


def test_load_bundle_refuses_a_missing_stage_file(bundle_dir):
    (bundle_dir / "point_features.onnx").unlink()
    with pytest.raises(BundleError, match=r"stage 'point_features': file "
                                          r"'point_features.onnx' is missing"):
        load_bundle(bundle_dir)


def test_load_bundle_refuses_a_missing_or_broken_manifest(bundle_dir, tmp_path_factory):
    empty = tmp_path_factory.mktemp("empty")
    with pytest.raises(BundleError, match="has no manifest.json"):
        load_bundle(empty)
    with pytest.raises(BundleError, match="does not exist"):
        load_bundle(empty / "nope")
    (bundle_dir / "manifest.json").write_text("{not json")
    with pytest.raises(BundleError, match="not valid JSON"):
        load_bundle(bundle_dir)
    (bundle_dir / "manifest.json").write_text("[1, 2]")
    with pytest.raises(BundleError, match="must be a JSON object"):
        load_bundle(bundle_dir)


def test_load_bundle_refuses_an_edited_model_config(bundle_dir):
    _edit_manifest(bundle_dir, lambda m: m["model_config"].update(voxel_size=0.5))
    with pytest.raises(BundleError, match="'config_sha256' does not match"):
        load_bundle(bundle_dir)


def test_load_bundle_refuses_a_glue_section_that_disagrees(bundle_dir):
    _edit_manifest(bundle_dir, lambda m: m["glue"].update(nms_iou=0.9))
    with pytest.raises(BundleError, match="glue parameter 'nms_iou' is 0.9 in 'glue'"):
        load_bundle(bundle_dir)


def test_load_bundle_refuses_a_bad_tensor_spec(bundle_dir):
    def bad(m):
        m["stages"]["backbone"]["inputs"][1]["dtype"] = "int32"

    _edit_manifest(bundle_dir, bad)
    with pytest.raises(BundleError, match=r"stage 'backbone' input: 'idx' has dtype 'int32'"):
        load_bundle(bundle_dir)


def test_create_sessions_builds_one_cpu_session_per_stage(bundle_dir):
    b = load_bundle(bundle_dir)
    sessions = create_sessions(b, threads=1)
    assert tuple(sessions) == STAGES
    for s in sessions.values():
        assert s.get_providers() == ["CPUExecutionProvider"]
    out = run_stage(sessions["proposal"], b.stages["proposal"],
                    x=np.ones((5, 3), np.float32), idx=np.arange(5, dtype=np.int64))
    np.testing.assert_allclose(out["y"], 3.0 + np.arange(5), rtol=0, atol=0)


def test_create_sessions_refuses_a_graph_of_another_config(bundle_dir, tiny_graph, tmp_path):
    tiny_graph(tmp_path / "other.onnx", "0" * 64)
    shutil.copy(tmp_path / "other.onnx", bundle_dir / "backbone.onnx")
    _edit_manifest(bundle_dir, lambda m: m["stages"]["backbone"].update(
        sha256=file_sha256(bundle_dir / "backbone.onnx")))
    with pytest.raises(BundleError, match="stage 'backbone': 'backbone.onnx' was exported "
                                          "with config '0000"):
        create_sessions(load_bundle(bundle_dir))


def test_session_settings_come_from_the_manifest_with_defaults(bundle_dir):
    assert load_bundle(bundle_dir).session_settings == SessionSettings()
    _edit_manifest(bundle_dir, lambda m: m.update(inference={
        "session": {"mem_pattern": False, "arena_shrinkage": True}}))
    b = load_bundle(bundle_dir)
    assert b.session_settings == SessionSettings(cpu_mem_arena=True, mem_pattern=False,
                                                 arena_shrinkage=True)
    assert not create_sessions(b)["backbone"].get_session_options().enable_mem_pattern
    sessions = create_sessions(b, threads=1)
    assert stage_run_options(sessions["backbone"], b.session_settings) is not None
    runner = OnnxStageRunner(b, sessions)  # the shrinkage option reaches every run
    out = runner.backbone(x=np.ones((4, 3), np.float32), idx=np.zeros(4, np.int64))
    np.testing.assert_allclose(out["y"], 3.0, rtol=0, atol=0)
    plain = SessionSettings(arena_shrinkage=False)  # a caller's settings beat the manifest's
    assert OnnxStageRunner(b, sessions, settings=plain).run_options["backbone"] is None
    built = OnnxStageRunner(b, threads=1, settings=SessionSettings(mem_pattern=False))
    assert built.run_options["backbone"] is None
    assert not built.sessions["backbone"].get_session_options().enable_mem_pattern
    no_arena = create_sessions(b, threads=1, cpu_mem_arena=False)
    assert not no_arena["backbone"].get_session_options().enable_cpu_mem_arena
    assert stage_run_options(no_arena["backbone"], b.session_settings) is None


@pytest.mark.parametrize(("session", "message"), [
    ({"cpu_mem_arena": "no"}, "must be true or false"),
    ({"arena_size": 4}, "unknown session setting"),
    ([True], "must be an object"),
])
def test_bundle_with_bad_session_settings_is_refused(bundle_dir, session, message):
    _edit_manifest(bundle_dir, lambda m: m.update(inference={"session": session}))
    with pytest.raises(BundleError, match=message):
        load_bundle(bundle_dir)


def test_mesh_grid_is_the_manifests_or_the_default_within_the_models(bundle_dir):
    from runtime.meshing import DEFAULT_MESH_GRID

    b = load_bundle(bundle_dir)
    assert b.mesh_grid == min(b.shape_grid, DEFAULT_MESH_GRID)
    _edit_manifest(bundle_dir, lambda m: m.update(inference={"mesh_grid": 12}))
    assert load_bundle(bundle_dir).mesh_grid == 12
    _edit_manifest(bundle_dir, lambda m: m.update(inference={"mesh_grid": 1}))
    with pytest.raises(BundleError, match="mesh_grid"):
        load_bundle(bundle_dir)


def test_unavailable_provider_raises_or_falls_back():
    with pytest.raises(BundleError, match="'NoSuchExecutionProvider' is not available"):
        resolve_providers(["NoSuchExecutionProvider"])
    with pytest.warns(RuntimeWarning, match="falling back"):
        assert resolve_providers(["NoSuchExecutionProvider"], fallback=True) == [
            "CPUExecutionProvider"]
    assert resolve_providers(None) == ["CPUExecutionProvider"]
    assert resolve_providers(["cpu"]) == ["CPUExecutionProvider"]


def test_create_sessions_rejects_bad_thread_counts(bundle_dir):
    with pytest.raises(BundleError, match="threads must be an int >= 1"):
        create_sessions(load_bundle(bundle_dir), threads=0)


@pytest.fixture()
def stage(bundle_dir):
    b = load_bundle(bundle_dir)
    return create_sessions(b)["backbone"], b.stages["backbone"]


def test_run_stage_rejects_a_wrong_dtype(stage):
    sess, spec = stage
    with pytest.raises(BundleError, match=r"stage 'backbone': input 'idx' expected int64 of "
                                          r"shape \(points\), got int32 of shape \(4,\)"):
        run_stage(sess, spec, x=np.zeros((4, 3), np.float32), idx=np.zeros(4, np.int32))
    with pytest.raises(BundleError, match=r"input 'x' expected float32 of shape "
                                          r"\(points, 3\), got float64"):
        run_stage(sess, spec, x=np.zeros((4, 3)), idx=np.zeros(4, np.int64))


def test_run_stage_rejects_a_wrong_rank_or_static_size(stage):
    sess, spec = stage
    with pytest.raises(BundleError, match=r"input 'x' expected float32 of shape \(points, 3\), "
                                          r"got float32 of shape \(4, 3, 1\)"):
        run_stage(sess, spec, x=np.zeros((4, 3, 1), np.float32), idx=np.zeros(4, np.int64))
    with pytest.raises(BundleError, match=r"got float32 of shape \(4, 2\)"):
        run_stage(sess, spec, x=np.zeros((4, 2), np.float32), idx=np.zeros(4, np.int64))


def test_run_stage_rejects_inconsistent_dynamic_axes(stage):
    sess, spec = stage
    with pytest.raises(BundleError, match=r"input 'idx' axis 0 \(points\) is 5 but 'x' gives "
                                          r"points = 4"):
        run_stage(sess, spec, x=np.zeros((4, 3), np.float32), idx=np.zeros(5, np.int64))


def test_run_stage_rejects_missing_or_unknown_inputs(stage):
    sess, spec = stage
    with pytest.raises(BundleError, match=r"inputs missing \['idx'\], unexpected \['knn'\]"):
        run_stage(sess, spec, x=np.zeros((4, 3), np.float32), knn=np.zeros(4, np.int64))


def _with_refine(bundle_dir, refine, glue_refine):
    """The bundle with ``refine`` in its model_config (hash updated) and ``glue_refine`` in its
    glue section."""
    def edit(m):
        m["model_config"]["refine"] = refine
        m["config_sha256"] = config_sha256(m["model_config"])
        m["glue"]["refine"] = glue_refine

    _edit_manifest(bundle_dir, edit)


def test_load_bundle_reads_a_refine_section_written_before_the_class_hulls(bundle_dir):
    from runtime.refine import RefineParams

    old = {k: v for k, v in dataclasses.asdict(RefineParams()).items() if k != "hulls"}
    _with_refine(bundle_dir, {}, old)
    assert load_bundle(bundle_dir).glue.refine == RefineParams()


def test_load_bundle_refuses_a_refine_section_that_disagrees(bundle_dir):
    from runtime.boxes import UNIT_CORNERS

    hulls = [UNIT_CORNERS.tolist()] * 9
    _with_refine(bundle_dir, {"hulls": hulls}, {"rescore": 0.5})
    with pytest.raises(BundleError, match="the refinement's hulls in 'glue' differ"):
        load_bundle(bundle_dir)
    _with_refine(bundle_dir, {"hulls": hulls}, {"hulls": hulls, "rescore": 0.0})
    with pytest.raises(BundleError, match="the refinement's rescore in 'glue' differ"):
        load_bundle(bundle_dir)
    _with_refine(bundle_dir, {}, {"hulls": "corners"})
    with pytest.raises(BundleError, match="glue.refine.hulls must be a list per class"):
        load_bundle(bundle_dir)


def _add_no_box_stages(root, names, outputs=None):
    def add(m):
        backbone = m["stages"]["backbone"]
        for name in names:
            shutil.copy(root / "backbone.onnx", root / f"{name}.onnx")
            m["stages"][name] = {"file": f"{name}.onnx",
                                 "sha256": file_sha256(root / f"{name}.onnx"),
                                 "inputs": backbone["inputs"],
                                 "outputs": outputs or backbone["outputs"]}
    _edit_manifest(root, add)


@pytest.mark.parametrize("what, alternate, has", [
    ("no-box", NO_BOX_STAGES, "has_no_box_detector"),
    ("predicted-box", PREDICTED_BOX_STAGES, "has_predicted_box_detector")])
def test_a_bundle_has_an_alternate_detector_whole_or_not_at_all(bundle_dir, what, alternate,
                                                                has):
    assert not getattr(load_bundle(bundle_dir), has)
    first, second = alternate["backbone"], alternate["proposal"]
    _add_no_box_stages(bundle_dir, [first])
    with pytest.raises(BundleError, match=rf"{what} detector needs .*'{second}'\] missing"):
        load_bundle(bundle_dir)
    _add_no_box_stages(bundle_dir, [second])
    b = load_bundle(bundle_dir)
    assert getattr(b, has) and set(b.stages) == {*STAGES, *alternate.values()}
    assert set(create_sessions(b)) == set(b.stages)


def test_a_no_box_stage_with_another_interface_is_refused(bundle_dir):
    spec = json.loads((bundle_dir / "manifest.json").read_text())["stages"]["backbone"]
    other = [{**spec["outputs"][0], "name": "z"}]
    _add_no_box_stages(bundle_dir, ["backbone_no_box", "proposal_no_box"], outputs=other)
    with pytest.raises(BundleError, match="'backbone_no_box' must have the inputs and outputs"):
        load_bundle(bundle_dir)


# --------------------------------------------------------------------------------------------
# The manifest's guards: stage files inside the bundle, checksums in their format, graph
# inputs under the manifest's names


@pytest.mark.parametrize("file", [
    "../{dir}/backbone.onnx", "{abs}", "sub/backbone.onnx", "./backbone.onnx", "..", ".", "",
    "backbone.onnx/", "..\\backbone.onnx", "backbone\0.onnx", 7, None,
])
def test_a_stage_file_outside_the_bundle_is_refused_even_with_the_right_checksum(bundle_dir,
                                                                                 file):
    if isinstance(file, str):  # each names the real backbone.onnx, or nothing
        file = file.format(dir=bundle_dir.name, abs=bundle_dir.resolve() / "backbone.onnx")
    _edit_manifest(bundle_dir, lambda m: m["stages"]["backbone"].update(file=file))
    with pytest.raises(BundleError) as info:
        load_bundle(bundle_dir)
    assert str(info.value) == (f"{bundle_dir / 'manifest.json'}: manifest stage 'backbone': "
                               f"'file' must be a plain file name, got {file!r}")


@pytest.mark.parametrize("sha", [
    "0" * 63, "0" * 65, "g" * 64, " " + "0" * 63, "0" * 63 + "\n", "sha256:" + "0" * 57,
    123, None, ["0" * 64],
])
def test_a_checksum_that_is_not_64_hex_digits_is_refused_before_any_file_is_read(bundle_dir,
                                                                                 sha):
    (bundle_dir / "backbone.onnx").unlink()  # the format is checked first
    _edit_manifest(bundle_dir, lambda m: m["stages"]["backbone"].update(sha256=sha))
    with pytest.raises(BundleError, match=r"manifest.json: manifest stage 'backbone': "
                                          r"'sha256' must be 64 hex digits, got "):
        load_bundle(bundle_dir)


def test_a_checksum_in_capitals_is_the_same_checksum(bundle_dir):
    _edit_manifest(bundle_dir, lambda m: m["stages"]["proposal"].update(
        sha256=m["stages"]["proposal"]["sha256"].upper()))
    assert load_bundle(bundle_dir).stages["proposal"].sha256 == file_sha256(
        bundle_dir / "proposal.onnx")


def _replace_graph(root, stage, write):
    write(root / f"{stage}.onnx")
    _edit_manifest(root, lambda m: m["stages"][stage].update(
        sha256=file_sha256(root / f"{stage}.onnx")))


def test_a_graph_whose_inputs_the_manifest_names_otherwise_is_refused(bundle_dir, tiny_graph):
    sha = load_bundle(bundle_dir).config_sha256
    _replace_graph(bundle_dir, "backbone", lambda p: tiny_graph(p, sha, ("x", "points")))
    with pytest.raises(BundleError) as info:
        create_sessions(load_bundle(bundle_dir), threads=1)
    assert str(info.value) == ("stage 'backbone': graph inputs ['x', 'points'] of "
                               "'backbone.onnx' differ from the manifest's ['x', 'idx']")
    # the manifest naming the graph's inputs makes it a bundle again
    _edit_manifest(bundle_dir, lambda m: m["stages"]["backbone"]["inputs"][1].update(
        name="points"))
    sessions = create_sessions(load_bundle(bundle_dir), threads=1)
    assert [i.name for i in sessions["backbone"].get_inputs()] == ["x", "points"]


def test_a_graph_onnxruntime_cannot_load_is_a_bundle_error_naming_the_file(bundle_dir):
    _replace_graph(bundle_dir, "point_features", lambda p: p.write_bytes(b"\x08\x07garbage"))
    b = load_bundle(bundle_dir)  # its checksum matches: only onnxruntime can tell
    with pytest.raises(BundleError, match=r"stage 'point_features': onnxruntime cannot load "
                                          r"'point_features.onnx' \(InvalidProtobuf: "):
        create_sessions(b, threads=1)


@pytest.mark.parametrize(("edit", "says"), [
    (lambda spec: spec["inputs"][1].update(dtype="float32"),
     r"'idx' is int64 of shape \('points',\) in 'backbone.onnx' but float32 of shape \(points\)"),
    (lambda spec: spec["inputs"][0].update(shape=["points", 4]),
     r"'x' is float32 of shape \('points', 3\) in 'backbone.onnx' but float32 of shape "
     r"\(points, 4\)"),
    (lambda spec: spec["outputs"][0].update(name="z"),
     r"'backbone.onnx' has no output\(s\) \['z'\]"),
])
def test_a_manifest_that_describes_a_graph_otherwise_is_refused_with_its_sessions(bundle_dir,
                                                                                  edit, says):
    _edit_manifest(bundle_dir, lambda m: edit(m["stages"]["backbone"]))
    b = load_bundle(bundle_dir)  # the manifest alone is consistent
    with pytest.raises(BundleError, match=r"stage 'backbone': " + says):
        create_sessions(b, threads=1)


def test_a_multiview_depth_section_is_read_and_a_malformed_one_refused(bundle_dir):
    assert load_bundle(bundle_dir).multiview_depth_params is None
    _edit_manifest(bundle_dir, lambda m: m.update(multiview_depth={"neighbours": 2}))
    params = load_bundle(bundle_dir).multiview_depth_params
    assert params is not None and params.neighbours == 2 and params.hypotheses == 32
    _edit_manifest(bundle_dir, lambda m: m.update(multiview_depth={"neighbors": 2}))
    with pytest.raises(BundleError, match=r"manifest.json: multiview_depth: unknown "
                                          r"parameters \['neighbors'\]"):
        load_bundle(bundle_dir)
