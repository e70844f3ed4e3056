"""runtime.boxes2d: 2D IoU, class-wise NMS, heatmap peaks and the 2D detector's decoding."""

from __future__ import annotations

import numpy as np
import pytest

from runtime.boxes2d import FrameBoxes, box_iou_2d, decode_boxes2d, heatmap_peaks, nms_2d


def test_box_iou_2d_matches_hand_computed_values():
    a = np.array([[0, 0, 10, 10], [0, 0, 0, 5]], np.float32)  # the second is empty
    b = np.array([[5, 0, 15, 10], [20, 20, 30, 30], [0, 0, 10, 10]], np.float32)
    iou = box_iou_2d(a, b)
    np.testing.assert_allclose(iou, [[50 / 150, 0.0, 1.0], [0.0, 0.0, 0.0]], atol=1e-12)


def test_nms_2d_drops_overlaps_of_one_label_only():
    boxes = np.array([[0, 0, 10, 10], [1, 0, 11, 10], [1, 0, 11, 10], [40, 40, 50, 50]], float)
    scores = np.array([0.9, 0.8, 0.95, 0.5])
    labels = np.array([0, 0, 1, 0])
    keep = nms_2d(boxes, scores, labels, 0.5)
    np.testing.assert_array_equal(keep, [2, 0, 3])  # box 1 overlaps box 0 of its label
    np.testing.assert_array_equal(nms_2d(boxes, scores, None, 0.5), [2, 3])
    assert nms_2d(np.zeros((0, 4)), np.zeros(0), None, 0.5).shape == (0,)
    with pytest.raises(ValueError, match="iou_threshold"):
        nms_2d(boxes, scores, labels, 1.5)
    with pytest.raises(ValueError, match="labels"):
        nms_2d(boxes, scores, labels[:2], 0.5)


def test_heatmap_peaks_keeps_local_maxima_of_3x3():
    heat = np.zeros((1, 5, 6), np.float32)
    heat[0, 1, 1] = 0.9
    heat[0, 1, 2] = 0.5  # beside a higher peak: suppressed
    heat[0, 4, 0] = 0.3  # in the corner: a peak within the map
    heat[0, 3, 3] = heat[0, 3, 4] = 0.4  # a plateau keeps both
    got = heatmap_peaks(heat)
    want = np.zeros_like(heat)
    want[0, 1, 1], want[0, 4, 0], want[0, 3, 3], want[0, 3, 4] = 0.9, 0.3, 0.4, 0.4
    np.testing.assert_array_equal(got, want)


def test_decode_boxes2d_takes_best_peaks_with_their_cell_boxes():
    heat = np.zeros((2, 3, 4, 5), np.float32)
    boxes = np.zeros((2, 4, 4, 5), np.float32)
    heat[0, 2, 1, 1] = 0.8
    boxes[0, :, 1, 1] = [2, 3, 30, 20]
    heat[0, 0, 3, 4] = 0.6
    boxes[0, :, 3, 4] = [-5, 4, 12, 25]  # clipped to the 20 x 16 image
    heat[0, 1, 0, 3] = 0.1  # under the threshold
    out = decode_boxes2d(heat, boxes, 0.3, 8, image_size=(20, 16))
    assert len(out) == 2 and len(out[1]) == 0
    np.testing.assert_array_equal(out[0].labels, [2, 0])
    np.testing.assert_allclose(out[0].scores, [0.8, 0.6])
    np.testing.assert_allclose(out[0].boxes, [[2, 3, 20, 16], [0, 4, 12, 16]])
    top = decode_boxes2d(heat, boxes, 0.3, 1)
    assert len(top[0]) == 1 and top[0].labels[0] == 2


def test_decode_boxes2d_merges_two_peaks_of_one_object():
    heat = np.zeros((1, 1, 6, 6), np.float32)
    boxes = np.zeros((1, 4, 6, 6), np.float32)
    heat[0, 0, 1, 1], heat[0, 0, 1, 4] = 0.9, 0.7  # two peaks, the same box
    boxes[0, :, 1, 1] = [0, 0, 20, 20]
    boxes[0, :, 1, 4] = [1, 0, 21, 20]
    assert len(decode_boxes2d(heat, boxes, 0.3, 8, iou_threshold=0.7)[0]) == 1
    assert len(decode_boxes2d(heat, boxes, 0.3, 8, iou_threshold=1.0)[0]) == 2


def test_decode_boxes2d_refuses_mismatched_shapes():
    with pytest.raises(ValueError, match="must agree"):
        decode_boxes2d(np.zeros((1, 3, 4, 5)), np.zeros((1, 4, 4, 6)), 0.3, 4)
    with pytest.raises(ValueError, match="max_per_frame"):
        decode_boxes2d(np.zeros((1, 3, 4, 5)), np.zeros((1, 4, 4, 5)), 0.3, 0)


def test_frame_boxes_scaled():
    fb = FrameBoxes(np.array([[1, 2, 3, 4]], np.float32), np.array([1]), np.array([0.5]))
    np.testing.assert_allclose(fb.scaled(2.0, 0.5).boxes, [[2, 1, 6, 2]])
