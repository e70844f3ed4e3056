"""runtime.preprocess: the shared frame pool keeps order and raises as a loop would; the image
tensor is the plain division by 255."""

from __future__ import annotations

import threading

import numpy as np
import pytest

from runtime.preprocess import images_to_tensor, map_frames


def test_map_frames_keeps_the_order_of_its_items():
    assert map_frames(lambda x: x * x, list(range(50))) == [x * x for x in range(50)]
    assert map_frames(str, [7]) == ["7"]
    assert map_frames(str, []) == []


def test_map_frames_raises_the_first_failing_items_error():
    def fn(x):
        if x in (3, 9):
            raise ValueError(f"frame {x}")
        return x

    with pytest.raises(ValueError, match="frame 3"):
        map_frames(fn, list(range(12)))


def test_map_frames_runs_beside_the_calling_thread():
    names = set(map_frames(lambda _: threading.current_thread().name, list(range(8))))
    assert all(n.startswith("scatterdet-frames") for n in names)


def test_images_to_tensor_is_channels_first_divided_by_255():
    rng = np.random.default_rng(0)
    images = rng.integers(0, 256, (3, 5, 7, 3), dtype=np.uint8)
    out = images_to_tensor(images)
    assert out.shape == (3, 3, 5, 7) and out.dtype == np.float32 and out.flags.c_contiguous
    expected = images.transpose(0, 3, 1, 2).astype(np.float32) / 255.0
    np.testing.assert_array_equal(out, expected)
