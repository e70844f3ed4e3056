"""The classic style is frozen: existing datasets and every published figure depend on it.

The digests below were computed from ``generate_scene`` before the broad style existed. They
cover the images (uint8), the depth as written (uint16 millimetres), the instance masks, the
2D boxes (as written, 2 decimals), the 3D boxes (6 decimals), poses and intrinsics (9
decimals) and the surface samples (0.01 mm): any change to what the classic style draws or
renders changes them. (Computed on x86_64 with Embree; a different Embree build could in
principle move a pixel across a rounding edge -- then recompute them from the commit that
introduced this file, never from a changed generator.)
"""

from __future__ import annotations

import hashlib
import json

import numpy as np
import pytest

from synth.generate import generate_scene

CLASSIC_DIGESTS = {
    (5, 3, (80, 60), 1000): "613d41698fa4f34cd02b6560938008648f3bccb920ab623d1f6a6f6a3cfaff69",
    (12, 2, (64, 48), 500): "bae35694603301d41525e12b3b7a619b3bfea6ca086c4b8f543144292b7c4006",
}


def scene_digest(scene) -> str:
    """sha256 over what a written scene holds, rounded as the writer rounds it."""
    h = hashlib.sha256()
    for f in scene.frames:
        h.update(np.ascontiguousarray(f.image).tobytes())
        h.update(np.round(f.depth.astype(np.float64) * 1000).astype(np.uint16).tobytes())
        h.update(np.round(f.pose, 9).tobytes())
        h.update(np.round(f.K, 9).tobytes())
        boxes = [[b.label, [round(v, 2) for v in b.bbox]] for b in f.boxes2d]
        h.update(json.dumps(boxes).encode())
    h.update(np.ascontiguousarray(scene.instance_masks).tobytes())
    objects = [
        [o.id, o.label, [round(v, 6) for v in (*o.center, *o.size, o.yaw)]]
        for o in scene.annotations
    ]
    h.update(json.dumps(objects).encode())
    h.update(np.round(scene.scene_points.astype(np.float64), 5).tobytes())
    return h.hexdigest()


@pytest.mark.parametrize("args", sorted(CLASSIC_DIGESTS))
def test_classic_scene_is_bit_for_bit_what_it_was(args):
    seed, frames, size, points = args
    scene = generate_scene(seed, frames=frames, size=size, scene_points=points)
    assert scene.style == "classic" and scene.clutter == ()
    assert scene_digest(scene) == CLASSIC_DIGESTS[args]


def test_the_default_style_is_classic():
    a = generate_scene(5, frames=1, size=(48, 36), scene_points=10)
    b = generate_scene(5, frames=1, size=(48, 36), scene_points=10, style="classic")
    assert scene_digest(a) == scene_digest(b)
    c = generate_scene(5, frames=1, size=(48, 36), scene_points=10, style="broad")
    assert scene_digest(c) != scene_digest(a)
