"""viewer.html of `scatterdet detect` in a real browser (headless chromium, WebGL on
SwiftShader): the 3D view draws, the slider, the class toggles, the table and the selection
agree with detections.json, and the page logs no error.

The scene is generated, the model is the shipped bundle (whatever it detects: the counts
are compared with its own detections.json).
"""

from __future__ import annotations

import json

import numpy as np
import pytest

import sdk.cli
from tests.conftest import missing_prerequisite

SCENE_SEED = 7
SCENE_FRAMES = 10
SCENE_SIZE = (320, 240)
MESH_THRESHOLD = 0.15  # detections kept (and reconstructed) by the detect run


@pytest.fixture(scope="module")
def detected(tmp_path_factory):
    """`scatterdet detect --meshes` on a generated scene: (output folder, detections.json)."""
    from synth.generate import generate_scene

    root = tmp_path_factory.mktemp("viewer_detect")
    generate_scene(SCENE_SEED, frames=SCENE_FRAMES, size=SCENE_SIZE).write(root / "scene",
                                                                           "synth_viewer")
    rc = sdk.cli.main(["detect", str(root / "scene"), "--out", str(root / "out"), "--meshes",
                       "--score-threshold", str(MESH_THRESHOLD)])
    assert rc == 0
    return root / "out", json.loads((root / "out" / "detections.json").read_text())


def detections_of(detected, at_least: int = 1) -> list[dict]:
    """detections.json's detections; fewer than at_least is a missing prerequisite (a skip
    here, a failure in CI: the scene and the shipped bundle are fixed, so a change to either
    that leaves the page too little to show must not pass unnoticed)."""
    detections = detected[1]["detections"]
    if len(detections) < at_least:
        missing_prerequisite(f"the shipped bundle finds {len(detections)} objects in this scene,"
                             f" fewer than the {at_least} the test needs")
    return detections


def shown_count(detections, threshold, hidden=()):
    return sum(d["score"] >= threshold and d["label"] not in hidden for d in detections)


def drawn(page) -> int:
    return int(page.get_attribute("#view3d", "data-drawn-boxes"))


def visible_rows(page) -> list[dict]:
    return page.eval_on_selector_all(
        "#table tbody tr:not([hidden])",
        "rows => rows.map(r => ({label: r.dataset.label, index: Number(r.dataset.detection),"
        " score: Number(r.cells[2].textContent)}))")


def set_threshold(page, value: float) -> None:
    page.fill("#threshold", f"{value:.2f}")


@pytest.fixture(scope="module")
def opened(detected, new_browser_page):
    """viewer.html, opened once for this module's tests."""
    out, _ = detected
    viewer = new_browser_page()
    viewer.page.goto((out / "viewer.html").as_uri())
    viewer.page.wait_for_selector("body[data-ready='true']", timeout=30_000)
    try:
        yield viewer
    finally:
        viewer.close()


@pytest.fixture
def viewer(opened):
    """The opened page, put back to how it opened: starting threshold, every class on,
    nothing selected, score colours, default sort; no error logged by the test."""
    yield opened
    page = opened.page
    assert opened.errors == []
    page.evaluate("""() => {
      const slider = document.getElementById('threshold');
      slider.value = slider.defaultValue;
      slider.dispatchEvent(new Event('input'));
    }""")
    for box in page.locator("#classes input").all():
        box.check()
    page.uncheck("#plain-color")
    page.check("#show-meshes")


def test_detect_viewer_draws_the_scene_in_webgl(viewer, detected):
    page = viewer.page
    canvas = viewer.canvas_pixels("#view3d canvas")
    assert canvas.shape[0] > 300 and canvas.shape[1] > 500
    assert canvas.reshape(-1, 3).std(axis=0).max() > 5.0, "the WebGL canvas is blank"
    frames = page.locator("#frames canvas")
    assert frames.count() == len(detected[1]["keyframes"])
    strip = viewer.canvas_pixels("#frames canvas >> nth=0")
    assert strip.std() > 5.0, "the first keyframe is not drawn"
    if detected[1]["detections"]:  # the picture shows one selected
        page.click("#table tbody tr:not([hidden]) >> nth=0")
    viewer.save_screenshot("viewer_detect.png")
    if detected[1]["detections"]:
        page.click("#table tbody tr:not([hidden]) >> nth=0")

    before = viewer.canvas_pixels("#view3d canvas")
    page.click("#top-view")
    top = viewer.canvas_pixels("#view3d canvas")
    assert top.std() > 5.0 and np.abs(top.astype(int) - before).mean() > 0.5
    page.check("#plain-color")
    plain = viewer.canvas_pixels("#view3d canvas")
    assert np.abs(plain.astype(int) - top).mean() > 0.05, "plain colour changed no pixel"


def test_detect_viewer_slider_filters_boxes_rows_and_frames(viewer, detected):
    page = viewer.page
    detections = detections_of(detected)
    start = float(page.input_value("#threshold"))
    counts = {}
    for t in (start, 0.0, 0.3, 1.0):
        set_threshold(page, t)
        counts[t] = shown_count(detections, t)
        assert drawn(page) == counts[t], f"boxes drawn at threshold {t}"
        assert len(visible_rows(page)) == counts[t], f"table rows at threshold {t}"
        for n in page.eval_on_selector_all("#frames canvas", "cs => cs.map(c => +c.dataset.boxes)"):
            assert n <= counts[t]
    assert len(set(counts.values())) > 1, "moving the slider changed nothing"
    set_threshold(page, 0.0)  # --meshes: each kept detection has its mesh unless it decoded empty
    meshes = int(page.get_attribute("#view3d", "data-drawn-meshes"))
    assert 0 < meshes <= len(detections)
    page.uncheck("#show-meshes")
    assert int(page.get_attribute("#view3d", "data-drawn-meshes")) == 0


def test_detect_viewer_class_toggle_hides_its_boxes_and_rows(viewer, detected):
    page = viewer.page
    detections = detections_of(detected)
    set_threshold(page, 0.0)
    labels = [d["label"] for d in detections]
    top = max(set(labels), key=labels.count)
    page.uncheck(f"#classes input[name='class-{top}']")
    assert drawn(page) == shown_count(detections, 0.0, hidden={top})
    rows = visible_rows(page)
    assert all(r["label"] != top for r in rows)
    assert len(rows) == len(detections) - labels.count(top)
    page.check(f"#classes input[name='class-{top}']")
    assert drawn(page) == len(detections)


def test_detect_viewer_table_sorts_and_selects(viewer, detected):
    page = viewer.page
    detections_of(detected, 2)
    set_threshold(page, 0.0)
    scores = [r["score"] for r in visible_rows(page)]
    assert scores == sorted(scores, reverse=True)  # highest first, as detections.json
    page.click("#table th[data-key='score']")
    scores = [r["score"] for r in visible_rows(page)]
    assert scores == sorted(scores)
    page.click("#table th[data-key='label']")
    labels = [r["label"] for r in visible_rows(page)]
    assert labels == sorted(labels)

    row = visible_rows(page)[-1]
    page.click(f"#table tbody tr[data-detection='{row['index']}']")
    assert page.get_attribute("body", "data-selected") == str(row["index"])
    assert page.locator("#table tbody tr.selected").count() == 1
    page.click(f"#table tbody tr[data-detection='{row['index']}']")  # again: deselects
    assert page.get_attribute("body", "data-selected") == ""


def test_detect_viewer_click_in_a_frame_or_in_3d_selects_the_box(viewer, detected):
    from sdk.visualize import box_edges, project_segments

    page = viewer.page
    detections = detections_of(detected)
    best = detections[0]
    set_threshold(page, np.floor(best["score"] * 100) / 100)  # the best box, maybe a tie
    shown = {i for i, d in enumerate(detections) if d["score"] >= best["score"] - 0.01}
    # a frame that sees it: click the middle of its longest projected edge, found with the
    # Python projection (so the page's projection is held to sdk.visualize's)
    doc = json.loads(page.text_content("#scatterdet-data"))
    corners = np.asarray(best["corners"])
    edges = box_edges()
    for k, frame in enumerate(doc["result"]["frames"]):
        segs = project_segments(corners[edges[:, 0]], corners[edges[:, 1]],
                                np.asarray(frame["K"]), np.asarray(frame["pose"]))
        inside = [(a, b) for a, b in segs if all(0 <= p[0] < frame["width"] and
                                                 0 <= p[1] < frame["height"] for p in (a, b))]
        if inside:
            break
    else:
        missing_prerequisite("no keyframe sees the best box whole")
    a, b = max(inside, key=lambda s: np.linalg.norm(s[1] - s[0]))
    canvas = page.locator("#frames canvas").nth(k)
    canvas.scroll_into_view_if_needed()
    box = canvas.bounding_box()
    mid = (a + b) / 2 * np.array([box["width"] / frame["width"], box["height"] / frame["height"]])
    canvas.click(position={"x": float(mid[0]), "y": float(mid[1])})
    assert int(page.get_attribute("body", "data-selected")) in shown
    page.click("#reset-view")
    page.evaluate("() => window.scatterdetViewer.state.set({selected: null})")

    x, y = page.evaluate("() => window.scatterdetViewer.view.screenPosition(0)")
    page.locator("#view3d canvas").click(position={"x": x, "y": y})
    assert int(page.get_attribute("body", "data-selected")) in shown
    page.locator("#view3d canvas").click(position={"x": 3, "y": 3})  # nothing there
    assert page.get_attribute("body", "data-selected") == ""


def test_detect_viewer_says_the_scenes_2d_boxes_were_given(viewer, detected):
    assert detected[1]["box_source"] == "given"  # the generated scene has boxes2d
    assert viewer.page.text_content("#box-source") == "2D boxes: given"


def test_viewer_says_where_the_2d_boxes_came_from(new_browser_page, tmp_path):
    import dataclasses

    from sdk.detector import BOX_SOURCES, DetectionResult
    from sdk.viewer import save_viewer

    empty = DetectionResult(detections=(), points=np.zeros((0, 3), np.float32),
                            surface_scores=np.zeros(0, np.float32), keyframes=(), frames=(),
                            skipped=(), timings={}, model={}, used_2d_boxes=False)
    expected = {"given": "2D boxes: given", "bundle": "2D boxes: the bundle's 2D detector",
                "user": "2D boxes: your 2D detector", "none": "2D boxes: none (whole images)"}
    assert set(expected) == set(BOX_SOURCES)
    viewer = new_browser_page()
    try:
        for source, text in expected.items():
            path = save_viewer(dataclasses.replace(empty, box_source=source),
                               tmp_path / f"{source}.html")
            viewer.page.goto(path.as_uri())
            viewer.page.wait_for_selector("body[data-ready='true']", timeout=30_000)
            assert viewer.page.text_content("#box-source") == text
        assert viewer.errors == []
    finally:
        viewer.close()


def test_viewer_of_an_empty_result_and_a_broken_page_say_so(new_browser_page, tmp_path):
    from sdk.detector import DetectionResult
    from sdk.viewer import DATA_SLOT, save_viewer, viewer_template_path

    empty = DetectionResult(detections=(), points=np.zeros((0, 3), np.float32),
                            surface_scores=np.zeros(0, np.float32), keyframes=(), frames=(),
                            skipped=(), timings={}, model={}, used_2d_boxes=False)
    save_viewer(empty, tmp_path / "empty.html")
    broken = viewer_template_path().read_text().replace(DATA_SLOT, '{"format": "nonsense"')
    (tmp_path / "broken.html").write_text(broken)

    viewer = new_browser_page()
    try:
        page = viewer.page
        page.goto((tmp_path / "empty.html").as_uri())
        page.wait_for_selector("body[data-ready='true']", timeout=30_000)
        assert page.get_attribute("#view3d", "data-drawn-boxes") == "0"
        assert page.locator("#empty").is_visible()
        page.click("#top-view")
        page.goto((tmp_path / "broken.html").as_uri())
        page.wait_for_selector("#problem:not([hidden])", timeout=30_000)
        assert "cannot be shown" in page.text_content("#problem")
        assert viewer.errors == []
    finally:
        viewer.close()
