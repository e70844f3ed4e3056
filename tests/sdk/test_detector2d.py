"""The 2D-detector adapters of sdk/detector2d.py, on tiny ONNX graphs built here with
onnx.helper (nothing downloaded) and on plain Python callables."""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
import onnx
import pytest
from onnx import TensorProto, helper, numpy_helper

from runtime.scene import Box2D
from sdk.detector2d import (
    COCO_TO_SCATTERDET,
    MAX_CANDIDATES,
    CallableDetector2D,
    OnnxDetector2D,
    _letterbox,
    as_detector2d,
    load_class_map,
)

OPSET = 17
S = 160  # YOLO network side in these tests
IMAGE_W, IMAGE_H = 320, 240  # letterboxed into S: scale 0.5, no side pad, 20 px top and bottom
PX = 1e-4  # tolerance on box corners in pixels (float32 outputs, float64 undo)
SCORE = 1e-6  # tolerance on scores passed through from a graph or a callable
MEAN = 1e-3  # on a score that is onnxruntime's float32 mean over the image (off by ~1e-4)


def _image(w: int = IMAGE_W, h: int = IMAGE_H) -> np.ndarray:
    """(h, w, 3) uint8 RGB: red 204 (0.8 after /255), green 0, blue 255."""
    img = np.zeros((h, w, 3), dtype=np.uint8)
    img[..., 0], img[..., 2] = 204, 255
    return img


def _save(graph: onnx.GraphProto, path: Path, metadata: dict[str, str] | None = None) -> Path:
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", OPSET)])
    model.ir_version = 8
    if metadata:
        helper.set_model_props(model, metadata)
    onnx.checker.check_model(model)
    onnx.save(model, str(path))
    return path


def _anchors(rows: list[tuple[float, float, float, float, dict[int, float]]], classes: int = 80,
             n: int = 100, transposed: bool = False) -> np.ndarray:
    """A YOLO output (1, 4 + classes, n) (or transposed (1, n, 4 + classes)) float32: rows of
    (cx, cy, w, h input pixels, {class index: score}); the other anchors score 0."""
    pred = np.zeros((4 + classes, n), dtype=np.float32)
    for j, (cx, cy, w, h, scores) in enumerate(rows):
        pred[:4, j] = (cx, cy, w, h)
        for c, s in scores.items():
            pred[4 + c, j] = s
    return pred.T[None] if transposed else pred[None]


def _yolo(path: Path, pred: np.ndarray, input_dims: list | None = None,
          metadata: dict[str, str] | None = None) -> Path:
    """A graph that returns ``pred`` whatever its input (1, 3, S, S) (0 * the input's mean is
    added, so the input is used)."""
    nodes = [helper.make_node("ReduceMean", ["images"], ["mean"], axes=[1, 2, 3], keepdims=0),
             helper.make_node("Mul", ["mean", "zero"], ["nil"]),
             helper.make_node("Add", ["pred", "nil"], ["output0"])]
    graph = helper.make_graph(
        nodes, "yolo",
        [helper.make_tensor_value_info("images", TensorProto.FLOAT, input_dims or [1, 3, S, S])],
        [helper.make_tensor_value_info("output0", TensorProto.FLOAT, list(pred.shape))],
        initializer=[numpy_helper.from_array(np.zeros((), np.float32), "zero"),
                     numpy_helper.from_array(pred.astype(np.float32), "pred")])
    return _save(graph, path, metadata)


# Anchors in S = 160 input pixels of a 320x240 image (scale 0.5, top pad 20).
ANCHORS = [
    (80, 60, 40, 20, {56: 0.9}),  # chair -> image (120, 60, 200, 100)
    (82, 60, 40, 20, {56: 0.8}),  # chair, IoU 0.905 with the first: suppressed
    (80, 60, 40, 20, {57: 0.7}),  # couch on the chair: another class, kept as sofa
    (120, 60, 20, 20, {0: 0.95}),  # person: no class of ours, dropped
    (40, 40, 10, 10, {56: 0.25}),  # chair below 0.3 -> image (70, 30, 90, 50)
    (40, 100, 40, 40, {60: 0.6}),  # dining table -> image (40, 120, 120, 200)
    (150, 25, 20, 20, {62: 0.5}),  # tv into the top pad -> image (280, -10, 320, 30), clipped
    (20, 120, 10, 10, {0: 0.6, 56: 0.5}),  # best class person: dropped though chair scores 0.5
]
EXPECTED = [
    ("chair", (120, 60, 200, 100), 0.9),
    ("sofa", (120, 60, 200, 100), 0.7),
    ("table", (40, 120, 120, 200), 0.6),
    ("monitor", (280, 0, 320, 30), 0.5),
]


def _check(boxes: tuple[Box2D, ...], expected: list[tuple[str, tuple, float]],
           score_tol: float = SCORE) -> None:
    assert [b.label for b in boxes] == [e[0] for e in expected]
    np.testing.assert_allclose([b.bbox for b in boxes], [e[1] for e in expected], atol=PX)
    np.testing.assert_allclose([b.score for b in boxes], [e[2] for e in expected],
                               atol=score_tol)


# --------------------------------------------------------------------------------------------
# Letterbox


def test_letterbox_centres_keeps_aspect_and_pads_grey():
    image = np.random.default_rng(0).integers(0, 256, (250, 320, 3), dtype=np.uint8)
    boxed, scale, left, top = _letterbox(image, (S, S))
    assert boxed.shape == (S, S, 3) and boxed.dtype == np.uint8
    assert (scale, left, top) == (0.5, 0, 17)  # 125 rows; the odd pad's extra row at the bottom
    np.testing.assert_array_equal(boxed[:17], 114)
    np.testing.assert_array_equal(boxed[17 + 125:], 114)
    want = cv2.resize(image, (160, 125), interpolation=cv2.INTER_LINEAR)
    np.testing.assert_array_equal(boxed[17:17 + 125], want)


# --------------------------------------------------------------------------------------------
# YOLO layout


@pytest.mark.parametrize("transposed", [False, True])
def test_yolo_undoes_letterbox_maps_coco_thresholds_and_nms(tmp_path, transposed):
    path = _yolo(tmp_path / "yolo.onnx", _anchors(ANCHORS, transposed=transposed))
    detector = OnnxDetector2D(path)
    assert detector.layout.layout == "yolo" and detector.layout.input_size == (S, S)
    _check(detector(_image()), EXPECTED)


def test_yolo_threshold_lets_lower_scores_through(tmp_path):
    detector = OnnxDetector2D(_yolo(tmp_path / "yolo.onnx", _anchors(ANCHORS)),
                              score_threshold=0.2)
    _check(detector(_image()), EXPECTED + [("chair", (70, 30, 90, 50), 0.25)])


def test_yolo_iou_threshold_controls_nms(tmp_path):
    detector = OnnxDetector2D(_yolo(tmp_path / "yolo.onnx", _anchors(ANCHORS)),
                              iou_threshold=0.95)
    boxes = detector(_image())
    assert [b.label for b in boxes] == ["chair", "chair", "sofa", "table", "monitor"]
    np.testing.assert_allclose(boxes[1].bbox, (124, 60, 204, 100), atol=PX)


def test_yolo_keeps_the_best_candidates_for_nms(tmp_path):
    n = MAX_CANDIDATES + 50
    # n disjoint 1x1 chairs along the rows of the image, the first scoring highest
    rows = [(0.5 + i % 160, 20.5 + i // 160, 1, 1, {56: 0.9 - 0.5 * i / n}) for i in range(n)]
    detector = OnnxDetector2D(_yolo(tmp_path / "yolo.onnx", _anchors(rows, n=n)))
    boxes = detector(_image())
    assert len(boxes) == MAX_CANDIDATES
    np.testing.assert_allclose([b.score for b in boxes], [r[4][56] for r in rows[:MAX_CANDIDATES]],
                               atol=SCORE)
    x, y = 2 * ((MAX_CANDIDATES - 1) % 160), 2 * ((MAX_CANDIDATES - 1) // 160)  # image px
    np.testing.assert_allclose(boxes[-1].bbox, (x, y, x + 2, y + 2), atol=PX)


def test_yolo_dynamic_input_uses_input_size_or_imgsz_metadata(tmp_path):
    dims = ["batch", 3, "height", "width"]
    pred = _anchors([(80, 60, 40, 20, {56: 0.9})])
    detector = OnnxDetector2D(_yolo(tmp_path / "a.onnx", pred, dims), input_size=S)
    _check(detector(_image()), [("chair", (120, 60, 200, 100), 0.9)])
    # imgsz [h, w] = [128, 160]: scale 0.5, 120 rows, top pad 4
    detector = OnnxDetector2D(_yolo(tmp_path / "b.onnx", pred, dims, {"imgsz": "[128, 160]"}))
    assert detector.layout.input_size == (160, 128)
    _check(detector(_image()), [("chair", (120, 92, 200, 132), 0.9)])
    # no size anywhere: 640, scale 2, top pad 80
    pred = _anchors([(320, 320, 40, 20, {56: 0.9})])
    detector = OnnxDetector2D(_yolo(tmp_path / "c.onnx", pred, dims))
    assert detector.layout.input_size == (640, 640)
    _check(detector(_image()), [("chair", (150, 115, 170, 125), 0.9)])


def test_yolo_fixed_input_refuses_another_input_size(tmp_path):
    with pytest.raises(ValueError, match=r"input_size \(320, 320\) differs from the fixed"):
        OnnxDetector2D(_yolo(tmp_path / "yolo.onnx", _anchors(ANCHORS)), input_size=320)


def test_yolo_names_metadata_maps_classes_and_class_map_keys(tmp_path):
    names = "{0: 'person', 1: 'chair', 2: 'tv', 3: 'toaster'}"
    rows = [(80, 60, 40, 20, {0: 0.9}), (80, 60, 40, 20, {1: 0.8}),
            (40, 100, 40, 40, {2: 0.7}), (150, 100, 20, 20, {3: 0.6})]
    path = _yolo(tmp_path / "yolo.onnx", _anchors(rows, classes=4, n=5), metadata={"names": names})
    detector = OnnxDetector2D(path)
    assert detector.label_map == {1: "chair", 2: "monitor"}
    _check(detector(_image()), [("chair", (120, 60, 200, 100), 0.8),
                                ("monitor", (40, 120, 120, 200), 0.7)])
    detector = OnnxDetector2D(path, class_map={"toaster": "trashbin", 0: "bed"})
    _check(detector(_image()), [("bed", (120, 60, 200, 100), 0.9),
                                ("trashbin", (280, 140, 320, 180), 0.6)])
    with pytest.raises(ValueError, match="'fridge' is not a class name in the 'names'"):
        OnnxDetector2D(path, class_map={"fridge": "cabinet"})


def test_yolo_output_that_disagrees_with_names_metadata_is_refused(tmp_path):
    path = _yolo(tmp_path / "yolo.onnx", _anchors([], classes=5, n=7),
                 metadata={"names": "{0: 'chair', 1: 'couch'}"})
    with pytest.raises(ValueError, match=r"not \(1, 6, N\) nor \(1, N, 6\) for the 2 classes"):
        OnnxDetector2D(path)(_image())


def test_yolo_rejects_names_metadata_that_is_not_a_literal(tmp_path):
    path = _yolo(tmp_path / "yolo.onnx", _anchors(ANCHORS),
                 metadata={"names": "__import__('os').getcwd()"})
    with pytest.raises(ValueError, match="metadata 'names' is not a Python literal"):
        OnnxDetector2D(path)


def test_yolo_refuses_objectness_layout_without_names(tmp_path):
    path = _yolo(tmp_path / "v5.onnx", _anchors([], classes=81, n=100, transposed=True))
    with pytest.raises(ValueError, match="objectness column"):
        OnnxDetector2D(path)(_image())


# --------------------------------------------------------------------------------------------
# torchvision layout


def _torchvision(path: Path, input_dims: list, names: tuple[str, str, str] = ("boxes", "labels",
                 "scores"), batch: bool = False, order: tuple[int, int, int] = (0, 1, 2)) -> Path:
    """A graph with torchvision's outputs: boxes (3, 4) = [W/4, H/4, W/2, H/2] of its input,
    then (0, 0, 10, 10) and (10, 10, 30, 30); labels 62 (chair), 1 (person), 72 (tv); scores
    the mean of the input's channel 0 (red), 0.9, 0.4. ``batch`` adds a leading dim of 1."""
    rank = len(input_dims)
    b, l, s = names
    raw = [f"{n}_raw" for n in names] if batch else [b, l, s]
    inits = [
        numpy_helper.from_array(np.array([-1, -2, -1, -2], np.int64), "whwh_index"),
        numpy_helper.from_array(np.array([[0.25, 0.25, 0.5, 0.5]], np.float32), "quarter"),
        numpy_helper.from_array(np.array([[0, 0, 10, 10], [10, 10, 30, 30]], np.float32),
                                "more_boxes"),
        numpy_helper.from_array(np.array([62, 1, 72], np.int64), "label_values"),
        numpy_helper.from_array(np.array([0.9, 0.4], np.float32), "more_scores"),
        numpy_helper.from_array(np.array(0, np.int64), "red"),
        numpy_helper.from_array(np.array([1], np.int64), "one"),
        numpy_helper.from_array(np.array([0], np.int64), "axis0"),
    ]
    nodes = [
        helper.make_node("Shape", ["images"], ["shape"]),
        helper.make_node("Gather", ["shape", "whwh_index"], ["whwh"], axis=0),
        helper.make_node("Cast", ["whwh"], ["whwh_f"], to=TensorProto.FLOAT),
        helper.make_node("Mul", ["whwh_f", "quarter"], ["box0"]),  # (1, 4)
        helper.make_node("Concat", ["box0", "more_boxes"], [raw[0]], axis=0),  # (3, 4)
        helper.make_node("Identity", ["label_values"], [raw[1]]),
        helper.make_node("ReduceMean", ["images"], ["channel_mean"], axes=[rank - 2, rank - 1],
                         keepdims=0),  # (1, 3) or (3,)
        helper.make_node("Gather", ["channel_mean", "red"], ["red_mean"], axis=rank - 3),
        helper.make_node("Reshape", ["red_mean", "one"], ["red_1"]),  # (1,)
        helper.make_node("Concat", ["red_1", "more_scores"], [raw[2]], axis=0),  # (3,)
    ]
    if batch:
        nodes += [helper.make_node("Unsqueeze", [r, "axis0"], [n]) for r, n in zip(raw, names)]
    lead = [1] if batch else []
    outs = [helper.make_tensor_value_info(b, TensorProto.FLOAT, lead + ["N", 4]),
            helper.make_tensor_value_info(l, TensorProto.INT64, lead + ["N"]),
            helper.make_tensor_value_info(s, TensorProto.FLOAT, lead + ["N"])]
    graph = helper.make_graph(
        nodes, "torchvision",
        [helper.make_tensor_value_info("images", TensorProto.FLOAT, input_dims)],
        [outs[i] for i in order], initializer=inits)
    return _save(graph, path)


TV_DYNAMIC = [("chair", (80, 60, 160, 120), 0.8), ("monitor", (10, 10, 30, 30), 0.4)]


@pytest.mark.parametrize("dims", [[1, 3, "height", "width"], [3, "height", "width"]])
def test_torchvision_dynamic_input_goes_in_at_its_own_size(tmp_path, dims):
    detector = OnnxDetector2D(_torchvision(tmp_path / "frcnn.onnx", dims))
    assert detector.layout.layout == "torchvision" and detector.layout.input_size is None
    # the chair's score is the red mean 204 / 255 = 0.8: RGB order (BGR: 1.0), scaled to [0, 1]
    _check(detector(_image()), TV_DYNAMIC, MEAN)


@pytest.mark.parametrize("dims", [[1, 3, 160, 160], [3, 160, 160]])
def test_torchvision_fixed_input_is_resized_and_boxes_scaled_back(tmp_path, dims):
    detector = OnnxDetector2D(_torchvision(tmp_path / "ssd.onnx", dims))
    assert detector.layout.input_size == (160, 160)
    # (40, 40, 80, 80) and (10, 10, 30, 30) input px, scaled by (320 / 160, 240 / 160)
    _check(detector(_image()), [("chair", (80, 60, 160, 120), 0.8),
                                ("monitor", (20, 15, 60, 45), 0.4)], MEAN)


def test_torchvision_outputs_found_by_dtype_and_shape_without_names(tmp_path):
    path = _torchvision(tmp_path / "retina.onnx", [1, 3, "h", "w"],
                        names=("out_a", "out_b", "out_c"), order=(2, 1, 0))
    detector = OnnxDetector2D(path)
    assert detector.layout.outputs == ("out_a", "out_b", "out_c")
    _check(detector(_image()), TV_DYNAMIC, MEAN)


def test_torchvision_batch_dim_and_threshold(tmp_path):
    path = _torchvision(tmp_path / "batched.onnx", [1, 3, "h", "w"], batch=True)
    _check(OnnxDetector2D(path)(_image()), TV_DYNAMIC, MEAN)
    _check(OnnxDetector2D(path, score_threshold=0.5)(_image()), TV_DYNAMIC[:1], MEAN)


def test_torchvision_class_map_by_index(tmp_path):
    path = _torchvision(tmp_path / "frcnn.onnx", [1, 3, "h", "w"])
    detector = OnnxDetector2D(path, class_map={1: "bathtub"})
    _check(detector(_image()), [("bathtub", (0, 0, 10, 10), 0.9)])
    with pytest.raises(ValueError, match="'chair' is a class name, but .* has no 'names'"):
        OnnxDetector2D(path, class_map={"chair": "chair"})


def test_onnx_describe_is_json_ready(tmp_path):
    detector = OnnxDetector2D(_torchvision(tmp_path / "frcnn.onnx", [1, 3, 160, 160]))
    info = detector.describe()
    assert json.loads(json.dumps(info)) == {
        "kind": "onnx", "name": "frcnn.onnx", "layout": "torchvision", "class_map_size": 6,
        "score_threshold": 0.3, "iou_threshold": 0.5, "input_size": [160, 160]}


# --------------------------------------------------------------------------------------------
# Bad models and arguments


def test_unsupported_graph_names_outputs_and_layouts(tmp_path):
    nodes = [helper.make_node("ReduceMean", ["images"], ["logits"], axes=[2, 3], keepdims=0)]
    graph = helper.make_graph(
        nodes, "classifier",
        [helper.make_tensor_value_info("images", TensorProto.FLOAT, [1, 3, 32, 32])],
        [helper.make_tensor_value_info("logits", TensorProto.FLOAT, [1, 3])])
    path = _save(graph, tmp_path / "classifier.onnx")
    with pytest.raises(ValueError, match=r"classifier.onnx.*'logits' tensor\(float\) \(1, 3\)"
                                         r".*Supported layouts: yolo"):
        OnnxDetector2D(path)


def test_layout_override_that_does_not_fit_is_refused(tmp_path):
    with pytest.raises(ValueError, match="no boxes, labels and scores outputs"):
        OnnxDetector2D(_yolo(tmp_path / "yolo.onnx", _anchors(ANCHORS)), layout="torchvision")


def test_missing_directory_and_non_onnx_files_are_refused(tmp_path):
    with pytest.raises(ValueError, match="nope.onnx does not exist"):
        OnnxDetector2D(tmp_path / "nope.onnx")
    with pytest.raises(ValueError, match="is not a file"):
        OnnxDetector2D(tmp_path)
    junk = tmp_path / "junk.onnx"
    junk.write_bytes(b"this is no protobuf")
    with pytest.raises(ValueError, match="junk.onnx is not an ONNX model"):
        OnnxDetector2D(junk)


def test_bad_class_map_values_and_thresholds_are_refused(tmp_path):
    path = _yolo(tmp_path / "yolo.onnx", _anchors(ANCHORS))
    with pytest.raises(ValueError, match=r"class_map\[56\] = 'seat' is not one of chair"):
        OnnxDetector2D(path, class_map={56: "seat"})
    with pytest.raises(ValueError, match=r"score_threshold must lie in \[0, 1\], got 1.5"):
        OnnxDetector2D(path, score_threshold=1.5)
    with pytest.raises(ValueError, match="iou_threshold must be a number"):
        OnnxDetector2D(path, iou_threshold="high")


def test_coco_map_holds_only_our_classes():
    assert COCO_TO_SCATTERDET == {"chair": "chair", "couch": "sofa", "bed": "bed",
                                  "dining table": "table", "tv": "monitor", "laptop": "monitor"}


# --------------------------------------------------------------------------------------------
# Callables


def test_callable_maps_int_labels_drops_unmapped_and_low_scores():
    def fn(image):
        assert image.shape == (IMAGE_H, IMAGE_W, 3)
        return [{"label": 56, "bbox": [10, 20, 30, 40], "score": 0.6},
                {"label": 0, "bbox": [0, 0, 5, 5], "score": 0.99},
                {"label": 57, "bbox": [1, 1, 2, 2], "score": 0.2},
                {"label": np.int64(57), "bbox": np.array([-0.4, 0, 320.3, 240]), "score": 0.7},
                {"label": 56, "bbox": (50, 50, 60, 60)}]

    detector = CallableDetector2D(fn, class_map={56: "chair", 57: "sofa"})
    _check(detector(_image()), [("chair", (50, 50, 60, 60), 1.0), ("sofa", (0, 0, 320, 240), 0.7),
                                ("chair", (10, 20, 30, 40), 0.6)])


def test_callable_names_labels_without_class_map_must_be_ours():
    detector = CallableDetector2D(lambda img: [{"label": "bed", "bbox": [1, 2, 3, 4]}])
    _check(detector(_image()), [("bed", (1, 2, 3, 4), 1.0)])
    detector = CallableDetector2D(lambda img: [{"label": "couch", "bbox": [1, 2, 3, 4]}])
    with pytest.raises(ValueError, match="detection 0 has 'label' 'couch', not one of"):
        detector(_image())


@pytest.mark.parametrize("returned, message", [
    ([{"label": "bed", "bbox": [1, 2, 3, 4]}] * 3 + [{"label": "bed"}],
     "detector2d returned detection 3 without 'bbox'"),
    ([{"bbox": [1, 2, 3, 4]}], "detection 0 without 'label'"),
    ([[1, 2, 3, 4]], "detection 0 is a list, not a mapping"),
    ([{"label": 1.5, "bbox": [1, 2, 3, 4]}], "detection 0 has 'label' 1.5 of type float"),
    ([{"label": "bed", "bbox": [1, 2, 3]}], "detection 0 has 'bbox' of 3 numbers"),
    ([{"label": "bed", "bbox": "1234"}], "detection 0 has 'bbox' '1234'"),
    ([{"label": "bed", "bbox": [1, 2, "x", 4]}], "detection 0 has 'bbox'"),
    ([{"label": "bed", "bbox": [1, 2, 3, 4], "score": "high"}], "detection 0 has 'score' 'high'"),
    ([{"label": "bed", "bbox": [1, 2, 3, 4], "score": 1.2}], "detection 0: score must lie in"),
    ([{"label": "bed", "bbox": [3, 2, 1, 4]}], "detection 0: bbox needs x0 < x1"),
    ([{"label": "bed", "bbox": [1, 2, 3, 4]}, {"label": "bed", "bbox": [0, 0, 400, 10]}],
     r"detection 1: bbox \[0.0, 0.0, 400.0, 10.0\] lies outside the 320x240 image"),
    (None, "returned a NoneType, expected an iterable"),
    ({"label": "bed", "bbox": [1, 2, 3, 4]}, "returned a dict, expected an iterable"),
])
def test_callable_malformed_returns_name_detection_and_field(returned, message):
    detector = CallableDetector2D(lambda img: returned)
    with pytest.raises(ValueError, match=message):
        detector(_image())


def test_callable_that_raises_is_chained_in_a_value_error():
    def broken(image):
        raise KeyError("weights")

    with pytest.raises(ValueError, match="broken raised KeyError") as info:
        CallableDetector2D(broken)(_image())
    assert isinstance(info.value.__cause__, KeyError)


def test_callable_describe_and_bad_arguments():
    detector = CallableDetector2D(test_callable_describe_and_bad_arguments, class_map={0: "bed"},
                                  score_threshold=0.5)
    assert detector.kind == "callable"
    assert detector.describe() == {"kind": "callable",
                                   "name": "test_callable_describe_and_bad_arguments",
                                   "layout": None, "class_map_size": 1, "score_threshold": 0.5}
    with pytest.raises(TypeError, match="fn must be callable"):
        CallableDetector2D(42)  # type: ignore[arg-type]
    with pytest.raises(ValueError, match=r"score_threshold must lie in \[0, 1\]"):
        CallableDetector2D(print, score_threshold=-0.1)
    with pytest.raises(ValueError, match="class_map is empty"):
        CallableDetector2D(print, class_map={})


# --------------------------------------------------------------------------------------------
# Builders


def test_as_detector2d_builds_or_passes_through(tmp_path):
    path = _yolo(tmp_path / "yolo.onnx", _anchors(ANCHORS))
    onnx_detector = as_detector2d(str(path), score_threshold=0.2)
    assert isinstance(onnx_detector, OnnxDetector2D) and onnx_detector.score_threshold == 0.2
    assert isinstance(as_detector2d(path), OnnxDetector2D)
    wrapped = as_detector2d(lambda img: [], class_map={0: "bed"})
    assert isinstance(wrapped, CallableDetector2D) and wrapped.class_map == {0: "bed"}
    assert wrapped.score_threshold == 0.3
    assert as_detector2d(wrapped) is wrapped
    with pytest.raises(ValueError, match="configure a new adapter"):
        as_detector2d(wrapped, score_threshold=0.5)
    with pytest.raises(TypeError, match="got int"):
        as_detector2d(42)


def test_load_class_map_reads_json_strings_files_and_coco(tmp_path):
    assert load_class_map('{"56": "chair", "couch": "sofa"}') == {56: "chair", "couch": "sofa"}
    file = tmp_path / "classes.json"
    file.write_text(json.dumps({"3": "cabinet"}))
    assert load_class_map(file) == {3: "cabinet"}
    assert load_class_map(str(file)) == {3: "cabinet"}
    assert load_class_map(" COCO ") is None
    with pytest.raises(ValueError, match=r"detector2d classes\[7\] = 'lamp' is not one of"):
        load_class_map('{"7": "lamp"}')
    with pytest.raises(ValueError, match="is not valid JSON"):
        load_class_map("{56: chair}")
    file.write_text("[1, 2]")
    with pytest.raises(ValueError, match="must hold a JSON object"):
        load_class_map(file)
    with pytest.raises(ValueError, match="neither 'coco', a JSON object nor a file"):
        load_class_map("classes_missing.json")
