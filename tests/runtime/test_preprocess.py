"""runtime.preprocess: the shared frame pool keeps order and raises as a loop would; the image
tensor is the plain division by 255; a frame stream hands on the same tensor in chunks."""

from __future__ import annotations

import threading
import time

import numpy as np
import pytest

from runtime.preprocess import FrameStream, images_to_tensor, map_frames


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


def _frame(i):
    rng = np.random.default_rng(i)
    return rng.integers(0, 256, (6, 8, 3), dtype=np.uint8), i


def test_frame_stream_hands_on_the_images_tensor_in_order_in_growing_chunks():
    stream = FrameStream(_frame, list(range(25)), (8, 6), chunk=10, first=2)
    chunks = [c.copy() for c in stream]
    assert [len(c) for c in chunks] == [2, 10, 10, 3]
    expected = images_to_tensor(np.stack([_frame(i)[0] for i in range(25)]))
    np.testing.assert_array_equal(np.concatenate(chunks), expected)
    np.testing.assert_array_equal(stream.images, expected)  # the chunks are views into it
    assert [r[1] for r in stream.results] == list(range(25))
    one = FrameStream(_frame, [4], (8, 6))
    assert [len(c) for c in one] == [1] and one.results[0][1] == 4


def test_frame_stream_queues_the_rest_once_the_first_chunk_is_in():
    later = threading.Event()  # a frame after the first chunk has started
    early: list[bool] = []  # per first-chunk frame: had a later one started when it ended?

    def fn(i):
        if i >= 2:
            later.set()
            return _frame(i)
        time.sleep(0.05)
        early.append(later.is_set())
        return _frame(i)

    it = iter(FrameStream(fn, list(range(25)), (8, 6), chunk=10, first=2))
    assert len(next(it)) == 2
    assert early == [False, False]  # the first chunk's frames ran alone
    assert later.wait(5.0)  # and the rest decode while the caller encodes the first chunk
    assert [len(c) for c in it] == [10, 10, 3]
    assert list(FrameStream(_frame, [], (8, 6))) == []


def test_frame_stream_raises_the_first_failing_frames_error_when_its_chunk_comes():
    def fn(i):
        if i in (13, 21):
            raise ValueError(f"frame {i}")
        return _frame(i)

    stream = FrameStream(fn, list(range(25)), (8, 6), chunk=10, first=2)
    it = iter(stream)
    assert len(next(it)) == 2 and len(next(it)) == 10  # frames 0-11 come before the error
    with pytest.raises(ValueError, match="frame 13"):
        next(it)
    with pytest.raises(ValueError, match="chunk and first must be >= 1"):
        FrameStream(fn, [1, 2], (8, 6), chunk=0)


def _ray_depth(shape: tuple[int, int], K: np.ndarray) -> np.ndarray:
    """Depth 2 + x_n at every pixel centre, x_n = (u + 0.5 - cx) / fx: a field of the ray alone,
    so two cameras with one centre and axes see the same value along one ray."""
    h, w = shape
    u = (np.arange(w) + 0.5 - K[0, 2]) / K[0, 0]
    return np.broadcast_to(2.0 + u[None, :], (h, w)).astype(np.float32)


def test_a_depth_frame_with_its_own_intrinsics_lands_where_the_colour_camera_sees_it():
    from runtime.preprocess import depth_on_color_grid, resize_depth
    from runtime.scene import scale_intrinsics

    K = np.array([[300.0, 0, 160.0], [0, 300.0, 120.0], [0, 0, 1]])  # colour, 320x240
    Kd = np.array([[140.0, 0, 70.0], [0, 140.0, 62.0], [0, 0, 1]])  # depth, 160x120, shifted
    depth = _ray_depth((120, 160), Kd)
    out = depth_on_color_grid(depth, Kd, K, (320, 240), (40, 30))
    want = _ray_depth((30, 40), scale_intrinsics(K, 40 / 320, 30 / 240))
    seen = out > 0
    # the depth camera sees x_n from -0.50 to 0.64, the colour one -0.53 to 0.53: the colour
    # grid's first column lies beyond the depth frame and stays 0, the rest has the ray's depth
    assert not seen[:, 0].any() and seen[:, 1:].all()
    np.testing.assert_allclose(out[seen], want[seen], atol=2.5 / 140)
    # the old way (the depth frame taken as the colour grid) is off by the two K's difference
    assert np.abs(resize_depth(depth, (40, 30)) - want).max() > 0.1  # 5% of the depth
    # without its own K the frame is the colour grid: resize_depth exactly
    np.testing.assert_array_equal(depth_on_color_grid(depth, None, K, (320, 240), (40, 30)),
                                  resize_depth(depth, (40, 30)))


def test_resize_depth_keeps_a_depth_some_pixel_saw_and_skips_holes():
    from runtime.preprocess import resize_depth

    depth = np.zeros((4, 8), np.float32)
    depth[:, :2] = 1.0  # block 0: half at 1 m, half at 3 m (an edge)
    depth[:, 2:4] = 3.0
    depth[:2, 4:8] = 2.0  # block 1: 2 m and 4 m over holes, NaN and inf
    depth[2, 4:8] = 4.0
    depth[3, 4] = np.nan
    depth[3, 5] = np.inf
    out = resize_depth(depth, (2, 1))
    # the near side of the edge, not 2 m in mid-air; the holes left out of the block's median
    np.testing.assert_array_equal(out, [[1.0, 2.0]])
    assert resize_depth(np.zeros((4, 4), np.float32), (1, 1))[0, 0] == 0.0
    odd = np.array([[5.0, 1.0, 3.0, 0.0]], np.float32).reshape(2, 2)
    assert resize_depth(odd, (1, 1))[0, 0] == 3.0  # the middle of three valid pixels
