"""Fixtures shared across the test packages: one tiny random-weight bundle and one small
generated scene, each built once per session (an export takes ~15 s of the dynamo exporter).

Tests may use torch to BUILD the bundle; what the sdk / service tests then exercise runs on
onnxruntime alone."""

from __future__ import annotations

import os
from datetime import timedelta
from pathlib import Path
from typing import NoReturn

import pytest
from hypothesis import HealthCheck, settings

SCENE_SIZE = (160, 120)  # (width, height) of the small generated scene

settings.register_profile("property", max_examples=1000, derandomize=True, database=None,
                          deadline=timedelta(seconds=5),
                          suppress_health_check=[HealthCheck.too_slow])
"""The property tests' settings (``@settings(settings.get_profile("property"))``): 1,000
examples, fixed so that CI is deterministic, none remembered between runs; the deadline only
flags an example far too slow (a hang is a watchdog's to stop). Registered, never loaded: the
other users of hypothesis (schemathesis) keep their own."""


SMALL = dict(image_size=(64, 48), min_spacing=0.08, max_points=400, voxel_size=0.08,
             num_proposals=32, vote_nsample=8, visibility=0.2)
"""The small model config of the tests (64x48 network images), as ModelConfig keywords; with
the shipped bundle's occlusion test, so that the point stage takes the glue's view mask."""


def make_model(cfg=None, seed: int = 0):
    """A randomly initialised model (default: the SMALL config) in eval mode, with non-trivial
    BatchNorm statistics and a proposal head whose outputs vary between proposals."""
    import torch

    from train.config import ModelConfig
    from train.model import ScatterDet

    cfg = cfg if cfg is not None else ModelConfig(**SMALL)
    torch.manual_seed(seed)
    model = ScatterDet(cfg)
    gen = torch.Generator().manual_seed(seed + 1)
    with torch.no_grad():
        for m in model.modules():
            if isinstance(m, (torch.nn.BatchNorm1d, torch.nn.BatchNorm2d)):
                m.running_mean.normal_(0.0, 0.1, generator=gen)
                m.running_var.uniform_(0.5, 1.5, generator=gen)
                m.weight.uniform_(0.8, 1.2, generator=gen)
                m.bias.normal_(0.0, 0.1, generator=gen)
        # spread the head's outputs so that labels, scores and boxes differ between proposals
        for m in model.proposal.modules():
            if isinstance(m, torch.nn.Linear):
                m.weight.mul_(3.0)
    return model.eval()


@pytest.fixture(scope="session")
def model_factory():
    """make_model(cfg=None, seed=0): a randomly initialised model in eval mode."""
    return make_model


TINY_SWEEP = {"neighbours": 2, "hypotheses": 8, "scale_range": [0.7, 1.4], "fuse": "local",
              "fuse_sigma": 3, "propagate": 0.5}
"""The plane sweep the tiny bundle carries (the shipped bundle's kind of setting), so that
every SDK and service test runs through it."""


def export_tiny_bundle(out: Path, cfg=None) -> Path:
    """Export a random-weight model (:func:`make_model` of ``cfg``) as a bundle in ``out``,
    its run's config with the plane sweep :data:`TINY_SWEEP`; its metrics hold a fake path,
    which the service must never reveal."""
    from export.bundle import export_bundle

    export_bundle(make_model(cfg), out, train_config={"steps": 0, "note": "random init",
                                                      "multiview_depth": TINY_SWEEP},
                  data_info={"data": "synthetic", "root": str(out / "data")},
                  metrics={"map25": 0.0, "note": "/secret/path"}, model_version="test-1")
    return out


@pytest.fixture(scope="session")
def tiny_bundle(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A random-weight bundle directory of the SMALL config (:func:`export_tiny_bundle`)."""
    return export_tiny_bundle(tmp_path_factory.mktemp("tiny_bundle"))


@pytest.fixture(scope="session")
def tiny_scene_dir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A generated scene directory: 6 frames of 160x120 with depth, 2D boxes, ground truth."""
    from synth.generate import generate_scene

    root = tmp_path_factory.mktemp("tiny_scene") / "synth_test"
    generate_scene(3, frames=6, size=SCENE_SIZE).write(root, "synth_test")
    return root


# --------------------------------------------------------------------------------------------
# A 2D detector of the user's own: a tiny torchvision-style ONNX graph

CHAIR_BOX = (40.0, 30.0, 120.0, 90.0)
"""The one box (x0, y0, x1, y1 image pixels) the chair detector finds in every image."""
CHAIR_COCO_ID = 62  # COCO's 1-based category id of "chair", as torchvision labels it
CHAIR_SCORE = 0.9


def write_chair_detector2d(path: Path) -> Path:
    """An ONNX detector in torchvision's layout (image (1, 3, H, W) in; boxes (1, 4),
    labels (1,), scores (1,) out) that finds :data:`CHAIR_BOX`, label 62 ("chair" in COCO),
    score 0.9, in any image (the input's mean times 0 is added, so the input is used)."""
    import numpy as np
    import onnx
    from onnx import TensorProto, helper, numpy_helper

    nodes = [helper.make_node("ReduceMean", ["images"], ["mean"], axes=[1, 2, 3], keepdims=0),
             helper.make_node("Mul", ["mean", "zero"], ["nil"]),
             helper.make_node("Add", ["box", "nil"], ["boxes"]),
             helper.make_node("Identity", ["label"], ["labels"]),
             helper.make_node("Identity", ["score"], ["scores"])]
    graph = helper.make_graph(
        nodes, "chair_detector",
        [helper.make_tensor_value_info("images", TensorProto.FLOAT, [1, 3, "h", "w"])],
        [helper.make_tensor_value_info("boxes", TensorProto.FLOAT, ["n", 4]),
         helper.make_tensor_value_info("labels", TensorProto.INT64, ["n"]),
         helper.make_tensor_value_info("scores", TensorProto.FLOAT, ["n"])],
        initializer=[numpy_helper.from_array(np.zeros((), np.float32), "zero"),
                     numpy_helper.from_array(np.array([CHAIR_BOX], np.float32), "box"),
                     numpy_helper.from_array(np.array([CHAIR_COCO_ID], np.int64), "label"),
                     numpy_helper.from_array(np.array([CHAIR_SCORE], np.float32), "score")])
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 17)])
    model.ir_version = 8
    onnx.checker.check_model(model)
    onnx.save(model, str(path))
    return path


@pytest.fixture(scope="session")
def chair_detector2d(tmp_path_factory: pytest.TempPathFactory):
    """:func:`write_chair_detector2d`'s ONNX file (``path``) and what it finds in any image:
    ``label`` (ours), ``bbox`` (image pixels) and ``score``."""
    from types import SimpleNamespace

    path = write_chair_detector2d(tmp_path_factory.mktemp("detector2d") / "chairs.onnx")
    return SimpleNamespace(path=path, label="chair", bbox=CHAIR_BOX, score=CHAIR_SCORE)


@pytest.fixture(scope="session")
def scene_without_boxes2d(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A generated scene directory of 4 frames of 160x120 (the shipped bundle's size) with no
    boxes2d files."""
    import dataclasses

    from runtime.scene import write_scene
    from synth.generate import generate_scene

    scene = generate_scene(7, frames=4, size=SCENE_SIZE)
    frames = [dataclasses.replace(f, boxes2d=None) for f in scene.frames]
    root = tmp_path_factory.mktemp("no_boxes") / "no_boxes"
    return write_scene(root, "no_boxes", frames)


# --------------------------------------------------------------------------------------------
# A real browser for the viewer's tests: Debian's chromium driven by Playwright.

CHROMIUM = Path("/usr/bin/chromium")
CHROMIUM_ARGS = [
    "--headless", "--no-sandbox", "--disable-gpu",
    "--use-angle=swiftshader", "--enable-unsafe-swiftshader",  # WebGL on the CPU
    "--disable-quic", "--no-first-run", "--disable-background-networking",
    "--disable-component-update", "--disable-sync",
]
VIEWPORT = {"width": 1280, "height": 760}
SCREENSHOTS_ENV = "SCATTERDET_SCREENSHOTS"
"""When set, a folder the browser tests save their screenshots in (the README's pictures:
``SCATTERDET_SCREENSHOTS=docs/img pytest tests -k browser``)."""


def missing_prerequisite(reason: str) -> NoReturn:
    """Skip the test for want of ``reason`` (chromium, the built viewer page, a scene the
    shipped model detects enough in); in CI (``CI`` set) fail it instead: CI installs and
    builds everything (scripts/setup.sh), so a test that cannot run there is a defect."""
    if os.environ.get("CI"):
        pytest.fail(f"cannot run in CI: {reason}")
    pytest.skip(reason)


@pytest.fixture(scope="session")
def chromium(tmp_path_factory: pytest.TempPathFactory):
    """A headless chromium (a Playwright BrowserContext on a fresh profile) with WebGL on
    SwiftShader. Skipped where chromium or the playwright package is missing (failed in CI)."""
    try:
        from playwright.sync_api import sync_playwright
    except ImportError:
        missing_prerequisite("the python package playwright is not installed (scripts/setup.sh)")
    if not CHROMIUM.exists():
        missing_prerequisite(f"{CHROMIUM} is missing (apt-get install chromium; scripts/setup.sh)")
    profile = tmp_path_factory.mktemp("chromium-profile")
    with sync_playwright() as pw:
        context = pw.chromium.launch_persistent_context(
            str(profile), executable_path=str(CHROMIUM), headless=True, args=CHROMIUM_ARGS,
            viewport=VIEWPORT)
        try:
            yield context
        finally:
            context.close()


class BrowserPage:
    """A page of the chromium fixture with every console error and uncaught exception kept
    (``errors``) and the page's canvases readable as pixels."""

    def __init__(self, context) -> None:
        self.page = context.new_page()
        self.errors: list[str] = []
        self.page.on("console", lambda m: self.errors.append(f"console.{m.type}: {m.text}")
                     if m.type == "error" else None)
        self.page.on("pageerror", lambda e: self.errors.append(f"uncaught: {e}"))

    def canvas_pixels(self, selector: str):
        """(H, W, 3) uint8 RGB of a canvas element as drawn (its toDataURL)."""
        import base64

        import cv2
        import numpy as np

        url = self.page.eval_on_selector(selector, "c => c.toDataURL('image/png')")
        data = base64.b64decode(url.split(",", 1)[1])
        img = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR)
        return img[:, :, ::-1]

    def save_screenshot(self, name: str, width: int = 960) -> None:
        """The page's screenshot as ``$SCATTERDET_SCREENSHOTS/<name>`` (``width`` pixels
        wide, a small PNG), when that variable is set."""
        folder = os.environ.get(SCREENSHOTS_ENV)
        if not folder:
            return
        import cv2
        import numpy as np

        png = self.page.screenshot(type="png")
        img = cv2.imdecode(np.frombuffer(png, np.uint8), cv2.IMREAD_COLOR)
        h = round(img.shape[0] * width / img.shape[1])
        small = cv2.resize(img, (width, h), interpolation=cv2.INTER_AREA)
        Path(folder).mkdir(parents=True, exist_ok=True)
        cv2.imwrite(str(Path(folder) / name), small, [cv2.IMWRITE_PNG_COMPRESSION, 9])

    def close(self) -> None:
        self.page.close()


@pytest.fixture(scope="session")
def new_browser_page(chromium):
    """new_browser_page(): a fresh BrowserPage of the chromium fixture (close it after)."""
    return lambda: BrowserPage(chromium)
