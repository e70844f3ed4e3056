"""One definition behind the form's checks and the OpenAPI document (service.contract,
service.openapi): the document publishes the app's limits, labels and reach; its bounds meet
the scene validators at the last bit; and the checks refuse what the document excludes
(labels the model lacks, unknown box keys, huge intrinsics, a view whose skew leaves the
voxel grid), each found by the schemathesis run or needed to make the document exact."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from runtime.reach import ModelReach
from runtime.scene import (
    BOTTOM_ROW_TOLERANCE,
    INTRINSICS_TOLERANCE,
    MAX_INTRINSICS_PX,
    SceneError,
    validate_intrinsics,
    validate_pose,
)
from service.app import create_app
from service.contract import (
    MAX_FRAMES_MAX,
    SEED_MAX,
    DetectContract,
    closed_interval,
)
from service.inputs import ImagePart, check_cameras
from service.limits import ServiceSettings
from service.openapi import detect_request_body
from service.problems import InvalidInput

SIZE = (160, 120)
K = [[200.0, 0.0, 80.0], [0.0, 200.0, 60.0], [0.0, 0.0, 1.0]]
REACH = ModelReach(coordinate_limit_m=1000.0, depth_max_m=8.0)


def _contract(labels=("chair", "table"), reach=REACH, **settings) -> DetectContract:
    return DetectContract(settings=ServiceSettings(**settings), labels=labels, reach=reach)


def _check(cameras, contract=None):
    images = tuple(ImagePart(i, f"{i}.png", b"", SIZE, "PNG") for i in range(len(cameras)))
    return check_cameras(cameras, images, contract or _contract())


def _camera(**changes):
    cam = {"K": [row[:] for row in K], "pose": np.eye(4).tolist(),
           "boxes2d": [{"label": "chair", "bbox": [10.0, 10.0, 50.0, 40.0], "score": 0.5}]}
    cam.update(changes)
    return cam


def _form_schema(contract: DetectContract) -> dict:
    return detect_request_body(contract)["content"]["multipart/form-data"]["schema"]


@pytest.mark.parametrize("centre, tolerance", [(0.0, INTRINSICS_TOLERANCE),
                                               (1.0, INTRINSICS_TOLERANCE),
                                               (1.0, BOTTOM_ROW_TOLERANCE), (1.0, 0.1)])
def test_interval_bounds_are_the_last_doubles_the_test_accepts(centre, tolerance):
    low, high = closed_interval(centre, tolerance)
    assert abs(low - centre) <= tolerance and abs(high - centre) <= tolerance
    assert abs(math.nextafter(low, -math.inf) - centre) > tolerance
    assert abs(math.nextafter(high, math.inf) - centre) > tolerance


def test_published_bounds_of_k_and_the_pose_meet_the_validators():
    props = _form_schema(_contract())["properties"]["cameras"]["items"]["properties"]
    k_rows = props["K"]["anyOf"][0]["prefixItems"]
    one = k_rows[2]["prefixItems"][2]  # K[2][2]
    pose_one = props["pose"]["prefixItems"][3]["prefixItems"][3]  # pose[3][3]
    for bound, nudge in ((one["maximum"], math.inf), (one["minimum"], -math.inf)):
        K_in = [row[:] for row in K]
        K_in[2][2] = bound
        validate_intrinsics(K_in, "K")  # the published bound is accepted ...
        K_in[2][2] = math.nextafter(bound, nudge)
        with pytest.raises(SceneError):  # ... and the next double is not
            validate_intrinsics(K_in, "K")
    for bound, nudge in ((pose_one["maximum"], math.inf), (pose_one["minimum"], -math.inf)):
        pose = np.eye(4)
        pose[3, 3] = bound
        validate_pose(pose, "pose")
        pose[3, 3] = math.nextafter(bound, nudge)
        with pytest.raises(SceneError):
            validate_pose(pose, "pose")


def test_document_publishes_the_apps_limits_labels_and_reach(local_detector):
    settings = ServiceSettings(max_frames=7, max_boxes_per_frame=3, warmup=False)
    doc = create_app(local_detector, settings).openapi()
    body = doc["paths"]["/detect"]["post"]["requestBody"]
    assert body["required"] is True
    form = body["content"]["multipart/form-data"]
    schema = form["schema"]
    assert schema["required"] == ["frames", "cameras"] and schema["additionalProperties"] is False
    props = schema["properties"]
    assert props["frames"]["minItems"] == 1 and props["frames"]["maxItems"] == 7
    assert props["cameras"]["minItems"] == 1 and props["cameras"]["maxItems"] == 7
    assert form["encoding"]["frames"]["contentType"] == "image/jpeg, image/png"
    camera = props["cameras"]["items"]["properties"]
    boxes = camera["boxes2d"]["anyOf"][0]
    assert boxes["maxItems"] == 3
    assert boxes["items"]["properties"]["label"]["enum"] == list(local_detector.classes)
    assert (props["score_threshold"]["minimum"], props["score_threshold"]["maximum"]) == (0, 1)
    assert props["seed"]["maximum"] == SEED_MAX and props["max_frames"]["maximum"] == \
        MAX_FRAMES_MAX
    assert props["meshes"]["enum"] == [False]  # the tiny bundle has no reconstruction branch
    reach = ModelReach.of(local_detector)
    translation = camera["pose"]["prefixItems"][0]["prefixItems"][3]
    assert translation["maximum"] == reach.coordinate_limit_m
    assert camera["K"]["anyOf"][0]["prefixItems"][0]["prefixItems"][0] == {
        "type": "number", "exclusiveMinimum": 0, "maximum": MAX_INTRINSICS_PX}


def test_every_error_answer_is_a_documented_problem_document(local_detector):
    doc = create_app(local_detector, ServiceSettings(warmup=False)).openapi()
    detect = doc["paths"]["/detect"]["post"]["responses"]
    assert {"400", "406", "413", "415", "422", "500", "503", "504"} <= set(detect)
    for path, item in doc["paths"].items():
        for op in item.values():
            for code, response in op["responses"].items():
                if code[0] in "45" and (path, code) != ("/readyz", "503"):  # readiness body
                    assert list(response["content"]) == ["application/problem+json"], path
    assert detect["503"]["headers"]["Retry-After"]["required"] is True


def test_a_camera_as_the_document_says_passes_the_checks():
    cameras, skipped = _check([_camera(), _camera()])
    assert len(cameras) == 2 and skipped == ()


def test_box_labels_the_model_lacks_are_refused():
    with pytest.raises(InvalidInput, match="'sofa' is not one of the served model's") as err:
        _check([_camera(boxes2d=[{"label": "sofa", "bbox": [1.0, 1.0, 9.0, 9.0]}])])
    assert (err.value.extra["frame"], err.value.extra["field"]) == (0, "boxes2d")


def test_box_keys_outside_the_contract_are_refused():
    box = {"label": "chair", "bbox": [1.0, 1.0, 9.0, 9.0], "colour": "red"}
    with pytest.raises(InvalidInput, match=r"unknown key\(s\) \['colour'\]"):
        _check([_camera(boxes2d=[box])])


@pytest.mark.parametrize("row, col", [(0, 0), (0, 1), (0, 2), (1, 2)])
def test_intrinsics_beyond_the_published_magnitude_are_refused(row, col):
    K_big = [r[:] for r in K]
    K_big[row][col] = math.nextafter(MAX_INTRINSICS_PX, math.inf) * (1 if col != 1 else -1)
    # (found by the schemathesis run: cy = -1.8e308 passed, then overflowed when K was
    # scaled to the network's size and was refused as 'Ks[4]', naming no frame)
    with pytest.raises(InvalidInput, match=r"frame 0\.K: an entry beyond 1e\+12") as err:
        _check([_camera(K=K_big, boxes2d=None)], _contract(reach=None))
    assert err.value.extra["field"] == "K"
    K_big[row][col] = MAX_INTRINSICS_PX
    _check([_camera(K=K_big, boxes2d=None)], _contract(reach=None))


def test_a_skew_that_spreads_the_view_beyond_the_grid_is_refused():
    # found by the schemathesis run: a skew of 3e16 px let rays leave the grid unseen, and the
    # scatter's dedup then failed with a 500
    skewed = [r[:] for r in K]
    skewed[0][1] = 1e6  # x = (u - cx - s y) / fx: rays up to ~1500 wide per metre of depth
    with pytest.raises(InvalidInput, match="beyond the 1000 m the model's voxel grid") as err:
        _check([_camera(), _camera(K=skewed)])
    assert (err.value.extra["frame"], err.value.extra["field"]) == (1, "pose")
    small = [r[:] for r in K]
    small[0][1] = 10.0
    _check([_camera(K=small)])


def test_intrinsics_noise_within_the_tolerance_survives_scaling_to_the_network(local_detector,
                                                                            svc):
    # found by the schemathesis run: K[1][0] = 0.9e-6 passed the check of the 40x30 upload,
    # then grew to 1.4e-6 when K was scaled to the 64x48 network and was refused as 'Ks[0]'
    import cv2
    import httpx

    from tests.service.serving import served

    image = np.full((30, 40, 3), 128, np.uint8)
    image[:, :20] = 40
    ok, png = cv2.imencode(".png", image)
    camera = {"K": [[40.0, 0.0, 20.0], [0.9e-6, 40.0, 15.0], [0.0, 0.0, 1.0]],
              "pose": np.eye(4).tolist()}
    app = create_app(local_detector, ServiceSettings(warmup=False, trim_memory=False))
    with served(app) as url:
        r = httpx.post(url + "/detect", files=[("frames", ("0.png", png.tobytes(), "image/png"))],
                       data={"cameras": json.dumps([camera])}, timeout=60)
    assert r.status_code == 200, r.text
