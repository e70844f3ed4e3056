"""The OpenAPI document is the contract, held by schemathesis as a user runs it: its CLI
against the real app served by uvicorn over loopback (the tiny real bundle behind it), every
check on (no 500, responses as documented, schema-valid requests accepted, schema-invalid
ones refused, auth not ignored), a fixed seed and a bounded example count; once without API
keys and once with one, passing its header. Zero failures and no warning (such as "mostly
rejected generated data") pass.

What JSON Schema cannot say about a ``POST /detect`` request (decodable images, one camera
per image, rigid rotations, boxes inside their image, a view inside the voxel grid)
``schemathesis_hooks.py`` makes true of each schema-valid case; everything else it sends as
generated, so the acceptance check holds the schema's every other word.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import time
from pathlib import Path

import httpx
import pytest
import schemathesis

from runtime.reach import ModelReach
from runtime.scene import MAX_INTRINSICS_PX
from service.app import create_app
from service.auth import ApiKeys
from service.inference import serving_detector
from service.limits import ServiceSettings
from tests.service.serving import served

HOOKS = Path(__file__).with_name("schemathesis_hooks.py")
SEED = 1
EXAMPLES = {"keyless": 50, "keyed": 10}  # per operation and phase; coverage cases come on top
KEY = "fuzz-key-7f3a9c1e5b"
# Data outside the schema must be refused with one of these; 413 counts (a request with more
# images than max_frames is refused at the multipart parser, before its other fields).
REJECTIONS = ["400", "404", "405", "406", "413", "415", "422"]
OPERATIONS = [("/detect", "POST"), ("/healthz", "GET"), ("/metrics", "GET"), ("/readyz", "GET"),
              ("/v1/model", "GET")]


@pytest.fixture(scope="module")
def fuzz_detector(service_bundle):
    """The detector as ``scatterdet serve`` builds it."""
    return serving_detector(service_bundle)


def run_schemathesis(url: str, workdir: Path, examples: int, contract: dict,
                     headers: tuple[str, ...] = ()) -> tuple[dict, str, float]:
    """The schemathesis CLI on ``url``'s /openapi.json (every check, SEED, ``examples``);
    its JSON report, its output and its wall time (s)."""
    config = workdir / "schemathesis.toml"
    config.write_text("[warnings]\nfail-on = true\n\n[checks.negative_data_rejection]\n"
                      f"expected-statuses = {json.dumps(REJECTIONS)}\n")
    report = workdir / "report.json"
    cli = Path(sys.executable).with_name("schemathesis")
    cmd = [str(cli), "--config-file", str(config), "run", f"{url}/openapi.json",
           "--checks", "all", "--max-examples", str(examples), "--seed", str(SEED),
           "--workers", "1", "--generation-database", "none", "--no-color",
           "--report", "json", "--report-json-path", str(report)]
    for header in headers:
        cmd += ["--header", header]
    env = {**os.environ, "SCHEMATHESIS_HOOKS": str(HOOKS),
           "SCATTERDET_FUZZ_CONTRACT": json.dumps(contract)}
    t0 = time.perf_counter()
    out = subprocess.run(cmd, cwd=workdir, env=env, capture_output=True, text=True,
                         timeout=600)
    wall = time.perf_counter() - t0
    output = out.stdout + out.stderr
    assert report.exists(), output[-4000:]
    return json.loads(report.read_text()), output, wall


def assert_clean(report: dict, output: str) -> None:
    """Every operation tested, >= 500 cases, no failure, error or warning, and every
    schema-valid POST /detect served."""
    tail = output[-6000:]
    assert report["complete"] and report["exit_code"] == 0, tail
    assert report["failures"] == [] and report["errors"] == [], tail
    assert {name: ops for name, ops in report["warnings"].items() if ops} == {}, tail
    ops = report["operations"]
    assert ops["total"] == ops["tested"] == len(OPERATIONS), ops
    assert ops["errored"] == ops["skipped"] == 0, ops
    assert report["test_cases"]["generated"] >= 500, report["test_cases"]
    assert report["test_cases"]["with_failures"] == 0, report["test_cases"]
    for phase, rate in report["valid_rates"]["POST /detect"].items():
        assert rate["accepted"] > 0 and rate["rejected"] == 0, (phase, rate)


def _fuzz_settings(svc) -> ServiceSettings:
    """The service tests' limits; no memory trim after each answer: its gc.collect walks this
    test process's heap (torch and all, 0.45 s a time), not a server's."""
    return ServiceSettings(**{**svc.settings, "trim_memory": False})


def _hook_contract(detector, settings: ServiceSettings) -> dict:
    reach = ModelReach.of(detector)
    assert reach is not None
    return {"coordinate_limit_m": reach.coordinate_limit_m, "depth_max_m": reach.depth_max_m,
            "max_boxes_total": settings.max_boxes_total, "max_intrinsics_px": MAX_INTRINSICS_PX}


def test_schema_lists_every_endpoint(local_detector, svc):
    app = create_app(local_detector, ServiceSettings(**{**svc.settings, "warmup": False}))
    schema = schemathesis.openapi.from_asgi("/openapi.json", app)
    assert sorted((op.ok().path, op.ok().method.upper())
                  for op in schema.get_all_operations()) == OPERATIONS


@pytest.mark.slow
def test_schemathesis_finds_nothing_over_loopback(fuzz_detector, svc, tmp_path):
    settings = _fuzz_settings(svc)
    with served(create_app(fuzz_detector, settings), log_level="error") as url:
        report, output, wall = run_schemathesis(url, tmp_path, EXAMPLES["keyless"],
                                                _hook_contract(fuzz_detector, settings))
    assert_clean(report, output)
    print(f"schemathesis, no key: {report['test_cases']['generated']} cases in {wall:.1f} s, "
          f"POST /detect served {report['valid_rates']['POST /detect']}")


@pytest.mark.slow
def test_schemathesis_finds_nothing_with_an_api_key(fuzz_detector, svc, tmp_path):
    settings = _fuzz_settings(svc)
    app = create_app(fuzz_detector, settings, api_keys=ApiKeys.of([("key 1", KEY)], "test"))
    with served(app, log_level="error") as url:
        report, output, wall = run_schemathesis(url, tmp_path, EXAMPLES["keyed"],
                                                _hook_contract(fuzz_detector, settings),
                                                headers=(f"Authorization: Bearer {KEY}",))
        metrics = httpx.get(url + "/metrics", headers={"Authorization": f"Bearer {KEY}"},
                            timeout=10).text
    assert_clean(report, output)
    # the ignored-auth check sent requests without the key and with a wrong one: refused
    refused = [line for line in metrics.splitlines()
               if line.startswith("scatterdet_http_requests_total") and 'status="401"' in line]
    assert refused and all(float(line.split()[-1]) > 0 for line in refused), metrics
    assert KEY not in output  # schemathesis masks the header in what it prints
    print(f"schemathesis, with a key: {report['test_cases']['generated']} cases in "
          f"{wall:.1f} s")
