"""Depth alone: ``sdk.evaluate.evaluate_depth`` and ``scatterdet eval`` on scenes that have
depth frames and no annotation (a real scan with sensor depth), with the shipped bundle."""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import cv2
import numpy as np
import pytest

from runtime.scene import read_scene, write_scene
from sdk.cli import main
from sdk.detector import Detector
from sdk.evaluate import evaluate_depth

FACTOR = 2.0  # the written depth frames are this times the bundle's own prediction


@pytest.fixture(scope="module")
def detector() -> Detector:
    return Detector(threads=1)


@pytest.fixture(scope="module")
def scaled_depth_scene(detector: Detector, scene_without_boxes2d: Path,
                       tmp_path_factory: pytest.TempPathFactory) -> Path:
    """The 4-frame generated scene (160x120, no annotation.json) with its depth frames replaced
    by FACTOR x the bundle's predicted depth (what the evaluation scores), each feature cell
    a constant 4x4 block; the first frame's depth removed."""
    scene = read_scene(scene_without_boxes2d)
    assert scene.objects is None
    net = detector.prepare(scene, use_2d_boxes=False)
    # the depth the evaluation scores: the encoder's, refined by the bundle's plane sweep
    predicted = detector.pipeline.refine_depth(
        detector.pipeline.encode([net.images]).outputs["depth"], net.images, net.K_net,
        net.poses)
    by_id = {f.frame_id: d for f, d in zip(net.frames, predicted)}
    w, h = scene.frames[0].image_size
    frames = []
    for i, f in enumerate(scene.frames):
        depth = cv2.resize(FACTOR * by_id[f.frame_id], (w, h), interpolation=cv2.INTER_NEAREST)
        frames.append(dataclasses.replace(f, image=f.color(), color_path=None, depth_path=None,
                                          depth=None if i == 0 else depth.astype(np.float32)))
    root = tmp_path_factory.mktemp("scaled_depth") / "scaled"
    return write_scene(root, "scaled", frames)


def test_depth_alone_measures_a_known_scale(detector, scaled_depth_scene):
    ev = evaluate_depth(detector, [scaled_depth_scene], progress=False)
    assert (ev.frames, ev.without_depth) == (3, 1)
    d = ev.depth
    assert d["pixels"] == 3 * 40 * 30
    # depth frames are stored in whole millimetres: the ratio is 2 up to that rounding
    assert d["scale"] == pytest.approx(FACTOR, abs=2e-3)
    assert d["abs_rel"] == pytest.approx(1 - 1 / FACTOR, abs=2e-3)  # |d - 2d| / 2d
    assert d["delta1"] == 0.0
    assert ev.per_scene == (("scaled", d),)


def test_the_eval_command_scores_depth_alone_when_there_is_no_annotation(
        scaled_depth_scene, tmp_path, capsys):
    out = tmp_path / "ev"
    rc = main(["eval", "models/scatterdet-synth", "--data", str(scaled_depth_scene.parent),
               "--threads", "1", "--out", str(out)])
    assert rc == 0
    printed = capsys.readouterr().out
    assert "1 keyframes without a depth frame left out" in printed
    record = json.loads((out / "metrics.json").read_text())
    assert record["depth_only"] is True
    assert record["keyframes_scored"] == 3
    assert record["depth"]["scale"] == pytest.approx(FACTOR, abs=2e-3)
    assert set(record["per_scene"]) == {"scaled"}
    assert "| all | 3600 |" in (out / "metrics.md").read_text()
    # the shipped bundle sweeps; --monocular-depth scores the image stage's own depth
    assert record["multiview_depth"] == Detector().pipeline.multiview_depth.to_mapping()
    assert "multiview_depth" in record["median_stage_ms"]
    rc = main(["eval", "models/scatterdet-synth", "--data", str(scaled_depth_scene.parent),
               "--threads", "1", "--monocular-depth", "--out", str(out)])
    assert rc == 0
    mono = json.loads((out / "metrics.json").read_text())
    assert mono["multiview_depth"] is None and "multiview_depth" not in mono["median_stage_ms"]
    assert mono["depth"]["pixels"] == record["depth"]["pixels"]


def test_depth_alone_refuses_detection_options_and_scenes_without_depth(
        scaled_depth_scene, detector, tmp_path, capsys):
    rc = main(["eval", "models/scatterdet-synth", "--data", str(scaled_depth_scene.parent),
               "--images-only", "--recon"])
    assert rc == 2
    err = capsys.readouterr().err
    assert "--images-only, --recon: detection options" in err
    assert "scenes without annotation.json" in err

    scene = read_scene(scaled_depth_scene)
    bare = write_scene(tmp_path / "bare", "bare", [
        dataclasses.replace(f, image=f.color(), color_path=None, depth=None, depth_path=None)
        for f in scene.frames])
    with pytest.raises(ValueError, match=r"bare: none of its 4 keyframes has a depth frame"):
        evaluate_depth(detector, [bare], progress=False)
