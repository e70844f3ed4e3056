"""`scatterdet export`: a checkpoint becomes a bundle that loads, whose manifest records the
end-to-end parity against PyTorch and the val metrics; a parity failure is loud and leaves no
valid manifest; ``--quantize`` adds an int8 bundle with its parity and speed."""

from __future__ import annotations

import argparse
import json
import shutil
import subprocess
import sys
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import onnx
import pytest

import export.bundle
from export import cli
from export.checkpoint_export import export_checkpoint
from export.no_box import (
    extract_no_box_weights,
    load_no_box_weights,
    merge,
    no_box_model,
    save_no_box_weights,
)
from export.onnx_export import ParityError, ort_session
from export.parity import ExportParityError, end_to_end_parity, match_scene
from export.quantize import MIN_SPEEDUP, gemm_as_matmul, quantize_bundle
from runtime.bundle import (
    NO_BOX_STAGES,
    PREDICTED_BOX_STAGES,
    STAGES,
    BundleError,
    file_sha256,
    load_bundle,
)
from runtime.pipeline import OnnxStageRunner, RecordingRunner
from sdk.detector import Detector
from sdk.evaluate import evaluate
from synth.generate import generate_scene
from train.config import TrainConfig
from train.trainer import save_checkpoint

FRAMES = 6
GLUE = {"score_threshold": 0.05, "max_detections": 128, "nms_iou": 0.25}


def _cli(argv: list[str]) -> int:
    parser = argparse.ArgumentParser(prog="scatterdet")
    cli.add_parser(parser.add_subparsers(dest="command"))
    args = parser.parse_args(argv)
    return args.run(args)


def _argv(ckpt: Path, out: Path, data: Path, *extra: str) -> list[str]:
    return ["export", str(ckpt), "--out", str(out), "--data", str(data), "--frames",
            str(FRAMES), "--parity-scenes", "2", *extra]


@pytest.fixture(scope="module")
def exported(tmp_path_factory, configs, model_factory):
    """One export of a small random model (with --quantize of backbone and proposal) over two
    tiny generated val scenes; the paths and the CLI's exit code."""
    root = tmp_path_factory.mktemp("export_cli")
    run = root / "run"
    run.mkdir()
    cfg = configs["default"]
    model = model_factory(cfg)
    save_checkpoint(run / "model.safetensors", model)
    TrainConfig(model=cfg).save(run / "config.json")
    run_metrics = {"note": "training-side metrics", "map25": 0.125}
    (run / "metrics.json").write_text(json.dumps(run_metrics))
    data = root / "data"
    ids = []
    for i, seed in enumerate((101, 102)):
        sid = f"synth_{i:06d}"
        generate_scene(seed, frames=FRAMES, size=(160, 120)).write(data / "val" / sid, sid)
        ids.append(sid)
    (data / "splits.json").write_text(json.dumps(
        {"train": [], "val": ids, "generator": "synth", "seed": 7, "frames": FRAMES,
         "size": [160, 120]}))
    # the no-box detector: the same model with other stage-3 weights, as a stage-3 run leaves
    # it, in the float16 file the bundle is exported from
    nb_model = _other_stage3(model)
    nb_run = root / "nb_run"
    nb_run.mkdir()
    save_checkpoint(nb_run / "model.safetensors", nb_model)
    nb_file = root / "no_box_detector.safetensors"
    save_no_box_weights(nb_file, extract_no_box_weights(nb_run / "model.safetensors",
                                                        run / "model.safetensors"),
                        run / "model.safetensors")
    out = root / "bundles" / "tiny"
    rc = _cli(_argv(run / "model.safetensors", out, data, "--quantize", "--quantize-stages",
                    "backbone,proposal", "--timing-repeats", "3", "--no-box-weights",
                    str(nb_file), "--no-box-max-points", str(NO_BOX_MAX_POINTS),
                    "--no-box-passes", str(NO_BOX_PASSES),
                    # the same kind of file serves the predicted-box detector
                    "--predicted-box-weights", str(nb_file)))
    return SimpleNamespace(rc=rc, run=run, ckpt=run / "model.safetensors", data=data, out=out,
                           int8=out.with_name("tiny-int8"), ids=ids, model=model,
                           nb_model=nb_model, nb_file=nb_file,
                           scenes=[data / "val" / s for s in ids], run_metrics=run_metrics)


NO_BOX_MAX_POINTS = 150  # the whole-image P_max of the module's export (the model's is 400)
NO_BOX_PASSES = 2  # the draws of points whole images get in the module's export (the model's 1)


def _other_stage3(model):
    """A copy of ``model`` whose backbone and proposal weights are moved (a stand-in for a
    stage-3 run from it)."""
    import copy

    import torch

    nb = copy.deepcopy(model).eval()
    gen = torch.Generator().manual_seed(3)
    with torch.no_grad():
        for name, p in nb.named_parameters():
            if name.startswith(("backbone.", "proposal.")):
                p.mul_(1.3).add_(0.05 * torch.randn(p.shape, generator=gen))
    return nb


def _manifest(path: Path) -> dict:
    return json.loads((path / "manifest.json").read_text())


# --------------------------------------------------------------------------------------------
# The matching rule (no export needed)


def _dets(boxes, labels, scores, points=10):
    return SimpleNamespace(boxes=np.asarray(boxes, np.float64).reshape(-1, 7),
                           labels=np.asarray(labels, np.int64), scores=np.asarray(scores),
                           points=np.zeros((points, 3), np.float32))


BOX = [0.0, 0.0, 0.5, 1.0, 1.0, 1.0, 0.0]


def _shift(dx):
    return [BOX[0] + dx, *BOX[1:]]


def test_match_scene_matches_nearly_equal_boxes_of_the_same_label():
    a = _dets([BOX, _shift(3.0)], [1, 2], [0.9, 0.5])
    b = _dets([_shift(0.01), _shift(3.0)], [1, 2], [0.90003, 0.5])
    m = match_scene(a, b, **GLUE)
    assert (m["matched"], m["unmatched_a"], m["unmatched_b"], m["unexcused"]) == (2, 0, 0, [])


def test_match_scene_excuses_a_detection_at_the_score_threshold_only():
    a = _dets([BOX, _shift(3.0)], [1, 2], [0.9, 0.05004])
    b = _dets([BOX], [1], [0.9])
    m = match_scene(a, b, **GLUE)
    assert m["matched"] == 1 and m["excused_a"] == 1 and m["unexcused"] == []
    a = _dets([BOX, _shift(3.0)], [1, 2], [0.9, 0.3])
    m = match_scene(a, b, **GLUE)
    assert m["excused_a"] == 0 and [u["score"] for u in m["unexcused"]] == [0.3]


def test_match_scene_excuses_swapped_nms_survivors_with_tied_scores():
    # IoU(BOX, shifted by 0.4) = 0.6 / 1.4 > nms_iou: the two are each other's NMS victims
    a = _dets([BOX], [1], [0.5])
    b = _dets([_shift(0.4)], [1], [0.50005])
    m = match_scene(a, b, **GLUE)
    assert m["matched"] == 0 and m["excused_a"] == m["excused_b"] == 1
    b = _dets([_shift(0.4)], [1], [0.52])
    assert len(match_scene(a, b, **GLUE)["unexcused"]) == 2


def test_match_scene_never_matches_other_labels_but_excuses_label_ties():
    a = _dets([BOX], [1], [0.5])
    assert len(match_scene(a, _dets([BOX], [2], [0.6]), **GLUE)["unexcused"]) == 2
    m = match_scene(a, _dets([BOX], [2], [0.50002]), **GLUE)
    assert m["matched"] == 0 and m["unexcused"] == []


def test_match_scene_excuses_ties_at_the_max_detections_cut():
    glue = {**GLUE, "max_detections": 2}
    a = _dets([BOX, _shift(3.0)], [1, 2], [0.9, 0.4])
    b = _dets([BOX, _shift(6.0)], [1, 3], [0.9, 0.40006])
    m = match_scene(a, b, **glue)
    assert m["matched"] == 1 and m["excused_a"] == m["excused_b"] == 1
    assert len(match_scene(a, b, **GLUE)["unexcused"]) == 2  # no cut without a full side


def _evaluation(results, maps):
    report = SimpleNamespace(at=lambda t: SimpleNamespace(mean_ap=maps[t], mean_recall=None))
    return SimpleNamespace(scenes=tuple(f"s{i}" for i in range(len(results))),
                           results=tuple(results), report=report)


def test_end_to_end_parity_fails_on_an_unmatched_box_or_a_map_difference():
    same = [_dets([BOX], [1], [0.9]), _dets([], [], [])]
    ok = end_to_end_parity(_evaluation(same, {0.25: 0.5, 0.5: 0.2}),
                           _evaluation(same, {0.25: 0.504, 0.5: 0.2}), **GLUE)
    assert ok["passed"] and ok["totals"]["matched"] == 1 and ok["matched_fraction"] == 1.0
    bad_map = end_to_end_parity(_evaluation(same, {0.25: 0.5, 0.5: 0.2}),
                                _evaluation(same, {0.25: 0.51, 0.5: 0.2}), **GLUE)
    assert not bad_map["passed"] and "mAP@0.25" in bad_map["failures"][0]
    moved = [_dets([_shift(3.0)], [1], [0.9]), same[1]]
    bad_box = end_to_end_parity(_evaluation(same, {0.25: 0.5, 0.5: 0.2}),
                                _evaluation(moved, {0.25: 0.5, 0.5: 0.2}), **GLUE)
    assert not bad_box["passed"] and bad_box["totals"]["unexcused"] == 2
    assert bad_box["failures"][0].startswith("scene s0: 2 detection(s) unmatched")


def test_end_to_end_parity_budgets_the_tie_excuses():
    # boxes that all moved by 0.3 m with unchanged scores look like NMS ties one by one
    boxes = [_shift(3.0 * i) for i in range(5)]
    scores = [0.9 - 0.1 * i for i in range(5)]
    a = [_dets(boxes, [1] * 5, scores)]
    b = [_dets([[x + 0.3, *rest] for x, *rest in boxes], [1] * 5, scores)]
    maps = {0.25: 0.5, 0.5: 0.2}
    one = end_to_end_parity(_evaluation([_dets(boxes[:1], [1], scores[:1])], maps),
                            _evaluation([_dets(b[0].boxes[:1], [1], scores[:1])], maps), **GLUE)
    assert one["passed"] and one["totals"]["excused_a"] == 1  # a single tie: within budget
    five = end_to_end_parity(_evaluation(a, maps), _evaluation(b, maps), **GLUE)
    assert not five["passed"] and five["totals"]["unexcused"] == 0
    assert "more than the budget of 2" in five["failures"][0]


def test_export_module_imports_without_torch_or_numpy():
    code = ("import sys, export.cli; bad = [m for m in ('torch', 'numpy', 'onnx', "
            "'onnxruntime') if m in sys.modules]; assert not bad, bad")
    subprocess.run([sys.executable, "-c", code], check=True, cwd=Path(cli.__file__).parents[1])


def test_export_refuses_an_output_that_is_not_a_bundle(tmp_path):
    out = tmp_path / "notes"
    out.mkdir()
    (out / "readme.txt").write_text("keep me")
    ckpt = tmp_path / "model.safetensors"
    with pytest.raises(ValueError, match="no such checkpoint"):
        export_checkpoint(ckpt, tmp_path / "b")
    ckpt.write_bytes(b"")  # refused before it is read
    with pytest.raises(ValueError, match="not a bundle directory"):
        export_checkpoint(ckpt, out)
    assert (out / "readme.txt").read_text() == "keep me"
    for bad in (-0.01, 1.0, float("nan")):
        with pytest.raises(ValueError, match=r"--map-tolerance must be in \[0, 1\)"):
            export_checkpoint(ckpt, tmp_path / "b", map_tolerance=bad)
    with pytest.raises(ValueError, match="--no-box-max-points must be >= 1"):
        export_checkpoint(ckpt, tmp_path / "b", no_box_max_points=-1)
    for bad in (-1, 17):
        with pytest.raises(ValueError, match=r"--no-box-passes must be in \[1, 16\]"):
            export_checkpoint(ckpt, tmp_path / "b", no_box_passes=bad)


# --------------------------------------------------------------------------------------------
# The exported bundle

# the module's export (fixture `exported`) takes ~25 s on 2 cores: the tests below are slow


@pytest.mark.slow
def test_cli_writes_a_bundle_that_loads(exported):
    assert exported.rc == 0
    bundle = load_bundle(exported.out)
    assert set(bundle.stages) == {*STAGES, *NO_BOX_STAGES.values(),
                                  *PREDICTED_BOX_STAGES.values()}
    assert bundle.keyframes == FRAMES and bundle.has_no_box_detector
    assert bundle.has_predicted_box_detector
    assert not exported.out.with_name("tiny.partial").exists()
    assert not exported.out.with_name("tiny.failed").exists()
    m = bundle.manifest
    assert m["train_config"] == json.loads((exported.run / "config.json").read_text())
    assert m["data"]["scenes"] == exported.ids and m["data"]["split"] == "val"
    assert m["data"]["generator_seed"] == 7 and m["data"]["dataset"] == str(exported.data)
    # the stage parity of export_bundle is kept, real-scene case included
    for stage in STAGES:
        assert m["parity"]["stages"][stage]["max_rel"] <= 1e-4
        assert "scene" in [c["case"] for c in m["parity"]["stages"][stage]["cases"]]


@pytest.mark.slow
def test_manifest_records_end_to_end_parity(exported):
    e2e = _manifest(exported.out)["parity"]["end_to_end"]
    assert e2e["passed"] and e2e["failures"] == [] and e2e["scenes"] == exported.ids
    t = e2e["totals"]
    assert t["onnx"] == t["torch"] == t["matched"] > 0 and t["unexcused"] == 0
    assert e2e["matched_fraction"] == 1.0
    assert e2e["match_iou"] == 0.9 and e2e["score_tie"] == 1e-4 and "score tie" in e2e["rule"]
    for key in ("mAP@0.25", "mAP@0.5"):
        assert abs(e2e["map"][key]["delta"]) <= e2e["map_tolerance"] == 0.005
    for rec in e2e["per_scene"].values():
        assert rec["points"][0] == rec["points"][1] > 0
    assert "backbone" in e2e["torch_median_stage_ms"]
    replay = _manifest(exported.out)["parity"]["glue_replay"]
    assert replay["passed"] and replay["scenes"] == len(exported.ids)
    assert replay["totals"]["matched"] == replay["totals"]["onnx"] == t["onnx"]
    assert replay["stage_errors"]["proposal"]["center"]["max_rel"] < 1e-4


@pytest.mark.slow
def test_manifest_default_thresholds_are_each_modes_best_f1(exported):
    decode = _manifest(exported.out)["decode"]
    for key, boxes in (("default_score_threshold", True),
                       ("default_score_threshold_no_boxes", False)):
        again = evaluate(Detector(exported.out), exported.scenes, max_frames=FRAMES,
                         use_2d_boxes=boxes, progress=False)
        assert decode[f"{key}_choice"]["threshold"] == again.best_f1["threshold"]
        assert decode[key] == round(again.best_f1["threshold"], 4)


@pytest.mark.slow
def test_manifest_metrics_are_the_onnx_val_scores_with_their_settings(exported):
    metrics = _manifest(exported.out)["metrics"]
    ev = metrics["evaluation"]
    assert (ev["scenes"], ev["frames"], ev["seed"], ev["split"]) == (exported.ids, FRAMES, 0,
                                                                     "val")
    assert set(metrics["median_stage_ms"]) >= {*STAGES, "total"}
    assert metrics["training_run"] == exported.run_metrics
    # the recorded settings reproduce the recorded scores
    again = evaluate(Detector(exported.out), exported.scenes, max_frames=FRAMES, progress=False)
    assert metrics["mAP@0.25"] == again.report.at(0.25).mean_ap
    assert metrics["mAP@0.5"] == again.report.at(0.5).mean_ap
    assert metrics["report"] == json.loads(json.dumps(again.report.to_dict()))
    per_scene = _manifest(exported.out)["parity"]["end_to_end"]["per_scene"]
    assert [per_scene[s]["onnx"] for s in exported.ids] == [len(r.detections)
                                                           for r in again.results]


def _check_alternate_detector(out, section, stages, case, weights):
    """An alternate stage-3 detector of the bundle ``out``: its manifest section and weights'
    hash, and per stage the base stage's interface, parity with PyTorch on the real-scene
    ``case``, float16 initializers each widened by a Cast at the head of the graph, and the
    stage's own name in the file's metadata."""
    m = _manifest(out)
    assert m[section]["stages"] == stages
    assert m[section]["weights_sha256"] == file_sha256(weights)
    for base, alt in stages.items():
        assert m["stages"][alt]["inputs"] == m["stages"][base]["inputs"]
        assert m["stages"][alt]["outputs"] == m["stages"][base]["outputs"]
        par = m["parity"]["stages"][alt]
        assert par["max_rel"] <= 1e-4
        assert case in [c["case"] for c in par["cases"]]
        graph = onnx.load(str(out / f"{alt}.onnx"))
        half = [t for t in graph.graph.initializer if t.data_type == onnx.TensorProto.FLOAT16]
        assert half and all(n.op_type == "Cast" for n in graph.graph.node[:len(half)])
        props = {p.key: p.value for p in graph.metadata_props}
        assert props["stage"] == alt
    return m


@pytest.mark.slow
def test_the_predicted_box_detector_is_exported_stored_half_and_held_to_pytorch(exported):
    _check_alternate_detector(exported.out, "predicted_box_detector", PREDICTED_BOX_STAGES,
                              "scene_predicted", exported.nb_file)
    # the base model's float32 weights are not float16 values: its stages stay float32
    for base in PREDICTED_BOX_STAGES:
        base_graph = onnx.load(str(exported.out / f"{base}.onnx"))
        assert not any(t.data_type == onnx.TensorProto.FLOAT16
                       for t in base_graph.graph.initializer)


@pytest.mark.slow
def test_the_no_box_detector_is_exported_stored_half_and_held_to_pytorch(exported):
    m = _check_alternate_detector(exported.out, "no_box_detector", NO_BOX_STAGES,
                                  "scene_no_box", exported.nb_file)
    # the big backbone weights are half the bytes
    size = {f: (exported.out / f"{f}.onnx").stat().st_size for f in ("backbone", "backbone_no_box")}
    assert size["backbone_no_box"] < 0.6 * size["backbone"]
    e2e = m["parity"]["end_to_end_no_box"]
    assert e2e["passed"] and e2e["totals"]["onnx"] == e2e["totals"]["matched"] > 0
    assert m["metrics"]["no_box"]["evaluation"]["use_2d_boxes"] is False
    assert "no-box detector" in m["metrics"]["no_box"]["source"]


@pytest.mark.slow
def test_the_whole_image_point_budget_and_passes_reach_the_glue_not_the_training_record(exported):
    m = _manifest(exported.out)
    assert m["glue"]["no_box_max_points"] == NO_BOX_MAX_POINTS
    assert m["glue"]["max_points"] == exported.model.cfg.max_points > NO_BOX_MAX_POINTS
    assert m["train_config"]["model"]["no_box_max_points"] == 0  # what the run trained with
    assert m["glue"]["no_box_passes"] == NO_BOX_PASSES
    assert m["train_config"]["model"]["no_box_passes"] == 1
    det = Detector(exported.out)
    whole = det.detect(exported.scenes[0], use_2d_boxes=False, max_frames=FRAMES)
    boxed = det.detect(exported.scenes[0], max_frames=FRAMES)
    assert len(whole.points) == NO_BOX_MAX_POINTS < len(boxed.points)  # the first pass's
    assert "merge_passes" in whole.timings and "merge_passes" not in boxed.timings
    # the eager model the parity held the bundle to scattered with the same budget
    assert m["parity"]["end_to_end_no_box"]["passed"]


@pytest.mark.slow
def test_whole_images_run_the_no_box_detector_and_boxes_the_main_one(exported):
    det = Detector(exported.out)
    assert det.pipeline.no_box_detector
    whole = det.detect(exported.scenes[0], use_2d_boxes=False, max_frames=FRAMES,
                       score_threshold=0.0)
    boxed = det.detect(exported.scenes[0], max_frames=FRAMES, score_threshold=0.0)
    # the same bundle with its no-box stages ignored gives other whole-image detections
    det.pipeline.no_box_detector = False
    main_whole = det.detect(exported.scenes[0], use_2d_boxes=False, max_frames=FRAMES,
                            score_threshold=0.0)
    again_boxed = det.detect(exported.scenes[0], max_frames=FRAMES, score_threshold=0.0)
    assert len(whole.detections) and len(main_whole.detections)
    np.testing.assert_array_equal(whole.points, main_whole.points)
    assert ([d.score for d in whole.detections] != [d.score for d in main_whole.detections])
    assert [d.score for d in boxed.detections] == [d.score for d in again_boxed.detections]


def test_no_box_weights_are_the_stage3_tensors_in_float16_checked_against_the_base(
        tmp_path, configs, model_factory):
    import torch
    from safetensors.torch import load_file

    base = model_factory(configs["default"])
    save_checkpoint(tmp_path / "base.safetensors", base)
    nb = _other_stage3(base)
    save_checkpoint(tmp_path / "nb.safetensors", nb)
    tensors = extract_no_box_weights(tmp_path / "nb.safetensors", tmp_path / "base.safetensors")
    assert tensors and all(k.startswith(("model.backbone.", "model.proposal."))
                           for k in tensors)
    assert {t.dtype for t in tensors.values() if t.is_floating_point()} == {torch.float16}
    save_no_box_weights(tmp_path / "w.safetensors", tensors, tmp_path / "base.safetensors")
    # the file and the full checkpoint give the same rounded tensors; the model takes them
    from_file = load_no_box_weights(tmp_path / "w.safetensors", base)
    from_ckpt = load_no_box_weights(tmp_path / "nb.safetensors", base)
    assert from_file.keys() == from_ckpt.keys()
    assert all(torch.equal(from_file[k], from_ckpt[k]) for k in from_file)
    model = no_box_model(base, from_file)
    sd, own, moved = model.state_dict(), base.state_dict(), nb.state_dict()
    for k, v in sd.items():
        if not k.startswith(("backbone.", "proposal.")):
            assert torch.equal(v, own[k]), k  # the shared stages: the base's
        elif v.is_floating_point():
            assert torch.equal(v, moved[k].half().float()), k  # the run's, rounded
    # merged back into the base: a full checkpoint (e.g. a run's init) of the no-box model
    merge(tmp_path / "w.safetensors", tmp_path / "base.safetensors", tmp_path / "full.safetensors")
    full = load_file(str(tmp_path / "full.safetensors"))
    assert all(torch.equal(full[f"model.{k}"], v) for k, v in sd.items())
    # a run that moved the image stage cannot share it: refused
    moved = _other_stage3(base)
    with torch.no_grad():
        next(p for k, p in moved.named_parameters() if k.startswith("image.")).add_(1.0)
    save_checkpoint(tmp_path / "moved.safetensors", moved)
    with pytest.raises(ValueError, match="differs from"):
        extract_no_box_weights(tmp_path / "moved.safetensors", tmp_path / "base.safetensors")
    with pytest.raises(ValueError, match="differs from the base model"):
        load_no_box_weights(tmp_path / "moved.safetensors", base)
    partial = {k: v for k, v in tensors.items() if not k.startswith("model.proposal.")}
    save_no_box_weights(tmp_path / "partial.safetensors", partial, tmp_path / "base.safetensors")
    with pytest.raises(ValueError, match="stage-3 tensors missing"):
        load_no_box_weights(tmp_path / "partial.safetensors", base)
    with pytest.raises(ValueError, match="stage-3 tensors missing"):  # merge checks alike
        merge(tmp_path / "partial.safetensors", tmp_path / "base.safetensors",
              tmp_path / "bad.safetensors")
    assert not (tmp_path / "bad.safetensors").exists()


@pytest.mark.slow
def test_parity_failure_is_loud_and_leaves_no_valid_manifest(exported, tmp_path, monkeypatch,
                                                             capsys):
    good = exported.out

    def reuse_export(model, out_dir, **kwargs):  # the module's stages, without re-exporting
        out_dir = Path(out_dir)
        for f in good.glob("*.onnx"):
            shutil.copyfile(f, out_dir / f.name)
        manifest = _manifest(good)
        del manifest["parity"]["end_to_end"]
        (out_dir / "manifest.json").write_text(json.dumps(manifest))
        return manifest

    run_stage = OnnxStageRunner._run

    def perturbed(self, stage, inputs):  # the ONNX side's boxes move by 0.3 m
        outputs = run_stage(self, stage, inputs)
        if stage == "proposal":
            outputs = {**outputs, "center": outputs["center"] + np.float32(0.3)}
        return outputs

    monkeypatch.setattr(export.bundle, "export_bundle", reuse_export)
    monkeypatch.setattr(OnnxStageRunner, "_run", perturbed)
    out = tmp_path / "bundle"
    shutil.copytree(good, out)  # a previous good bundle at --out
    before = file_sha256(out / "manifest.json")

    assert _cli(_argv(exported.ckpt, out, exported.data)) == 1
    assert "FAILED" in capsys.readouterr().err
    failed = tmp_path / "bundle.failed"
    assert not (failed / "manifest.json").exists()
    assert not (tmp_path / "bundle.partial").exists()
    record = json.loads((failed / "manifest.failed.json").read_text())
    assert record["status"] == "failed"
    e2e = record["parity"]["end_to_end"]
    assert not e2e["passed"] and e2e["totals"]["unexcused"] > 0
    assert all(f.startswith("scene ") for f in e2e["failures"][:1])
    with pytest.raises(BundleError, match="no manifest.json"):
        load_bundle(failed)
    assert file_sha256(out / "manifest.json") == before  # the previous bundle is untouched
    load_bundle(out)

    with pytest.raises(ExportParityError, match="does not reproduce PyTorch") as err:
        export_checkpoint(exported.ckpt, tmp_path / "other", data=exported.data,
                          parity_scenes=2, frames=FRAMES, progress=False)
    assert err.value.path == tmp_path / "other.failed" and not (tmp_path / "other").exists()


@pytest.mark.slow
def test_a_stage_that_fails_to_export_fails_the_command(exported, tmp_path, monkeypatch,
                                                        capsys):
    def failing_export(model, out_dir, **kwargs):
        (Path(out_dir) / "backbone.onnx").write_bytes(b"half-written")
        raise ParityError("stage 'image_encoder': no exporter produced a graph that passes")

    monkeypatch.setattr(export.bundle, "export_bundle", failing_export)
    out = tmp_path / "bundle"
    assert _cli(_argv(exported.ckpt, out, exported.data)) == 1
    assert "no exporter produced a graph" in capsys.readouterr().err
    assert not out.exists() and not (tmp_path / "bundle.partial").exists()
    assert sorted(p.name for p in (tmp_path / "bundle.failed").iterdir()) == ["backbone.onnx"]


# --------------------------------------------------------------------------------------------
# INT8


@pytest.mark.slow
def test_int8_bundle_loads_runs_and_records_parity_and_speed(exported):
    bundle = load_bundle(exported.int8)  # checksums recomputed, format unchanged
    m = bundle.manifest
    q = m["quantization"]
    assert q["stages"] == ["backbone", "proposal"] and q["weight_type"] == "QInt8"
    assert bundle.model_version.endswith("-int8")
    for stage in STAGES:
        spec = m["stages"][stage]
        assert spec["quantized"] == (stage in q["stages"])
        ops = {n.op_type for n in onnx.load(str(bundle.stage_path(stage))).graph.node}
        assert ("DynamicQuantizeLinear" in ops) == (stage in q["stages"])
        # the scene runs all four stages and each holds weights to quantise, so each was
        # timed and compared: a skip here would be a defect, not a case to pass over
        speed = q["speed"][stage]
        assert "skipped" not in speed, (stage, speed.get("skipped"))
        assert speed["ops"]["integer_ops"], stage
        assert speed["fp32_ms"] > 0 and speed["int8_ms"] > 0 and speed["repeats"] == 3
        assert speed["speedup"] > 0 and speed["max_rel_vs_fp32"] >= 0
        assert set(speed["outputs_vs_fp32"]) == set(bundle.stages[stage].output_names), stage
    assert "Conv" in q["speed"]["image_encoder"]["ops"]["quantized_ops"]
    e2e = q["end_to_end"]
    assert e2e == m["parity"]["end_to_end"] and e2e["compared"] == "int8 vs fp32"
    assert e2e["passed"] and set(e2e["map"]) == {"mAP@0.25", "mAP@0.5"}
    assert e2e["totals"]["int8"] > 0 and e2e["totals"]["fp32"] > 0
    assert q["fp32_bundle"]["manifest_sha256"] == file_sha256(exported.out / "manifest.json")
    assert m["metrics"]["source"] == "onnx int8 bundle" and "mAP@0.25" in m["metrics"]
    res = Detector(exported.int8).detect(exported.scenes[0], max_frames=FRAMES)
    assert len(res.detections) > 0 and res.model["version"].endswith("-int8")


@pytest.mark.slow
def test_gemm_as_matmul_keeps_the_stage_outputs(exported, tmp_path):
    bundle = load_bundle(exported.out)
    rec = RecordingRunner(OnnxStageRunner(bundle))
    Detector.from_runner(rec, bundle.glue, bundle.classes).detect(exported.scenes[0],
                                                                  max_frames=FRAMES)
    for stage in ("backbone", "proposal"):
        model = onnx.load(str(bundle.stage_path(stage)))
        assert gemm_as_matmul(model) > 0
        assert "Gemm" not in {n.op_type for n in model.graph.node}
        path = tmp_path / f"{stage}.onnx"
        onnx.save(model, str(path))
        ref = rec.outputs[stage]
        got = ort_session(path).run(list(ref), rec.inputs[stage])
        for name, g in zip(ref, got):
            np.testing.assert_allclose(g, ref[name], rtol=1e-4, atol=1e-4, err_msg=name)


@pytest.mark.slow
def test_int8_selection_follows_the_measured_speed_and_fails_loudly(exported, tmp_path):
    settings = _manifest(exported.out)["metrics"]["evaluation"]
    out = tmp_path / "auto-int8"
    q = quantize_bundle(exported.out, out, exported.scenes, settings, repeats=2,
                        progress=False)
    speed = _manifest(out)["quantization"]["speed"]
    assert q["stages"] == [s for s in STAGES if speed[s].get("speedup", 0) >= MIN_SPEEDUP]
    load_bundle(out)
    # an impossible accuracy requirement: the int8 bundle is set aside, loudly
    with pytest.raises(ExportParityError, match="int8 bundle loses accuracy"):
        quantize_bundle(exported.out, tmp_path / "strict-int8", exported.scenes, settings,
                        stages=["proposal"], map_tolerance=-1.0, repeats=1, progress=False)
    assert not (tmp_path / "strict-int8").exists()
    assert (tmp_path / "strict-int8.failed" / "manifest.failed.json").is_file()
    assert not (tmp_path / "strict-int8.failed" / "manifest.json").exists()


def test_end_to_end_parity_with_a_matched_fraction_reports_diverged_scenes():
    boxes = [_shift(3.0 * i) for i in range(50)]
    scores = [0.9 - 0.01 * i for i in range(50)]
    maps = {0.25: 0.5, 0.5: 0.2}
    moved = [[x + 3.0, *rest] if i == 0 else [x, *rest] for i, (x, *rest) in enumerate(boxes)]
    a = _evaluation([_dets(boxes, [1] * 50, scores)], maps)
    b = _evaluation([_dets(moved, [1] * 50, scores)], maps)
    strict = end_to_end_parity(a, b, **GLUE)
    assert not strict["passed"] and strict["diverged_scenes"] == []
    loose = end_to_end_parity(a, b, **GLUE, min_matched_fraction=0.95)
    assert loose["passed"] and loose["matched_fraction"] == 49 / 50
    assert loose["diverged_scenes"][0].startswith("scene s0:")
    tight = end_to_end_parity(a, b, **GLUE, min_matched_fraction=0.99)
    assert not tight["passed"] and "fewer than 0.99" in tight["failures"][0]
