"""GET /viewer: the page and its policy over HTTP, and in a real browser (headless chromium)
its upload form round-tripping a generated scene through POST /detect and showing the
service's refusals (422, 413) as their problem text.

The server is a real uvicorn process (conftest's start_server) serving the shipped bundle,
with a small per-image limit so that one upload can cross it.
"""

from __future__ import annotations

import json
import re

import cv2
import numpy as np
import pytest

from sdk.detector import default_bundle_path

SCENE_SEED = 7
SCENE_FRAMES = 8
SCENE_SIZE = (320, 240)
MAX_FILE_BYTES = 200_000
# Chromium reports every non-2xx answer of fetch() as a console error; that one is expected
# where a test provokes a refusal, nothing else is.
REFUSAL = re.compile(r"console\.error: Failed to load resource: the server responded with a "
                     r"status of (413|422)")


@pytest.fixture(scope="module")
def viewer_server(svc, tmp_path_factory):
    log_path = tmp_path_factory.mktemp("viewer_server") / "server.log"
    settings = {**svc.settings, "max_file_bytes": MAX_FILE_BYTES}
    server = svc.start_server(default_bundle_path(), log_path, settings)
    try:
        yield server
    finally:
        svc.stop_server(server)


@pytest.fixture(scope="module")
def upload_files(tmp_path_factory):
    """A generated scene as the files a person would pick: <i>.jpg and cameras.json."""
    from synth.generate import generate_scene

    scene = generate_scene(SCENE_SEED, frames=SCENE_FRAMES, size=SCENE_SIZE, scene_points=0)
    root = tmp_path_factory.mktemp("viewer_upload")
    images = []
    cameras = []
    for i, f in enumerate(scene.frames):
        path = root / f"{i}.jpg"
        cv2.imwrite(str(path), np.ascontiguousarray(f.image[:, :, ::-1]),
                    [cv2.IMWRITE_JPEG_QUALITY, 90])
        images.append(str(path))
        cameras.append({"K": f.K.tolist(), "pose": f.pose.tolist(),
                        "boxes2d": [{"label": b.label, "bbox": [float(v) for v in b.bbox],
                                     "score": float(b.score)} for b in f.boxes2d or ()]})
    (root / "cameras.json").write_text(json.dumps(cameras))
    short = root / "cameras_short.json"  # one camera fewer than frames: 422
    short.write_text(json.dumps(cameras[:-1]))
    noise = np.random.default_rng(0).integers(0, 256, (300, 400, 3), dtype=np.uint8)
    big = root / "noise.png"  # over MAX_FILE_BYTES: 413
    cv2.imwrite(str(big), noise)
    assert big.stat().st_size > MAX_FILE_BYTES
    return {"images": images, "cameras": str(root / "cameras.json"), "short": str(short),
            "big": str(big)}


def test_viewer_page_is_served_self_contained_with_a_policy(viewer_server):
    import httpx

    r = httpx.get(viewer_server.base_url + "/viewer", timeout=30.0)
    assert r.status_code == 200
    assert r.headers["content-type"].startswith("text/html")
    policy = r.headers["content-security-policy"]
    assert "default-src 'none'" in policy and "connect-src 'self'" in policy
    page = r.text
    assert not re.search(r"""<(script|link|img)[^>]+(src|href)=["']?https?:""", page)
    data = re.search(r'<script id="scatterdet-data" type="application/json">(.*?)</script>',
                     page, re.S)
    doc = json.loads(data.group(1))
    assert doc["mode"] == "upload" and doc["classes"][0] == "chair" and "result" not in doc
    schema = httpx.get(viewer_server.base_url + "/openapi.json", timeout=30.0).json()
    assert "/viewer" not in schema["paths"]  # a page, not part of the API


def expect(locator):
    """Playwright's assertion, waiting in its own isolated world: page.wait_for_function
    evaluates its string with eval() in the page, which the viewer's policy (no
    'unsafe-eval') refuses as soon as the condition is not already true at the first look."""
    from playwright.sync_api import expect as playwright_expect

    return playwright_expect(locator)


def open_form(new_browser_page, server):
    viewer = new_browser_page()
    viewer.page.goto(server.base_url + "/viewer")
    viewer.page.wait_for_selector("body[data-ready='form']", timeout=30_000)
    return viewer


def test_viewer_form_round_trips_a_scene_through_detect(viewer_server, upload_files,
                                                       new_browser_page):
    viewer = open_form(new_browser_page, viewer_server)
    page = viewer.page
    try:
        page.set_input_files("#frames-input", upload_files["images"])
        page.set_input_files("#cameras-input", upload_files["cameras"])
        with page.expect_response("**/detect", timeout=60_000) as answer:
            page.click("#detect-button")
        assert answer.value.status == 200
        served = answer.value.json()
        page.wait_for_selector("body[data-ready='true']", timeout=30_000)
        expect(page.locator("#frames canvas[data-boxes]")).to_have_count(
            len(served["keyframes"]), timeout=30_000)
        assert page.locator("#problem").is_hidden()

        detections = served["detections"]
        threshold = float(page.input_value("#threshold"))
        expected = sum(d["score"] >= threshold for d in detections)
        assert int(page.get_attribute("#view3d", "data-drawn-boxes")) == expected
        assert page.locator("#table tbody tr:not([hidden])").count() == expected
        canvas = viewer.canvas_pixels("#view3d canvas")
        assert canvas.reshape(-1, 3).std(axis=0).max() > 5.0, "the WebGL canvas is blank"
        summary = page.text_content("#summary")
        assert f"{len(served['surface_scores'])} points" in summary
        viewer.save_screenshot("viewer_service.png")

        page.fill("#threshold", "0.00")
        assert int(page.get_attribute("#view3d", "data-drawn-boxes")) == len(detections)
        page.fill("#threshold", "1.00")
        assert int(page.get_attribute("#view3d", "data-drawn-boxes")) == sum(
            d["score"] >= 1.0 for d in detections)
        assert viewer.errors == []
    finally:
        viewer.close()


def test_viewer_form_shows_the_services_problem_text(viewer_server, upload_files,
                                                     new_browser_page):
    viewer = open_form(new_browser_page, viewer_server)
    page = viewer.page
    try:
        page.click("#detect-button")  # nothing chosen: said so, nothing sent
        assert "Choose the frames" in page.text_content("#problem")

        page.set_input_files("#frames-input", upload_files["images"])
        page.set_input_files("#cameras-input", upload_files["short"])
        with page.expect_response("**/detect", timeout=60_000) as answer:
            page.click("#detect-button")
        assert answer.value.status == 422
        page.wait_for_selector("#problem:not([hidden])")
        text = page.text_content("#problem")
        assert text.startswith("422 ") and "cameras" in text
        assert page.is_enabled("#detect-button")

        page.set_input_files("#frames-input", [upload_files["big"]])
        page.set_input_files("#cameras-input", upload_files["cameras"])
        with page.expect_response("**/detect", timeout=60_000) as answer:
            page.click("#detect-button")
        assert answer.value.status == 413
        expect(page.locator("#problem")).to_have_text(re.compile(r"^413 "), timeout=30_000)
        assert "max_file_bytes" in page.text_content("#problem")
        assert [e for e in viewer.errors if not REFUSAL.match(e)] == []
    finally:
        viewer.close()
