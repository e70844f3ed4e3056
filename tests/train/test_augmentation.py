"""Stage 1's photometric augmentation and batch: the look changes, the geometry does not."""

from __future__ import annotations

import numpy as np

from train.data import photometric
from train.trainer import depth_batch

from .test_overfit import _tiny_scene


def _image() -> np.ndarray:
    rng = np.random.default_rng(0)
    base = np.linspace(30, 220, 64, dtype=np.float32)
    img = np.stack([np.tile(base, (48, 1)), np.tile(base[::-1], (48, 1)),
                    np.full((48, 64), 120.0, np.float32)], axis=2)
    return np.clip(img + rng.normal(0, 3, img.shape), 0, 255).astype(np.uint8)


def test_photometric_changes_the_look_keeps_shape_and_is_seeded():
    img = _image()
    a = photometric(img, np.random.default_rng(1))
    b = photometric(img, np.random.default_rng(1))
    assert a.shape == img.shape and a.dtype == np.uint8
    np.testing.assert_array_equal(a, b)  # the rng decides everything
    looks = [photometric(img, np.random.default_rng(s)) for s in range(8)]
    diffs = [np.abs(x.astype(int) - img.astype(int)).mean() for x in looks]
    assert min(diffs) > 0.5  # every draw changes the image
    assert np.std([x.mean() for x in looks]) > 2.0  # brightness varies between draws
    # structure survives: the horizontal gradient of channel 0 keeps its sign
    for x in looks:
        assert x[:, -8:, 0].mean() > x[:, :8, 0].mean()


def test_depth_batch_jitters_images_not_depth():
    scene = _tiny_scene()
    plain = depth_batch([scene], 4, np.random.default_rng(5))
    jittered = depth_batch([scene], 4, np.random.default_rng(5), jitter=True)
    # same frames and mirrors drawn first, so the depth targets agree exactly
    np.testing.assert_array_equal(plain.depth, jittered.depth)
    assert not np.allclose(plain.images, jittered.images)
