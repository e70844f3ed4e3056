"""POST /detect and the health endpoints against a real uvicorn process (see conftest):
round trips equal to Detector.detect, every bad input with its status and message, and
oversize bodies refused without reading them."""

from __future__ import annotations

import io
import json
import math
import re
import select
import socket
import struct
import zlib
from pathlib import Path

import cv2
import numpy as np
import pytest
import trimesh

from sdk.io import BOX_LINE_WIDTH

PROBLEM = "application/problem+json"
NAN_POSE = [[math.nan] * 4 for _ in range(4)]


def _local_frames(req) -> list[dict]:
    """The frames of a request as Detector.detect takes them, images decoded as the server
    decodes them."""
    frames = []
    for data, cam in zip(req.images, req.cameras):
        bgr = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR)
        frames.append({"image": np.ascontiguousarray(bgr[:, :, ::-1]), "K": cam["K"],
                       "pose": cam["pose"], "boxes2d": cam.get("boxes2d")})
    return frames


def _post(client, req, headers=None, **fields):
    return client.post("/detect", files=req.files(), data=req.data(**fields), headers=headers)


def _assert_same_detections(served: dict, local) -> None:
    want = local.to_dict()
    assert served["model"] == want["model"]
    assert served["keyframes"] == want["keyframes"]
    assert served["used_2d_boxes"] == want["used_2d_boxes"]
    assert [d["label"] for d in served["detections"]] == [d["label"]
                                                           for d in want["detections"]]
    for key, atol in (("score", 1e-5), ("center", 1e-4), ("size", 1e-4), ("yaw", 1e-4),
                      ("corners", 1e-4)):
        np.testing.assert_allclose(np.array([d[key] for d in served["detections"]]),
                                   np.array([d[key] for d in want["detections"]]), rtol=0,
                                   atol=atol, err_msg=key)


# --------------------------------------------------------------------------------------------
# Health, model, metrics


def test_healthz_readyz_report_ready_after_warmup(client):
    assert client.get("/healthz").json() == {"status": "ok"}
    ready = client.get("/readyz")
    assert ready.status_code == 200
    body = ready.json()
    assert body["status"] == "ready" and body["bundle_verified"] and body["warmed_up"]
    assert body["warmup_ms"] > 0


def test_model_endpoint_gives_the_manifest_without_internals(client, service_bundle):
    r = client.get("/v1/model")
    assert r.status_code == 200
    body = r.json()
    assert body["name"] == "scatterdet" and body["version"] == "test-1"
    assert body["classes"][0] == "chair" and len(body["classes"]) == 9
    assert body["image_size"] == [64, 48]
    assert body["glue"]["voxel_size"] == pytest.approx(0.08)
    assert body["metrics"] == {"map25": 0.0}  # strings (paths) dropped
    text = r.text
    for private in (str(service_bundle), "/secret", ".onnx", "sha256", "model_config",
                    "train_config", "stages"):
        assert private not in text


def test_server_process_never_loaded_torch(server):
    maps = Path(f"/proc/{server.pid}/maps").read_text()
    assert "libtorch" not in maps and "torch/lib" not in maps


def test_metrics_count_statuses_time_stages_and_track_in_flight(client, request_of):
    assert _post(client, request_of()).status_code == 200
    client.get("/nowhere")
    text = client.get("/metrics").text
    assert 'scatterdet_http_requests_total{method="POST",route="/detect",status="200"}' in text
    assert 'route="unmatched",status="404"' in text
    for stage in ("parse", "queue", "decode", "image_encoder", "backbone", "total", "encode"):
        assert f'scatterdet_stage_duration_seconds_bucket{{le="+Inf",stage="{stage}"}}' in text
    assert "scatterdet_http_requests_in_flight 1.0" in text  # this very request
    assert "scatterdet_inference_waiting 0.0" in text
    assert 'scatterdet_model_info{name="scatterdet",version="test-1"} 1.0' in text


# --------------------------------------------------------------------------------------------
# Round trips


@pytest.mark.parametrize("fmt", ["png", "jpg"])
def test_generated_scene_round_trips_equal_to_detector_detect(client, request_of, fmt,
                                                              local_detector):
    req = request_of(fmt)
    r = _post(client, req)
    assert r.status_code == 200, r.text
    assert r.headers["content-type"] == "application/json"
    body = r.json()
    local = local_detector.detect(_local_frames(req), seed=0)
    assert len(local.detections) > 0
    _assert_same_detections(body, local)
    assert body["warnings"] == []
    assert "points" not in body
    stages = list(body["timings_ms"])
    assert stages[:3] == ["parse", "queue", "decode"] and "image_encoder" in stages
    assert "Server-Timing" in r.headers or "server-timing" in r.headers
    assert r.headers["x-scatterdet-detections"] == str(len(local.detections))


def _with_orientation(req, orientation: int):
    """The request with each image re-saved as a JPEG whose EXIF orientation is ``orientation``
    (the same compressed pixels whatever the tag)."""
    from dataclasses import replace

    from PIL import Image

    images = []
    for data in req.images:
        exif = Image.Exif()
        exif[0x0112] = orientation
        buf = io.BytesIO()
        with Image.open(io.BytesIO(data)) as im:
            im.convert("RGB").save(buf, format="JPEG", quality=95, exif=exif.tobytes())
        images.append(buf.getvalue())
    return replace(req, images=images, fmt="jpg")


def test_exif_orientation_is_ignored_like_the_scene_reader(client, request_of):
    # phone JPEGs carry an orientation tag; the pixels, K and 2D boxes are those of the stored
    # grid (the tag turned, the boxes would fall outside the 120-wide image and be refused)
    req = request_of("jpg")
    plain = _post(client, _with_orientation(req, 1))
    turned = _post(client, _with_orientation(req, 6))
    assert plain.status_code == 200, plain.text
    assert turned.status_code == 200, turned.text
    assert len(plain.json()["detections"]) > 0
    assert turned.json()["detections"] == plain.json()["detections"]


def test_options_threshold_frames_seed_and_points(client, request_of, local_detector):
    req = request_of()
    r = _post(client, req, score_threshold=0.5, max_frames=4, seed=3, return_points="true")
    assert r.status_code == 200, r.text
    body = r.json()
    local = local_detector.detect(_local_frames(req), score_threshold=0.5, max_frames=4, seed=3)
    _assert_same_detections(body, local)
    assert all(d["score"] >= 0.5 for d in body["detections"])
    assert len(body["keyframes"]) == 4
    points = np.array(body["points"])
    assert points.shape == local.points.shape and points.shape[1] == 3
    np.testing.assert_allclose(points, local.points, rtol=0, atol=1e-4)
    assert len(body["surface_scores"]) == len(points)


def test_whole_image_scattering_without_2d_boxes(client, request_of, local_detector):
    req = request_of()
    r = _post(client, req, use_2d_boxes="false")
    assert r.status_code == 200, r.text
    local = local_detector.detect(_local_frames(req), use_2d_boxes=False)
    assert r.json()["used_2d_boxes"] is False
    _assert_same_detections(r.json(), local)


def test_refine_false_returns_the_head_boxes(client, request_of, local_detector):
    assert local_detector.pipeline.glue.refine is not None  # the bundle refines by default
    req = request_of()
    r = _post(client, req, refine="false")
    assert r.status_code == 200, r.text
    _assert_same_detections(r.json(), local_detector.detect(_local_frames(req), refine=False))
    bad = _post(client, req, refine="maybe")
    assert bad.status_code == 422 and bad.json()["field"] == "refine", bad.text


@pytest.mark.parametrize("bad", ["nan", "null"])
def test_nan_pose_frames_are_skipped_with_a_warning(client, request_of, local_detector, bad):
    req = request_of()
    req.cameras[1]["pose"] = NAN_POSE if bad == "nan" else [[None] * 4 for _ in range(4)]
    req.cameras[4]["pose"][0][3] = math.inf
    r = _post(client, req)
    assert r.status_code == 200, r.text
    body = r.json()
    assert body["warnings"] == ["frame 1.pose holds NaN or inf; frame skipped",
                                "frame 4.pose holds NaN or inf; frame skipped"]
    local = local_detector.detect(_local_frames(req))
    assert list(local.skipped) == body["warnings"]
    _assert_same_detections(body, local)


def test_single_frame_request_is_served(client, request_of, local_detector):
    req = request_of()
    req.images, req.cameras = req.images[:1], req.cameras[:1]
    r = _post(client, req)
    assert r.status_code == 200, r.text
    assert r.json()["keyframes"] == [0]
    _assert_same_detections(r.json(), local_detector.detect(_local_frames(req)))


def test_glb_is_returned_when_accepted_and_holds_the_json_answers_scene(client, request_of):
    """The GLB of a request holds what its JSON answer says: the scattered points, and per
    detection (in order) a wireframe named by its index and label, carrying its label, score
    and box, whose beams sit on the detection's corners."""
    req = request_of()
    r = _post(client, req, headers={"Accept": "model/gltf-binary"})
    assert r.status_code == 200, r.text
    assert r.headers["content-type"] == "model/gltf-binary"
    magic, version, length = struct.unpack("<4sII", r.content[:12])
    assert magic == b"glTF" and version == 2 and length == len(r.content)
    answer = _post(client, req, return_points="true").json()
    detections = answer["detections"]
    assert detections, "nothing to compare: the request detects no object"
    scene = trimesh.load(trimesh.util.wrap_as_stream(r.content), file_type="glb")
    names = [f"box_{i:03d}_{d['label']}" for i, d in enumerate(detections)]
    assert set(scene.geometry) == {"points", *names}
    np.testing.assert_allclose(scene.geometry["points"].vertices, answer["points"], rtol=0,
                               atol=1e-4)  # the JSON's 4 decimals
    for name, d in zip(names, detections):
        beams = scene.geometry[name]
        assert beams.metadata["label"] == d["label"]
        assert beams.metadata["score"] == pytest.approx(d["score"], abs=1e-5)
        np.testing.assert_allclose(beams.metadata["box"], [*d["center"], *d["size"], d["yaw"]],
                                   rtol=0, atol=2e-5)
        # each corner of the box is the centre of 8 beam corners, half a beam away per axis
        gap = np.linalg.norm(np.asarray(d["corners"])[:, None] - beams.vertices[None], axis=2)
        np.testing.assert_allclose(np.sort(gap, axis=1)[:, :8], np.sqrt(3) * BOX_LINE_WIDTH / 2,
                                   rtol=0, atol=1e-4)


def test_accept_that_allows_neither_json_nor_glb_is_406(client, request_of):
    r = _post(client, request_of(), headers={"Accept": "text/html"})
    assert r.status_code == 406
    assert r.headers["content-type"] == PROBLEM


# --------------------------------------------------------------------------------------------
# Bad input: every case answers its status, a problem document, and never reaches the 500
# handler.


def png_header_only(width: int, height: int) -> bytes:
    """A PNG whose header claims width x height, with almost no pixel data."""
    def chunk(tag: bytes, data: bytes) -> bytes:
        crc = zlib.crc32(tag + data) & 0xFFFFFFFF
        return struct.pack(">I", len(data)) + tag + data + struct.pack(">I", crc)

    ihdr = struct.pack(">IIBBBBB", width, height, 8, 2, 0, 0, 0)
    return (b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", ihdr) + chunk(b"IDAT", zlib.compress(b"\0"))
            + chunk(b"IEND", b""))


def _gif() -> bytes:
    from PIL import Image

    buf = io.BytesIO()
    Image.new("RGB", (32, 24), (200, 10, 10)).save(buf, format="GIF")
    return buf.getvalue()


def _box(label="chair", bbox=(10.0, 10.0, 60.0, 50.0)):
    return {"label": label, "bbox": list(bbox), "score": 0.9}


def _mutate(name: str, req, svc) -> dict:
    """Apply bad-input case ``name`` to a fresh request; returns httpx.post kwargs."""
    files, data = None, None
    limits = svc.settings
    encode_image = svc.encode_image
    c = req.cameras
    if name == "truncated_image":
        req.images[2] = req.images[2][: len(req.images[2]) // 2]
    elif name == "truncated_jpeg":
        req.fmt = "jpg"
        req.images = [encode_image(cv2.imdecode(np.frombuffer(b, np.uint8), cv2.IMREAD_COLOR)
                                   [:, :, ::-1], "jpg") for b in req.images]
        req.images[3] = req.images[3][:-200]
    elif name == "not_an_image":
        req.images[1] = b"this is not an image at all"
    elif name == "gif_image":
        req.images[0] = _gif()
    elif name == "empty_image":
        req.images[0] = b""
    elif name == "tiny_image":
        req.images[0] = encode_image(np.zeros((4, 4, 3), np.uint8))
        c[0]["boxes2d"] = []
    elif name == "count_mismatch":
        req.cameras = c[:5]
    elif name == "non_rigid_pose":
        pose = np.array(c[3]["pose"])
        pose[:3, :3] *= 1.5
        c[3]["pose"] = pose.tolist()
    elif name == "reflection_pose":
        pose = np.array(c[2]["pose"])
        pose[:3, 0] *= -1
        c[2]["pose"] = pose.tolist()
    elif name == "pose_not_4x4":
        c[1]["pose"] = np.eye(3).tolist()
    elif name == "camera_beyond_reach":  # 100 km out: the tiny bundle's grid spans 83.9 km
        c[2]["pose"][0][3] = 1e5
    elif name == "focal_beyond_reach":  # a 1e-3 px focal length: rays ~1e5 wide per metre
        c[1]["K"] = [[1e-3, 0.0, 80.0], [0.0, 1e-3, 60.0], [0.0, 0.0, 1.0]]
    elif name == "singular_intrinsics":
        c[0]["K"][0][0] = 0.0
    elif name == "intrinsics_not_a_matrix":
        c[0]["K"] = [[1.0, 2.0, 3.0], [4.0]]
    elif name == "intrinsics_strings":
        c[0]["K"] = "identity"
    elif name == "box_outside_image":
        c[0]["boxes2d"] = [_box(bbox=(10.0, 10.0, 400.0, 100.0))]
    elif name == "unknown_label":
        c[0]["boxes2d"] = [_box(label="giraffe")]
    elif name == "box_label_not_a_string":
        c[0]["boxes2d"] = [_box(label=["chair"])]
    elif name == "boxes_not_a_list":
        c[0]["boxes2d"] = {"label": "chair"}
    elif name == "all_poses_nan":
        for cam in c:
            cam["pose"] = NAN_POSE
    elif name == "missing_pose":
        del c[2]["pose"]
    elif name == "unknown_camera_key":
        c[0]["intrinsics"] = c[0]["K"]
    elif name == "camera_not_an_object":
        c[1] = [1, 2, 3]
    elif name == "missing_cameras":
        data = {}
    elif name == "cameras_not_a_list":
        data = {"cameras": json.dumps({"K": c[0]["K"]})}
    elif name == "invalid_json":
        data = {"cameras": json.dumps(c)[:-5]}
    elif name == "deeply_nested_json":
        data = {"cameras": "[" * 100_000 + "]" * 100_000}
    elif name == "cameras_twice":
        data = {"cameras": [json.dumps(c), json.dumps(c)]}
    elif name == "no_frames":
        files = [("other", ("x.txt", b"x", "text/plain"))]
    elif name == "frames_as_text":
        files = [("cameras", ("cameras.json", json.dumps(c).encode(), "application/json"))]
        data = {"frames": "not a file"}
    elif name == "unknown_form_field":
        data = req.data(colour="blue")
    elif name == "bad_score_threshold":
        data = req.data(score_threshold="1.5")
    elif name == "nan_score_threshold":
        data = req.data(score_threshold="nan")
    elif name == "bad_max_frames":
        data = req.data(max_frames="0")
    elif name == "bad_seed":
        data = req.data(seed="-1")
    elif name == "bad_bool":
        data = req.data(return_points="maybe")
    elif name == "too_many_frames":
        req.images = req.images * 2 + req.images[:1]  # 13 > 12
        req.cameras = req.cameras * 2 + req.cameras[:1]
    elif name == "far_too_many_frames":
        req.images = req.images * 4  # 24: the multipart parser stops at 13 files
        req.cameras = req.cameras * 4
    elif name == "file_too_big":
        req.images[0] = b"\x89PNG\r\n\x1a\n" + b"\0" * (limits["max_file_bytes"] + 1)
    elif name == "image_pixels_from_header":
        req.images[0] = png_header_only(600, 400)
    elif name == "decompression_bomb_header":
        req.images[0] = png_header_only(20_000, 20_000)
    elif name == "total_pixels":
        req.images = [png_header_only(400, 400)] * 10
        req.cameras = c[:1] * 10
    elif name == "boxes_per_frame":
        c[0]["boxes2d"] = [_box()] * 17
    elif name == "boxes_total":
        for cam in c:
            cam["boxes2d"] = [_box()] * 11
    elif name == "cameras_too_big":
        data = {"cameras": json.dumps(c) + " " * limits["max_cameras_bytes"]}
    elif name == "cameras_file_too_big":
        text = (json.dumps(c) + " " * limits["max_cameras_bytes"]).encode()
        files = [*req.files(), ("cameras", ("cameras.json", text, "application/json"))]
        data = {}
    else:
        raise KeyError(name)
    return {"files": req.files() if files is None else files,
            "data": req.data() if data is None else data}


# name: (status, problem members expected, words the detail must hold)
BAD_INPUTS = {
    "truncated_image": (422, {"frame": 2, "field": "image"}, ["frame 2", "decode"]),
    "truncated_jpeg": (422, {"frame": 3, "field": "image"}, ["frame 3", "JPEG"]),
    "not_an_image": (422, {"frame": 1, "field": "image"}, ["frame 1", "JPEG or PNG"]),
    "gif_image": (422, {"frame": 0, "field": "image"}, ["GIF"]),
    "empty_image": (422, {"frame": 0, "field": "image"}, ["empty"]),
    "tiny_image": (422, {"frame": 0, "field": "image"}, ["too small"]),
    "count_mismatch": (422, {"field": "cameras"}, ["5 camera(s)", "6 image(s)"]),
    "non_rigid_pose": (422, {"frame": 3, "field": "pose"}, ["frame 3.pose", "not rigid"]),
    "reflection_pose": (422, {"frame": 2, "field": "pose"}, ["frame 2.pose", "det R"]),
    "pose_not_4x4": (422, {"frame": 1, "field": "pose"}, ["4x4"]),
    "camera_beyond_reach": (422, {"frame": 2, "field": "pose"}, ["frame 2", "voxel grid"]),
    "focal_beyond_reach": (422, {"frame": 1, "field": "pose"}, ["frame 1", "voxel grid"]),
    "singular_intrinsics": (422, {"frame": 0, "field": "K"}, ["frame 0.K", "focal"]),
    "intrinsics_not_a_matrix": (422, {"frame": 0, "field": "K"}, ["frame 0.K", "3x3 or 4x4"]),
    "intrinsics_strings": (422, {"frame": 0, "field": "K"}, ["frame 0.K"]),
    "box_outside_image": (422, {"frame": 0, "field": "boxes2d"},
                          ["frame 0.boxes2d[0]", "outside the 160x120 image"]),
    "unknown_label": (422, {"frame": 0, "field": "boxes2d"}, ["'giraffe'", "not one of"]),
    "box_label_not_a_string": (422, {"frame": 0, "field": "boxes2d"}, ["frame 0.boxes2d"]),
    "boxes_not_a_list": (422, {"frame": 0, "field": "boxes2d"}, ["expected a list"]),
    "all_poses_nan": (422, {"field": "pose"}, ["no valid frame"]),
    "missing_pose": (422, {"frame": 2, "field": "pose"}, ["missing 'pose'"]),
    "unknown_camera_key": (422, {"frame": 0, "field": "intrinsics"}, ["unknown camera key"]),
    "camera_not_an_object": (422, {"frame": 1, "field": "cameras"}, ["frame 1"]),
    "missing_cameras": (422, {"field": "cameras"}, ["missing the 'cameras' part"]),
    "cameras_not_a_list": (422, {"field": "cameras"}, ["JSON list"]),
    "invalid_json": (422, {"field": "cameras"}, ["invalid JSON"]),
    "deeply_nested_json": (422, {"field": "cameras"}, ["cameras"]),
    "cameras_twice": (422, {"field": "cameras"}, ["2 times"]),
    "no_frames": (422, {"field": "other"}, ["unknown form field"]),
    "frames_as_text": (422, {"frame": 0, "field": "image"}, ["must be an image file"]),
    "unknown_form_field": (422, {"field": "colour"}, ["unknown form field", "colour"]),
    "bad_score_threshold": (422, {"field": "score_threshold"}, ["[0, 1]"]),
    "nan_score_threshold": (422, {"field": "score_threshold"}, ["[0, 1]"]),
    "bad_max_frames": (422, {"field": "max_frames"}, ["max_frames"]),
    "bad_seed": (422, {"field": "seed"}, ["seed"]),
    "bad_bool": (422, {"field": "return_points"}, ["true or false"]),
    "too_many_frames": (413, {"limit": "max_frames", "limit_value": 12, "actual": 13},
                        ["max_frames=12"]),
    "far_too_many_frames": (413, {"limit": "max_frames"}, ["max_frames=12"]),
    "file_too_big": (413, {"limit": "max_file_bytes", "frame": 0}, ["frame 0"]),
    "image_pixels_from_header": (413, {"limit": "max_image_pixels", "frame": 0,
                                       "actual": 240_000}, ["600x400"]),
    "decompression_bomb_header": (413, {"limit": "max_image_pixels", "frame": 0}, ["frame 0"]),
    "total_pixels": (413, {"limit": "max_total_pixels", "frame": 9}, ["1600000"]),
    "boxes_per_frame": (413, {"limit": "max_boxes_per_frame", "frame": 0, "actual": 17}, []),
    "boxes_total": (413, {"limit": "max_boxes_total", "actual": 66}, []),
    "cameras_too_big": (413, {"limit": "max_cameras_bytes"}, []),
    "cameras_file_too_big": (413, {"limit": "max_cameras_bytes"}, []),
}


@pytest.mark.parametrize("name", list(BAD_INPUTS))
def test_bad_input_gets_its_status_and_message(client, server, request_of, svc, name):
    status, members, words = BAD_INPUTS[name]
    log_before = len(server.log())
    r = client.post("/detect", **_mutate(name, request_of(), svc))
    assert r.status_code == status, r.text
    assert r.headers["content-type"] == PROBLEM
    body = r.json()
    kind = {413: "limit-exceeded", 422: "invalid-input"}[status]
    assert body["type"] == f"urn:scatterdet:problem:{kind}"
    assert body["status"] == status
    for key, value in members.items():
        assert body.get(key) == value, (key, body)
    for word in words:
        assert word in body["detail"], body["detail"]
    new_log = server.log()[log_before:]
    assert "unhandled error" not in new_log and "Traceback" not in new_log
    assert client.get("/healthz").status_code == 200


def test_cameras_just_inside_the_models_reach_are_served(client, request_of, local_detector):
    """The whole scene moved to 99% of the voxel grid's reach from the world origin: no
    camera's frustum leaves the grid, so the request is served (as Detector.detect serves it)
    rather than refused; 101% is refused, naming the first frame."""
    from runtime.voxelize import COORD_LIMIT

    reach = COORD_LIMIT * local_detector.bundle.glue.voxel_size  # metres
    answers = {}
    for share in (0.99, 1.01):
        req = request_of()
        for cam in req.cameras:
            cam["pose"][0][3] += share * reach
        answers[share] = (req, _post(client, req))
    req, served = answers[0.99]
    assert served.status_code == 200, served.text
    _assert_same_detections(served.json(), local_detector.detect(_local_frames(req)))
    refused = answers[1.01][1]
    assert refused.status_code == 422 and refused.json()["frame"] == 0, refused.text
    assert "voxel grid" in refused.json()["detail"]


def test_non_multipart_body_is_415(client):
    r = client.post("/detect", json={"frames": []})
    assert r.status_code == 415
    assert r.headers["content-type"] == PROBLEM and "multipart/form-data" in r.json()["detail"]


def test_multipart_without_boundary_is_400(client):
    r = client.post("/detect", content=b"--x\r\n\r\n",
                    headers={"Content-Type": "multipart/form-data"})
    assert r.status_code == 400
    assert r.json()["type"] == "urn:scatterdet:problem:malformed-request"


def test_unknown_route_and_wrong_method_are_problems(client):
    assert client.get("/nowhere").status_code == 404
    r = client.get("/detect")
    assert r.status_code == 405 and "POST" in r.headers["allow"]
    assert r.headers["content-type"] == PROBLEM


# --------------------------------------------------------------------------------------------
# Oversize bodies are refused without reading them.


def _read_response(sock: socket.socket, timeout: float = 10.0) -> tuple[int, dict, bytes]:
    sock.settimeout(timeout)
    data = b""
    while b"\r\n\r\n" not in data:
        chunk = sock.recv(65536)
        if not chunk:
            break
        data += chunk
    head, _, body = data.partition(b"\r\n\r\n")
    lines = head.decode("latin-1").split("\r\n")
    status = int(lines[0].split()[1])
    headers = {k.strip().lower(): v.strip() for k, v in
               (line.split(":", 1) for line in lines[1:] if ":" in line)}
    length = int(headers.get("content-length", "0"))
    while len(body) < length:
        chunk = sock.recv(65536)
        if not chunk:
            break
        body += chunk
    return status, headers, body


def _closed(sock: socket.socket, timeout: float = 5.0) -> bool:
    sock.settimeout(timeout)
    try:
        return sock.recv(1) == b""
    except ConnectionResetError:
        return True
    except TimeoutError:
        return False


_PART_HEAD = (b"--b\r\nContent-Disposition: form-data; name=\"frames\"; filename=\"0.png\"\r\n"
              b"Content-Type: image/png\r\n\r\n")


def test_oversize_content_length_is_refused_before_the_body_is_sent(server):
    declared = 1 << 30  # 1 GiB declared, 16 KiB sent
    head = (f"POST /detect HTTP/1.1\r\nHost: 127.0.0.1\r\n"
            f"Content-Type: multipart/form-data; boundary=b\r\n"
            f"Content-Length: {declared}\r\n\r\n").encode()
    with socket.create_connection(("127.0.0.1", server.port), timeout=10) as sock:
        sock.sendall(head + _PART_HEAD + b"\0" * 16384)
        # answered (within the socket's timeout) and closed with 1 GiB - 16 KiB still unsent:
        # the server did not wait for the body
        status, headers, body = _read_response(sock)
        assert _closed(sock)
    assert status == 413 and headers["connection"] == "close"
    problem = json.loads(body)
    assert problem["limit"] == "max_body_bytes"
    assert problem["limit_value"] == server.settings["max_body_bytes"]
    assert problem["actual"] == declared


def test_oversize_content_length_with_expect_continue_never_gets_100(server):
    head = (f"POST /detect HTTP/1.1\r\nHost: 127.0.0.1\r\nExpect: 100-continue\r\n"
            f"Content-Type: multipart/form-data; boundary=b\r\n"
            f"Content-Length: {1 << 30}\r\n\r\n").encode()
    with socket.create_connection(("127.0.0.1", server.port), timeout=10) as sock:
        sock.sendall(head)
        status, _, _ = _read_response(sock)
    assert status == 413


def test_chunked_body_is_cut_once_it_crosses_the_limit(server):
    limit = server.settings["max_body_bytes"]
    head = (b"POST /detect HTTP/1.1\r\nHost: 127.0.0.1\r\n"
            b"Content-Type: multipart/form-data; boundary=b\r\n"
            b"Transfer-Encoding: chunked\r\n\r\n")
    chunk = b"\0" * 65536
    sent = 0
    with socket.create_connection(("127.0.0.1", server.port), timeout=10) as sock:
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_SNDBUF, 65536)  # little queued on our side
        sock.sendall(head + f"{len(_PART_HEAD):x}\r\n".encode() + _PART_HEAD + b"\r\n")
        while sent < 16 * limit:  # the generator would go on to 128 MiB
            readable, _, _ = select.select([sock], [], [], 0.0)
            if readable:
                break
            try:
                sock.sendall(f"{len(chunk):x}\r\n".encode() + chunk + b"\r\n")
            except (BrokenPipeError, ConnectionResetError):
                break
            sent += len(chunk)
        status, headers, body = _read_response(sock)
    assert status == 413, body
    assert json.loads(body)["limit"] == "max_body_bytes"
    assert headers["connection"] == "close"
    # the server stopped reading where the body crossed the limit (one socket read past it)
    read = int(re.search(r"read (\d+) bytes", json.loads(body)["detail"]).group(1))
    assert limit < read <= limit + 1024 * 1024, read
    # ... and answered while we were still streaming (what we got into the socket beyond the
    # limit is what the kernel buffers took, autotuned up to tcp_rmem's maximum)
    assert limit - 65536 <= sent < 16 * limit, sent
