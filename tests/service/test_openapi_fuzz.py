"""Property-based fuzzing of the app from its own OpenAPI schema (schemathesis, in process
over ASGI, the tiny real bundle behind it): no 500s, and every response conforms to the
schema (status codes, content types, headers, bodies); data outside the schema is refused
with a 4xx. Bounded: a few dozen examples per operation and mode.

(Hypothesis strategies from ``schema[path][method].as_strategy`` inside an ordinary test:
the pytest plugin's lazy ``from_fixture`` loader does not run under this pytest.)
"""

from __future__ import annotations

import time

import pytest
import schemathesis
from hypothesis import HealthCheck, given, settings
from schemathesis import GenerationMode
from schemathesis.config import SchemathesisConfig
from schemathesis.specs.openapi.checks import positive_data_acceptance

from service.app import create_app
from service.limits import ServiceSettings

EXAMPLES = {"POST": 30, "GET": 5}
BUDGET_S = 60.0
# Data outside the schema must be refused with one of these; 413 counts (a request with more
# images than max_frames is refused at the multipart parser, before its other fields).
REJECTIONS = ["400", "404", "405", "406", "413", "415", "422"]


@pytest.fixture(scope="module")
def api_schema(local_detector, svc):
    # warm-up off: the fuzzer should meet a ready service, not 503s
    app = create_app(local_detector, ServiceSettings(**{**svc.settings, "warmup": False}))
    config = SchemathesisConfig.from_dict(
        {"checks": {"negative_data_rejection": {"expected-statuses": REJECTIONS}}})
    return schemathesis.openapi.from_asgi("/openapi.json", app, config=config)


def _operations(schema) -> list[tuple[str, str]]:
    ops = []
    for result in schema.get_all_operations():
        op = result.ok()
        ops.append((op.path, op.method.upper()))
    return sorted(ops)


def test_schema_lists_every_endpoint(api_schema):
    assert _operations(api_schema) == [("/detect", "POST"), ("/healthz", "GET"),
                                       ("/metrics", "GET"), ("/readyz", "GET"),
                                       ("/v1/model", "GET")]


@pytest.mark.parametrize("mode", [GenerationMode.POSITIVE, GenerationMode.NEGATIVE])
def test_api_conforms_to_its_schema_and_never_answers_500(api_schema, mode):
    t0 = time.monotonic()
    statuses: dict[str, set[int]] = {}
    for path, method in _operations(api_schema):
        if mode is GenerationMode.NEGATIVE and method == "GET":
            continue  # no parameters to get wrong
        operation = api_schema[path][method]

        @given(case=operation.as_strategy(generation_mode=mode))
        @settings(max_examples=EXAMPLES[method], deadline=None, derandomize=True,
                  suppress_health_check=list(HealthCheck), database=None)
        def fuzz(case):
            # schema-valid random bytes are not images: refusing them (422) is right, so
            # the check that schema-valid data must be accepted does not apply here
            response = case.call_and_validate(excluded_checks=[positive_data_acceptance])
            assert response.status_code < 500, response.text
            statuses.setdefault(f"{method} {path}", set()).add(response.status_code)

        fuzz()
    assert time.monotonic() - t0 < BUDGET_S
    assert statuses, "nothing was generated"
    print({k: sorted(v) for k, v in statuses.items()})


def _rotation(q) -> list[list[float]]:
    import numpy as np

    w, x, y, z = np.asarray(q, dtype=np.float64) / np.linalg.norm(q)
    return [[1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
            [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
            [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)]]


def _valid_scene_bodies(images: list[bytes], size: tuple[int, int]):
    """Bodies of decodable frames with cameras the validators accept, their numbers drawn
    from usual or extreme but legal ranges (focal lengths, principal points, translations,
    boxes)."""
    from hypothesis import strategies as st

    w, h = size
    finite = {"allow_nan": False, "allow_infinity": False}

    quaternion = st.tuples(*[st.floats(-1, 1, **finite)] * 4).filter(
        lambda q: sum(v * v for v in q) > 1e-3)

    def cameras(focal, centre, translation):
        K = st.builds(lambda fx, fy, cx, cy: [[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]],
                      st.floats(*focal, **finite), st.floats(*focal, **finite),
                      st.floats(*centre, **finite), st.floats(*centre, **finite))
        pose = st.builds(lambda q, t: [r + [v] for r, v in zip(_rotation(q), t)]
                         + [[0.0, 0.0, 0.0, 1.0]],
                         quaternion, st.tuples(*[st.floats(*translation, **finite)] * 3))
        return K, pose

    usual = cameras((40.0, 1000.0), (0.0, float(w)), (-5.0, 5.0))
    extreme = cameras((1e-6, 1e12), (-1e6, 1e6), (-1e6, 1e6))
    box = st.builds(lambda x0, y0, dx, dy, label, score: {
        "label": label, "bbox": [x0, y0, min(x0 + dx, w), min(y0 + dy, h)], "score": score},
        st.floats(0, w - 2, **finite), st.floats(0, h - 2, **finite),
        st.floats(1, w, **finite), st.floats(1, h, **finite),
        st.sampled_from(["chair", "table", "sofa", "cabinet"]), st.floats(0, 1, **finite))
    camera = st.one_of(*[st.fixed_dictionaries(
        {"K": K, "pose": pose}, optional={"boxes2d": st.lists(box, max_size=4)})
        for K, pose in (usual, usual, usual, extreme)])  # 3 in 4 cameras usual
    return st.integers(1, len(images)).flatmap(lambda n: st.fixed_dictionaries(
        {"frames": st.just(images[:n]), "cameras": st.lists(camera, min_size=n, max_size=n)},
        optional={"score_threshold": st.floats(0, 1, **finite),
                  "max_frames": st.integers(1, 8), "return_points": st.booleans()}))


def test_valid_scenes_with_extreme_numbers_are_served_or_refused_never_500(api_schema, scene,
                                                                         svc):
    images = [svc.encode_image(f.image) for f in scene.frames]
    operation = api_schema["/detect"]["POST"]
    statuses: list[int] = []
    t0 = time.monotonic()

    @given(case=_valid_scene_bodies(images, (160, 120)).flatmap(
        lambda body: operation.as_strategy(body=body)))
    @settings(max_examples=30, deadline=None, derandomize=True,
              suppress_health_check=list(HealthCheck), database=None)
    def fuzz(case):
        response = case.call_and_validate(excluded_checks=[positive_data_acceptance])
        assert response.status_code in (200, 422), response.text
        statuses.append(response.status_code)

    fuzz()
    assert time.monotonic() - t0 < BUDGET_S
    assert 200 in statuses  # inference was reached
    print(f"{len(statuses)} examples: {statuses.count(200)} served, {statuses.count(422)} refused")
