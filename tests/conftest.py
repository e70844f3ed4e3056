"""Fixtures shared across the test packages: one tiny random-weight bundle and one small
generated scene, each built once per session (an export takes ~15 s of the dynamo exporter).

Tests may use torch to BUILD the bundle; what the sdk / service tests then exercise runs on
onnxruntime alone."""

from __future__ import annotations

import os
from pathlib import Path

import pytest

SCENE_SIZE = (160, 120)  # (width, height) of the small generated scene


SMALL = dict(image_size=(64, 48), min_spacing=0.08, max_points=400, voxel_size=0.08,
             num_proposals=32, vote_nsample=8)
"""The small model config of the tests (64x48 network images), as ModelConfig keywords."""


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


def export_tiny_bundle(out: Path, cfg=None) -> Path:
    """Export a random-weight model (:func:`make_model` of ``cfg``) as a bundle in ``out``;
    its metrics hold a fake path, which the service must never reveal."""
    from export.bundle import export_bundle

    export_bundle(make_model(cfg), out, train_config={"steps": 0, "note": "random init"},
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


def _no_browser(reason: str):
    # CI must run the browser tests (scripts/setup.sh installs both); elsewhere they may skip
    if os.environ.get("CI"):
        pytest.fail(f"browser tests cannot run in CI: {reason}")
    pytest.skip(reason)


@pytest.fixture(scope="session")
def chromium(tmp_path_factory: pytest.TempPathFactory):
    """A headless chromium (a Playwright BrowserContext on a fresh profile) with WebGL on
    SwiftShader. Skipped where chromium or the playwright package is missing (failed in CI)."""
    try:
        from playwright.sync_api import sync_playwright
    except ImportError:
        _no_browser("the python package playwright is not installed (scripts/setup.sh)")
    if not CHROMIUM.exists():
        _no_browser(f"{CHROMIUM} is missing (apt-get install chromium; scripts/setup.sh)")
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
