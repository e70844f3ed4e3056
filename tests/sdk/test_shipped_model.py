"""The shipped bundle's quality is a tested fact: regenerate the val scenes its manifest was
scored on (the generator is deterministic by seed), run ``sdk.Detector()`` on them, and reach
the mAP the manifest states, within 0.02, with 2D boxes and (by the bundle's no-box detector)
without them."""

from __future__ import annotations

import json

import pytest

from runtime.bundle import load_bundle
from sdk import Detector, default_bundle_path
from sdk.evaluate import evaluate
from synth.generate import generate_scene, scene_seed

TOLERANCE = 0.02


@pytest.fixture(scope="module")
def manifest() -> dict:
    return json.loads((default_bundle_path() / "manifest.json").read_text())


def test_shipped_bundle_loads_and_verifies():
    bundle = load_bundle(default_bundle_path())
    assert bundle.classes[0] == "chair"
    assert bundle.manifest["parity"]["end_to_end"]["passed"] is True
    # the second backbone and proposal stage, run on whole images, held to PyTorch too
    assert bundle.has_no_box_detector
    assert bundle.manifest["parity"]["end_to_end_no_box"]["passed"] is True


@pytest.mark.slow
def test_shipped_model_reaches_its_manifest_map_on_freshly_generated_val_scenes(
        manifest, tmp_path):
    data = manifest["data"]
    settings = manifest["metrics"]["evaluation"]
    ids = settings["scenes"]
    val = data["scenes"]  # the val split's ids in order: scene j of val is val[j]
    # (not "the ids after the train ids": `synth --extend` adds train ids after the val ones)
    dirs = []
    for sid in ids:
        j = val.index(sid)
        scene = generate_scene(scene_seed(int(data["generator_seed"]), "val", j),
                               frames=int(data["generator_frames"]),
                               size=tuple(data["generator_size"]))
        dirs.append(scene.write(tmp_path / sid, sid))
    det = Detector()
    for boxes, stated in ((True, manifest["metrics"]), (False, manifest["metrics"]["no_box"])):
        ev = evaluate(det, dirs, max_frames=int(settings["frames"]), use_2d_boxes=boxes,
                      progress=False)
        for t, key in ((0.25, "mAP@0.25"), (0.5, "mAP@0.5")):
            got = ev.report.at(t).mean_ap
            assert got is not None
            assert abs(got - stated[key]) <= TOLERANCE, (boxes, key, got, stated[key])


def test_the_shipped_bundle_refines_with_2d_boxes_unless_asked_not_to(manifest, tmp_path):
    data = manifest["data"]
    sid = manifest["metrics"]["evaluation"]["scenes"][0]
    j = data["scenes"].index(sid)
    scene = generate_scene(scene_seed(int(data["generator_seed"]), "val", j),
                           frames=12, size=tuple(data["generator_size"]))
    path = scene.write(tmp_path / sid, sid)
    det = Detector()
    assert det.pipeline.glue.refine is not None  # the shipped recipe
    refined = det.detect(path, score_threshold=det.candidate_threshold)
    plain = det.detect(path, score_threshold=det.candidate_threshold, refine=False)
    unboxed = det.detect(path, score_threshold=det.candidate_threshold, use_2d_boxes=False)
    assert "refine_detections" in refined.timings
    assert "refine_detections" not in plain.timings and "refine_detections" not in unboxed.timings
    assert len(refined.detections) and len(plain.detections)
    assert refined.boxes.shape != plain.boxes.shape or not (refined.boxes == plain.boxes).all()
