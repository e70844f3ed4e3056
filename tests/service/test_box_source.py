"""Where the 2D boxes of a served detection came from: ``POST /detect`` answers box_source
(and the boxes a 2D detector found), ``/v1/model`` names the server's 2D detector, the
OpenAPI document describes both, and ``scatterdet serve --detector2d`` reaches the detector.

In process (starlette's TestClient) over the shipped bundle (160x120 network images, the
generated scene's size), with a tiny ONNX 2D detector of the user's own (tests/conftest.py).
"""

from __future__ import annotations

import argparse
import json
import os
import warnings

import pytest

from sdk.detector import BOX_SOURCES, default_bundle_path
from sdk.detector2d_choice import detector2d_choice
from service import cli
from service.app import ENV_CONFIG, create_app, create_app_from_env
from service.inference import serving_detector
from service.limits import ServiceSettings


def TestClient(app, **kwargs):  # noqa: N802 - starlette's TestClient, its httpx warning muted
    with warnings.catch_warnings():
        warnings.filterwarnings("ignore", message="Using `httpx` with `starlette.testclient`")
        from fastapi.testclient import TestClient as _TestClient
    return _TestClient(app, **kwargs)


def _client(detector):
    return TestClient(create_app(detector, ServiceSettings(warmup=False)),
                      raise_server_exceptions=False)


@pytest.fixture(scope="module")
def user_detector(chair_detector2d):
    """The server's detector with the chair detector as its 2D detector."""
    return serving_detector(default_bundle_path(), threads=1,
                            detector2d=detector2d_choice(str(chair_detector2d.path)))


@pytest.fixture(scope="module")
def bundle_detector():
    """The server's detector as `scatterdet serve` builds it by default (--detector2d bundle)."""
    return serving_detector(default_bundle_path(), threads=1)


def _without_boxes(req):
    for cam in req.cameras:
        cam.pop("boxes2d", None)
    return req


def _post(client, req, **fields):
    return client.post("/detect", files=req.files(), data=req.data(**fields))


def test_detect_with_the_servers_2d_detector_answers_user_and_its_boxes(user_detector,
                                                                       request_of,
                                                                       chair_detector2d):
    with _client(user_detector) as client:
        r = _post(client, _without_boxes(request_of()))
        assert r.status_code == 200, r.text
        body = r.json()
        assert body["box_source"] == "user" and body["used_2d_boxes"] is True
        assert r.headers["X-ScatterDet-Box-Source"] == "user"
        assert sorted(body["boxes2d"]) == sorted(str(k) for k in body["keyframes"])
        for boxes in body["boxes2d"].values():
            assert boxes == [{"label": chair_detector2d.label,
                              "bbox": list(chair_detector2d.bbox),
                              "score": chair_detector2d.score}]

        # boxes given with the request win over the server's detector
        r = _post(client, request_of())
        assert r.status_code == 200, r.text
        assert r.json()["box_source"] == "given" and "boxes2d" not in r.json()

        # and use_2d_boxes=false scatters whole images
        r = _post(client, _without_boxes(request_of()), use_2d_boxes="false")
        assert r.json()["box_source"] == "none" and "boxes2d" not in r.json()


def test_detect_without_boxes_follows_the_bundles_2d_detector(bundle_detector, request_of):
    source = bundle_detector.detector2d_source
    assert source in ("bundle", "none")  # whichever the shipped bundle has
    with _client(bundle_detector) as client:
        r = _post(client, _without_boxes(request_of()))
        assert r.status_code == 200, r.text
        body = r.json()
        assert body["box_source"] == source
        assert ("boxes2d" in body) == (source == "bundle")
        assert _post(client, request_of()).json()["box_source"] == "given"


def test_detect_with_no_2d_detector_scatters_whole_images(request_of):
    detector = serving_detector(default_bundle_path(), threads=1,
                                detector2d=detector2d_choice("none"))
    with _client(detector) as client:
        body = _post(client, _without_boxes(request_of())).json()
    assert body["box_source"] == "none" and body["used_2d_boxes"] is False
    assert "boxes2d" not in body


def test_model_endpoint_names_the_2d_detector(user_detector, bundle_detector,
                                              chair_detector2d):
    with _client(user_detector) as client:
        r = client.get("/v1/model")
    assert r.status_code == 200
    d2 = r.json()["detector2d"]
    assert d2["source"] == "user"
    assert d2["user"] == json.loads(json.dumps(user_detector.user_detector2d.describe()))
    assert d2["user"]["name"] == chair_detector2d.path.name
    assert str(chair_detector2d.path.parent) not in r.text  # a file name, never the path
    with _client(bundle_detector) as client:
        d2 = client.get("/v1/model").json()["detector2d"]
    assert d2 == {"source": bundle_detector.detector2d_source, "user": None}


def test_openapi_describes_box_source_boxes2d_and_the_models_2d_detector(bundle_detector):
    with _client(bundle_detector) as client:
        schemas = client.get("/openapi.json").json()["components"]["schemas"]
    response = schemas["DetectionResponse"]["properties"]
    assert response["box_source"]["enum"] == list(BOX_SOURCES)
    assert "box_source" in schemas["DetectionResponse"]["required"]
    boxes = response["boxes2d"]["anyOf"][0]["additionalProperties"]["items"]
    assert boxes["$ref"].endswith("/DetectedBox2D")
    assert set(schemas["DetectedBox2D"]["properties"]) == {"label", "bbox", "score"}
    summary = schemas["ModelManifestSummary"]["properties"]["detector2d"]
    assert summary["$ref"].endswith("/Detector2DSummary")
    assert schemas["Detector2DSummary"]["properties"]["source"]["enum"] == [
        "user", "bundle", "none"]


def _serve_args(argv):
    parser = argparse.ArgumentParser(prog="scatterdet")
    sub = parser.add_subparsers(dest="command")
    cli.add_parser(sub)
    return parser.parse_args(["serve", *argv])


def test_serve_flags_reach_the_detector_of_one_worker_and_of_many(chair_detector2d,
                                                                   monkeypatch):
    import uvicorn

    served: dict = {}
    monkeypatch.setattr(uvicorn, "run", lambda app, **kw: served.update(app=app, **kw))
    flags = ["--detector2d", str(chair_detector2d.path), "--detector2d-classes",
             '{"62": "sofa"}', "--detector2d-threshold", "0.5", "--threads", "1"]
    assert cli.run(_serve_args(["--warmup", "false", *flags])) == 0
    detector = served["app"].state.service.detector
    assert detector.detector2d_source == "user"
    assert detector.user_detector2d.score_threshold == 0.5
    assert detector.user_detector2d.label_map == {62: "sofa"}

    monkeypatch.setenv(ENV_CONFIG, "")  # undone after the test: cli.run sets it for workers
    assert cli.run(_serve_args(["--workers", "2", *flags])) == 0
    assert served["app"] == "service.app:create_app_from_env"
    config = json.loads(os.environ[ENV_CONFIG])
    assert config["detector2d"] == {"detector": str(chair_detector2d.path.resolve()),
                                    "classes": {"62": "sofa"}, "threshold": 0.5}
    worker = create_app_from_env().state.service.detector
    assert worker.detector2d_source == "user"
    assert worker.user_detector2d.label_map == {62: "sofa"}


@pytest.mark.parametrize("argv, says", [
    (["--detector2d", "/nowhere/d.onnx"], "--detector2d /nowhere/d.onnx: no such file"),
    (["--detector2d-threshold", "0.5"], "--detector2d-threshold configures a 2D detector"),
])
def test_serve_refuses_bad_detector2d_flags_with_exit_2(argv, says, capsys):
    assert cli.main(["--port", "1", *argv]) == 2
    assert says in capsys.readouterr().err
