"""Frame preprocessing shared by training, export and the runtime: one implementation.

The network sees every frame at one fixed size (the bundle's ``image_size``); intrinsics and
2D boxes are scaled with it. Depth, features and the PointPainting class maps live at
``1 / feature_stride`` of that size.

:func:`map_frames` runs per-frame work (decoding, resizing, colour conversion) on a shared pool
of threads: OpenCV's decoders and resizers and numpy's casts release the GIL, so the frames of a
request are prepared on every core instead of one.
"""

from __future__ import annotations

import os
from collections.abc import Callable, Iterator, Sequence
from concurrent.futures import ThreadPoolExecutor
from typing import Any, Generic, TypeVar

import cv2
import numpy as np

from runtime.parallel import shared_thread_pool
from runtime.scene import scale_intrinsics

T = TypeVar("T")
R = TypeVar("R")

MAX_FRAME_WORKERS = 4
"""Threads of the shared frame pool at most (one per core up to this)."""

def _frame_pool() -> ThreadPoolExecutor:
    return shared_thread_pool("scatterdet-frames", min(MAX_FRAME_WORKERS, os.cpu_count() or 1))


def map_frames(fn: Callable[[T], R], items: Sequence[T]) -> list[R]:
    """``[fn(item) for item in items]``, in order, on the shared frame pool (inline for fewer
    than two items). An exception is raised as the plain loop would raise it: that of the
    first failing item."""
    return list(_frame_results(fn, items))


def _frame_results(fn: Callable[[T], R], items: Sequence[T]) -> Iterator[R]:
    """:func:`map_frames`' results as they come, in order."""
    if len(items) < 2:
        return (fn(item) for item in items)
    return _frame_pool().map(fn, items)


ENCODER_CHUNK = 10
"""Frames per image-encoder run when the frames stream in (:class:`FrameStream`): the
encoder's outputs are the same bit for bit at any batch (convolutions see one image at a
time) and it runs as fast on 10 as on 50 (107 against 105 ms for 50 frames measured)."""

FIRST_CHUNK = 2
"""Frames of the first chunk: the encoder starts once these are decoded, not ten."""


F = TypeVar("F", bound=tuple[Any, ...])


class FrameStream(Generic[T, F]):
    """Per-frame work (``fn``: a frame to its (h, w, 3) uint8 network image, first, and
    whatever else) on the shared frame pool, each image converted there into its row of
    :attr:`images` (``images_to_tensor``), handed on in chunks as they finish: iterating
    yields (n, 3, h, w) float32 views into :attr:`images` of
    :data:`ENCODER_CHUNK` frames at most (the first :data:`FIRST_CHUNK`), in order, so that the
    image encoder runs on the first frames while the pool decodes the next. After the iteration
    :attr:`results` holds every frame's ``fn`` result in order. An exception is raised as
    :func:`map_frames` would raise it (that of the first failing frame), when its chunk comes."""

    def __init__(self, fn: Callable[[T], F], items: Sequence[T],
                 size: tuple[int, int], chunk: int = ENCODER_CHUNK,
                 first: int = FIRST_CHUNK) -> None:
        if chunk < 1 or first < 1:
            raise ValueError(f"chunk and first must be >= 1, got {chunk} and {first}")
        self.fn, self.items, self.chunk, self.first = fn, items, int(chunk), int(first)
        w, h = size
        self.images = np.empty((len(items), 3, h, w), dtype=np.float32)
        self.results: list[F] = []

    def _work(self, i: int) -> F:
        """Frame i's ``fn``, its image converted into ``images[i]`` on the pool thread."""
        res = self.fn(self.items[i])
        images_to_tensor(res[0][None], out=self.images[i:i + 1])
        return res

    def __iter__(self) -> Iterator[np.ndarray]:
        n = len(self.items)
        if n == 0:
            return
        head = min(self.first, n)
        # The first chunk's frames go to the pool alone: with the rest queued behind them the
        # workers went on with those in Python and held the GIL when the waiting thread woke
        # (the first chunk came 3.4 ms after the request instead of 1.8 ms). The rest are
        # queued once it is in, before the encoder starts on it.
        self.results.extend(_frame_results(self._work, range(head)))
        rest = _frame_results(self._work, range(head, n))
        yield self.images[:head]
        start = head
        for i, res in enumerate(rest, start=head):
            self.results.append(res)
            if i + 1 - start == self.chunk or i + 1 == n:
                yield self.images[start:i + 1]
                start = i + 1


def resize_image(image: np.ndarray, size: tuple[int, int]) -> np.ndarray:
    """Resize (H, W, 3) uint8 RGB to ``size`` = (width, height); area filter when shrinking."""
    w, h = size
    if image.shape[1] == w and image.shape[0] == h:
        return image
    shrink = image.shape[1] > w or image.shape[0] > h
    interp = cv2.INTER_AREA if shrink else cv2.INTER_LINEAR
    return cv2.resize(image, (w, h), interpolation=interp)


def resize_depth(depth: np.ndarray, size: tuple[int, int]) -> np.ndarray:
    """Resize (h, w) float32 metres to ``size`` = (width, height) without mixing in holes.

    Each output pixel takes the lower median of the valid input pixels it covers, the
    ``(n - 1) // 2``-th smallest of n, so that it is always a depth some pixel saw: where a
    block is half a near surface and half a far one, the near one, never a point in mid-air
    between them (nearest when enlarging); a pixel with no valid input stays 0.
    """
    w, h = size
    H, W = depth.shape
    if (W, H) == (w, h):
        return depth.astype(np.float32)
    if W % w == 0 and H % h == 0:
        fy, fx = H // h, W // w
        blocks = depth.reshape(h, fy, w, fx).transpose(0, 2, 1, 3).reshape(h, w, fy * fx)
        valid = np.isfinite(blocks) & (blocks > 0)
        ordered = np.sort(np.where(valid, blocks, np.inf), axis=2)  # the valid ones first
        n = valid.sum(axis=2)
        low = np.take_along_axis(ordered, (np.maximum(n, 1) - 1)[..., None] // 2, axis=2)[..., 0]
        return np.where(n > 0, low, 0.0).astype(np.float32)
    return cv2.resize(depth, (w, h), interpolation=cv2.INTER_NEAREST).astype(np.float32)


def depth_on_color_grid(depth: np.ndarray, depth_K: np.ndarray | None, K: np.ndarray,
                        image_size: tuple[int, int], size: tuple[int, int]) -> np.ndarray:
    """A depth frame (h, w) float32 metres on the colour image's pixel grid resized to ``size``
    = (width, height), as :func:`resize_depth` makes it (the lower median of the valid pixels
    each output pixel covers).

    Without ``depth_K`` the depth frame is the colour image's grid at its own size (FORMAT.md:
    ``intrinsic_depth.txt`` is given when the depth frames' K differs). With it, the depth
    camera has the colour camera's centre and axes and other intrinsics (K: the colour one of
    an ``image_size`` = (width, height) image), so each depth pixel moves by the affine map
    between the two K (camera z, the depth, is unchanged): the frame is first carried, nearest
    pixel, onto the colour grid at a whole multiple of ``size`` near its own resolution, 0 where
    the depth camera sees nothing, then block-medianed."""
    if depth_K is None:
        return resize_depth(depth, size)
    w, h = size
    f = max(1, int(round(depth.shape[1] / w)))
    Ki = scale_intrinsics(K, w * f / image_size[0], h * f / image_size[1])
    Kd = np.asarray(depth_K, dtype=np.float64)
    ax, ay = Kd[0, 0] / Ki[0, 0], Kd[1, 1] / Ki[1, 1]
    # destination pixel index -> source pixel index, pixel centres at index + 0.5
    M = np.array([[ax, 0.0, ax * (0.5 - Ki[0, 2]) + Kd[0, 2] - 0.5],
                  [0.0, ay, ay * (0.5 - Ki[1, 2]) + Kd[1, 2] - 0.5]])
    carried = cv2.warpAffine(np.ascontiguousarray(depth, dtype=np.float32), M, (w * f, h * f),
                             flags=cv2.INTER_NEAREST | cv2.WARP_INVERSE_MAP,
                             borderMode=cv2.BORDER_CONSTANT, borderValue=0.0)
    return resize_depth(carried, size)


def frame_to_network(
    image: np.ndarray, K: np.ndarray, size: tuple[int, int]
) -> tuple[np.ndarray, np.ndarray]:
    """Image and intrinsics at the image encoder's size.

    image: (H, W, 3) uint8 RGB; K: (3, 3) of that image; size: network (width, height).
    Returns the resized (h, w, 3) uint8 RGB and K (3, 3) float64 of the resized image; the
    caller stacks the frames and converts them at once with :func:`images_to_tensor` (one
    cast of the whole batch costs a third of one cast per frame).
    """
    H, W = image.shape[:2]
    return resize_image(image, size), scale_intrinsics(K, size[0] / W, size[1] / H)


def images_to_tensor(images: np.ndarray, out: np.ndarray | None = None) -> np.ndarray:
    """(F, h, w, 3) uint8 RGB at network size -> (F, 3, h, w) float32 in [0, 1], into ``out``
    (a C-contiguous (F, 3, h, w) float32 array) when given."""
    if out is None:
        out = np.ascontiguousarray(images.transpose(0, 3, 1, 2), dtype=np.float32)
    else:
        out[...] = images.transpose(0, 3, 1, 2)
    np.divide(out, 255.0, out=out)  # in place: the same values as out / 255.0
    return out


def scale_boxes(boxes: np.ndarray, sx: float, sy: float) -> np.ndarray:
    """Scale (M, 4) ``[x0, y0, x1, y1]`` pixel boxes by (sx, sy)."""
    out = np.asarray(boxes, dtype=np.float32).reshape(-1, 4).copy()
    out[:, [0, 2]] *= sx
    out[:, [1, 3]] *= sy
    return out


def class_maps(
    boxes: np.ndarray, labels: np.ndarray, scores: np.ndarray | None, shape: tuple[int, int],
    num_classes: int,
) -> np.ndarray:
    """PointPainting channels: one map per class, 1 (or the box score) inside its 2D boxes.

    boxes: (M, 4) pixels of a frame of ``shape`` = (h, w); labels: (M,) class ids.
    A pixel belongs to a box when its centre (u + 0.5, v + 0.5) lies inside it; where boxes
    of one class overlap, the higher score wins. Returns (num_classes, h, w) float32.
    """
    h, w = shape
    out = np.zeros((num_classes, h, w), dtype=np.float32)
    if scores is None:
        scores = np.ones(len(boxes), dtype=np.float32)
    for (x0, y0, x1, y1), lab, s in zip(np.asarray(boxes, dtype=np.float64), labels, scores):
        u0, u1 = int(np.ceil(x0 - 0.5)), int(np.ceil(x1 - 0.5))
        v0, v1 = int(np.ceil(y0 - 0.5)), int(np.ceil(y1 - 0.5))
        u0, v0 = max(u0, 0), max(v0, 0)
        u1, v1 = min(u1, w), min(v1, h)
        if u1 > u0 and v1 > v0:
            region = out[int(lab), v0:v1, u0:u1]
            np.maximum(region, np.float32(s), out=region)
    return out


def stack_class_maps(
    boxes: Sequence[np.ndarray | None], labels: Sequence[np.ndarray | None],
    shape: tuple[int, int], num_classes: int,
) -> np.ndarray:
    """(F, num_classes, h, w) float32 class maps for F frames; None boxes give zeros."""
    maps = np.zeros((len(boxes), num_classes, *shape), dtype=np.float32)
    for i, (b, lab) in enumerate(zip(boxes, labels)):
        if b is not None and lab is not None and len(b):
            maps[i] = class_maps(b, lab, None, shape, num_classes)
    return maps
