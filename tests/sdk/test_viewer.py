"""sdk.viewer without a browser: the page's document (detections, points, frames, meshes),
its embedding in the built template, bad input refused with its reason, and what
`scatterdet detect` does with the page (written, or a warning when the page is not built)."""

from __future__ import annotations

import base64
import dataclasses
import json
import re
from types import SimpleNamespace

import cv2
import numpy as np
import pytest

import sdk.cli
from runtime.boxes import box_corners
from runtime.scene import CLASSES, Frame
from sdk.detector import BOX_SOURCES, Detection, DetectionResult
from sdk.viewer import (
    DATA_SLOT,
    VIEWER_FORMAT,
    ViewerNotBuilt,
    page_constants,
    render_page,
    result_payload,
    save_viewer,
    upload_page,
    viewer_template_path,
)
from tests.conftest import missing_prerequisite

TEMPLATE = f"<html><script id='scatterdet-data' type='application/json'>{DATA_SLOT}</script>"


def _detection(label: str, score: float, box) -> Detection:
    box = np.asarray(box, dtype=np.float64)
    return Detection(label=label, class_id=CLASSES.index(label), score=score,
                     center=tuple(box[:3]), size=tuple(box[3:6]), yaw=float(box[6]),
                     corners=box_corners(box[None])[0])


def _frame(i: int) -> Frame:
    K = np.array([[200.0, 0, 160], [0, 200.0, 120], [0, 0, 1]])
    pose = np.eye(4)
    pose[:3, 3] = [0.1 * i, -2.0, 1.2]
    img = np.full((240, 640, 3), 40 * i, np.uint8)
    return Frame(frame_id=10 + i, K=K, pose=pose, image_size=(640, 240), image=img)


def make_result(points=None, meshes=None) -> DetectionResult:
    dets = (_detection("chair", 0.9, [1, 2, 0.4, 0.5, 0.6, 0.8, 0.3]),
            _detection("table", 0.4, [0, 0, 0.4, 1.2, 0.8, 0.75, -1.0]))
    pts = np.random.default_rng(0).normal(size=(50, 3)).astype(np.float32) \
        if points is None else points
    return DetectionResult(
        detections=dets, points=pts, surface_scores=np.linspace(0, 1, len(pts), dtype=np.float32),
        keyframes=(10, 11), frames=(_frame(0), _frame(1)), skipped=("frame 3 skipped",),
        timings={"total": 1.0}, model={"name": "scatterdet", "version": "t"},
        used_2d_boxes=True, meshes=meshes)


def _floats(b64: str) -> np.ndarray:
    return np.frombuffer(base64.b64decode(b64), dtype="<f4")


def embedded(html: str) -> dict:
    m = re.search(r"type='application/json'>(.*?)</script>", html, re.S)
    return json.loads(m.group(1))


def test_payload_holds_detections_points_and_frames():
    result = make_result()
    doc = result_payload(result, title="scene 1")
    assert doc["format"] == VIEWER_FORMAT and doc["mode"] == "result"
    assert doc["classes"] == list(CLASSES) and len(doc["class_colors"]) == len(CLASSES)
    assert len(doc["box_edges"]) == 12 and len(doc["score_colors"]) == 256
    r = doc["result"]
    assert [d["label"] for d in r["detections"]] == ["chair", "table"]
    assert [d["class_id"] for d in r["detections"]] == [0, 1]
    np.testing.assert_allclose(r["detections"][0]["corners"], result.detections[0].corners,
                               atol=1e-5)
    np.testing.assert_array_equal(_floats(r["points"]).reshape(-1, 3), result.points)
    np.testing.assert_array_equal(_floats(r["surface_scores"]), result.surface_scores)
    assert [f["id"] for f in r["frames"]] == [10, 11]
    f = r["frames"][1]
    assert (f["width"], f["height"]) == (640, 240)  # K stays in the full image's pixels
    np.testing.assert_array_equal(f["K"], result.frames[1].K)
    jpeg = base64.b64decode(f["image"].split(",", 1)[1])
    img = cv2.imdecode(np.frombuffer(jpeg, np.uint8), cv2.IMREAD_COLOR)
    assert img.shape == (120, 320, 3)  # scaled to FRAME_WIDTH, aspect kept
    assert r["warnings"] == ["frame 3 skipped"] and r["meshes"] == []


@pytest.mark.parametrize("source", BOX_SOURCES)
def test_payload_says_where_the_2d_boxes_came_from(source):
    doc = result_payload(dataclasses.replace(make_result(), box_source=source))
    assert doc["result"]["box_source"] == source


def test_meshes_are_quantised_to_within_a_step():
    rng = np.random.default_rng(1)
    verts = rng.uniform([0.5, 1.5, 0.0], [1.5, 2.5, 0.8], size=(300, 3))
    faces = rng.integers(0, 300, size=(500, 3))
    doc = result_payload(make_result(meshes={0: SimpleNamespace(vertices=verts, faces=faces)}))
    (m,) = doc["result"]["meshes"]
    assert m["detection"] == 0 and m["index_bytes"] == 2
    levels = np.frombuffer(base64.b64decode(m["vertices"]), "<u2").reshape(-1, 3)
    back = np.asarray(m["origin"]) + levels * np.asarray(m["step"])
    np.testing.assert_allclose(back, verts, rtol=0, atol=0.51 * max(m["step"]))
    np.testing.assert_array_equal(
        np.frombuffer(base64.b64decode(m["faces"]), "<u2").reshape(-1, 3), faces)


@pytest.fixture
def template(tmp_path):
    path = tmp_path / "viewer.html"
    path.write_text(TEMPLATE)
    return path


def test_page_embeds_the_document_once_and_no_string_ends_its_script(template):
    html = render_page(result_payload(make_result(), title="</script><img src=x>&"), template)
    assert html.count("</script>") == 1
    assert embedded(html)["title"] == "</script><img src=x>&"


def test_upload_page_has_constants_and_no_result(template):
    doc = embedded(upload_page(["a", "b"], 0.5, template=template))
    assert doc["mode"] == "upload" and doc["classes"] == ["a", "b"] and doc["threshold"] == 0.5
    assert "result" not in doc


@pytest.mark.parametrize("case, message", [
    ("nan points", "points holds NaN"),
    ("class outside", "outside the 1 classes"),
    ("mesh index", "out of range"),
    ("mesh faces", "indexes a vertex"),
    ("threshold", "threshold must lie in"),
    ("no classes", "at least one class"),
])
def test_bad_input_is_refused_with_its_reason(case, message):
    result = make_result()
    kwargs = {}
    if case == "nan points":
        result = make_result(points=np.full((3, 3), np.nan, np.float32))
    elif case == "class outside":
        kwargs["classes"] = ["chair"]
    elif case == "mesh index":
        result = make_result(meshes={5: SimpleNamespace(vertices=np.zeros((3, 3)),
                                                        faces=[[0, 1, 2]])})
    elif case == "mesh faces":
        result = make_result(meshes={0: SimpleNamespace(vertices=np.zeros((3, 3)),
                                                        faces=[[0, 1, 3]])})
    elif case == "threshold":
        kwargs["threshold"] = 1.5
    elif case == "no classes":
        kwargs["classes"] = []
    with pytest.raises(ValueError, match=message):
        result_payload(result, **kwargs)


def test_missing_or_broken_template_says_how_to_build_it(tmp_path):
    with pytest.raises(ViewerNotBuilt, match="scripts/setup.sh"):
        save_viewer(make_result(), tmp_path / "v.html", template=tmp_path / "none.html")
    (tmp_path / "broken.html").write_text("<html>no slot</html>")
    with pytest.raises(ViewerNotBuilt, match="exactly once"):
        upload_page(template=tmp_path / "broken.html")
    assert not (tmp_path / "v.html").exists()


def test_built_template_has_one_data_slot_and_no_remote_script():
    path = viewer_template_path()
    if not path.is_file():
        missing_prerequisite(f"{path} is not built (scripts/setup.sh builds it)")
    text = path.read_text()
    assert text.count(DATA_SLOT) == 1
    assert not re.search(r"""<(script|link|img)[^>]+(src|href)=["']?https?:""", text)
    assert "Content-Security-Policy" in text


def test_page_constants_match_the_pictures_colours():
    from sdk.visualize import CLASS_COLORS

    doc = page_constants()
    assert doc["class_colors"][3] == list(CLASS_COLORS[3])
    assert doc["score_colors"][0] != doc["score_colors"][255]


def test_detect_writes_viewer_html(tiny_bundle, tiny_scene_dir, tmp_path):
    if not viewer_template_path().is_file():
        missing_prerequisite(f"{viewer_template_path()} is not built (scripts/setup.sh builds it)")
    out = tmp_path / "out"
    rc = sdk.cli.main(["detect", str(tiny_scene_dir), "--out", str(out), "--bundle",
                       str(tiny_bundle), "--score-threshold", "0", "--threads", "1"])
    assert rc == 0
    html = (out / "viewer.html").read_text()
    m = re.search(r'<script id="scatterdet-data" type="application/json">(.*?)</script>', html,
                  re.S)
    doc = json.loads(m.group(1))
    data = json.loads((out / "detections.json").read_text())
    assert [d["score"] for d in doc["result"]["detections"]] == [d["score"]
                                                               for d in data["detections"]]
    assert [f["id"] for f in doc["result"]["frames"]] == data["keyframes"]
    assert doc["title"].startswith("synth_test")


def test_detect_warns_and_writes_the_rest_when_the_viewer_is_not_built(
        tiny_bundle, tiny_scene_dir, tmp_path, monkeypatch, capsys):
    import sdk.viewer

    monkeypatch.setattr(sdk.viewer, "viewer_template_path", lambda: tmp_path / "missing.html")
    out = tmp_path / "out"
    rc = sdk.cli.main(["detect", str(tiny_scene_dir), "--out", str(out), "--bundle",
                       str(tiny_bundle), "--threads", "1"])
    assert rc == 0
    assert "warning: viewer.html not written" in capsys.readouterr().out
    assert (out / "detections.json").is_file() and not (out / "viewer.html").exists()
