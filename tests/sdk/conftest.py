"""Fixtures of the batch tests: a folder of small generated scenes with one corrupted scene
in it, built once per session, and the reference detections of its good scenes."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

BATCH_GOOD = 4  # good scenes in the batch folder
BATCH_BAD = "scene_broken_image"  # its first colour frame is not an image
BATCH_FRAMES = 6
BATCH_SIZE = (160, 120)  # (width, height): the shipped bundle's network size


@pytest.fixture(scope="session")
def batch_scenes(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A folder of BATCH_GOOD generated scenes (scene_00 ...) and BATCH_BAD, whose first colour
    frame holds bytes that are no JPEG."""
    from synth.generate import generate_scene

    root = tmp_path_factory.mktemp("batch_scenes")
    for i in range(BATCH_GOOD):
        generate_scene(100 + i, frames=BATCH_FRAMES, size=BATCH_SIZE).write(root / f"scene_{i:02d}",
                                                                            f"scene_{i:02d}")
    bad = generate_scene(200, frames=BATCH_FRAMES, size=BATCH_SIZE).write(root / BATCH_BAD,
                                                                          BATCH_BAD)
    first = sorted((bad / "color").iterdir(), key=lambda p: int(p.stem))[0]
    first.write_bytes(b"not a jpeg")
    return root


@pytest.fixture(scope="session")
def batch_reference(batch_scenes: Path) -> dict[str, list[dict]]:
    """scene id -> ``Detector.detect``'s detections (as in detections.json) of each good scene,
    with the shipped bundle and one thread, like the batch workers."""
    from sdk.detector import Detector
    from sdk.io import result_json

    detector = Detector(threads=1)
    return {f"scene_{i:02d}": json.loads(result_json(detector.detect(
        batch_scenes / f"scene_{i:02d}")))["detections"] for i in range(BATCH_GOOD)}


@pytest.fixture(scope="session")
def same_detections():
    """assert_same_detections(got, want) over two detections.json "detections" lists."""
    return assert_same_detections


def assert_same_detections(got: list[dict], want: list[dict]) -> None:
    """Equal labels in equal order; scores and boxes equal up to the JSON's 5 decimals."""
    import numpy as np

    assert len(got) == len(want)

    assert [d["label"] for d in got] == [d["label"] for d in want]
    for key in ("score", "center", "size", "yaw"):
        np.testing.assert_allclose([d[key] for d in got], [d[key] for d in want], rtol=0,
                                   atol=2e-5, err_msg=key)
