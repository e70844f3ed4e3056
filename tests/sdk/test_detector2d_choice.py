"""sdk/detector2d_choice.py: the three 2D-detector flags checked into plain values (errors
name the flag), their round trip through JSON, and the Detector keywords they make."""

from __future__ import annotations

import argparse
import json
import pickle

import numpy as np
import pytest

from sdk.detector2d import OnnxDetector2D
from sdk.detector2d_choice import (
    Detector2DChoice,
    add_detector2d_arguments,
    choice_of_args,
    detector2d_choice,
)


def _parse(argv):
    parser = argparse.ArgumentParser()
    add_detector2d_arguments(parser)
    return choice_of_args(parser.parse_args(argv))


@pytest.mark.parametrize("word, kwargs", [("bundle", {"detector2d": "bundle"}),
                                          ("BUNDLE", {"detector2d": "bundle"}),
                                          (None, {"detector2d": "bundle"}),
                                          ("none", {"detector2d": None})])
def test_words_choose_the_bundles_detector_or_none(word, kwargs):
    choice = detector2d_choice(word)
    assert not choice.is_user and choice.check() is None
    assert choice.detector_kwargs() == kwargs


def test_flags_default_to_the_bundles_detector():
    assert _parse([]) == Detector2DChoice()


def test_a_path_becomes_absolute_and_classes_json_ready(chair_detector2d, monkeypatch):
    path = chair_detector2d.path
    monkeypatch.chdir(path.parent)
    choice = _parse(["--detector2d", path.name, "--detector2d-classes",
                     '{"62": "sofa", "dog": "bed"}', "--detector2d-threshold", "0.5"])
    assert choice.is_user and choice.detector == str(path.resolve())
    assert choice.classes == {"62": "sofa", "dog": "bed"} and choice.threshold == 0.5
    # plain values: picklable (process pools, Ray) and equal after a JSON round trip
    assert pickle.loads(pickle.dumps(choice)) == choice
    assert Detector2DChoice.from_dict(json.loads(json.dumps(choice.to_dict()))) == choice
    kwargs = choice.detector_kwargs()
    assert kwargs["detector2d"] == choice.detector and kwargs["detector2d_threshold"] == 0.5
    assert json.loads(kwargs["detector2d_classes"]) == {"62": "sofa", "dog": "bed"}


def test_check_builds_the_users_detector_with_its_class_map(chair_detector2d):
    choice = detector2d_choice(str(chair_detector2d.path), '{"62": "sofa"}', 0.5)
    adapter = choice.check()
    assert isinstance(adapter, OnnxDetector2D) and adapter.score_threshold == 0.5
    (box,) = adapter(np.zeros((120, 160, 3), np.uint8))
    assert box.label == "sofa"  # the digit key is COCO's class index 62, mapped to ours
    np.testing.assert_allclose(box.bbox, chair_detector2d.bbox, rtol=0, atol=1e-4)
    assert box.score == pytest.approx(chair_detector2d.score, abs=1e-6)
    assert choice.detector_kwargs(adapter) == {"detector2d": adapter}
    assert detector2d_choice(str(chair_detector2d.path), "coco").classes is None


@pytest.mark.parametrize("argv, message", [
    (["--detector2d", "/nowhere/d.onnx"], "--detector2d /nowhere/d.onnx: no such file"),
    (["--detector2d", " "], "--detector2d is empty"),
    (["--detector2d-classes", "coco"], "--detector2d-classes configures a 2D detector of "
                                       "your own: it needs --detector2d PATH"),
    (["--detector2d", "none", "--detector2d-threshold", "0.4"],
     "--detector2d-threshold configures .* not 'none'"),
    (["--detector2d", "{chairs}", "--detector2d-threshold", "1.5"],
     r"--detector2d-threshold must lie in \[0, 1\], got 1.5"),
    (["--detector2d", "{chairs}", "--detector2d-classes", "{not json"],
     "--detector2d-classes: the JSON string is not valid JSON"),
    (["--detector2d", "{chairs}", "--detector2d-classes", '{"62": "lamp"}'],
     "--detector2d-classes: .*'lamp' is not one of chair"),
])
def test_bad_flags_are_refused_naming_the_flag(chair_detector2d, argv, message):
    argv = [a.replace("{chairs}", str(chair_detector2d.path)) for a in argv]
    with pytest.raises(ValueError, match=message):
        _parse(argv)


def test_check_refuses_a_file_that_is_no_onnx_detector_naming_the_flag(tmp_path):
    path = tmp_path / "model.onnx"
    path.write_bytes(b"not onnx")
    choice = detector2d_choice(str(path))  # a file: its content is read by check()
    with pytest.raises(ValueError, match="--detector2d: .*model.onnx is not an ONNX model"):
        choice.check()
