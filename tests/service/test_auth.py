"""API keys (service.auth): key files and SCATTERDET_API_KEY, the 401 problem for no key or a
wrong one, every rotated key accepted, the probes and the viewer page open, the OpenAPI
document's bearer scheme, no key in any log line, and `scatterdet serve`'s flags and
warnings (a real process for the key file, the warnings and the errors). The viewer's form
sending its key: test_viewer_key.py."""

from __future__ import annotations

import argparse
import logging
from pathlib import Path

import httpx
import pytest

from service import cli
from service.app import create_app
from service.auth import ENV_API_KEY, ApiKeys, bearer_token, load_api_keys, read_key_file
from service.limits import ServiceSettings
from tests.service.serving import served

OLD_KEY, NEW_KEY = "old-key-4f1d2b9a77c3", "new-key-c0ffee51a8e2"
PROTECTED = [("GET", "/v1/model"), ("GET", "/metrics"), ("POST", "/detect"),
             ("GET", "/openapi.json"), ("GET", "/no/such/path")]


def _key_file(tmp_path: Path, text: str) -> Path:
    path = tmp_path / "keys"
    path.write_text(text)
    return path


def _bearer(key: str) -> dict[str, str]:
    return {"Authorization": f"Bearer {key}"}


# --------------------------------------------------------------------------------------------
# Keys: where they come from


def test_key_file_holds_a_key_a_line_and_skips_blank_lines_and_comments(tmp_path):
    keys = read_key_file(_key_file(tmp_path, f"# rotated 2026-12\n\n  {OLD_KEY}  \n{NEW_KEY}\n"))
    assert len(keys) == 2
    assert keys.accepts(OLD_KEY.encode()) and keys.accepts(NEW_KEY.encode())
    assert not keys.accepts(b"# rotated 2026-12") and not keys.accepts(OLD_KEY[:-1].encode())
    assert not keys.accepts(b"") and not keys.accepts(OLD_KEY.encode() + b"x")


def test_environment_variable_holds_comma_separated_keys():
    keys = load_api_keys(None, {ENV_API_KEY: f"{OLD_KEY}, {NEW_KEY},"})
    assert keys is not None and len(keys) == 2 and keys.source == ENV_API_KEY
    assert keys.accepts(NEW_KEY.encode()) and not keys.accepts(f"{OLD_KEY},".encode())
    assert load_api_keys(None, {}) is None  # no key: the service is open, on loopback


@pytest.mark.parametrize("text, message", [
    (None, "cannot read it"),
    ("", "holds no key"),
    ("# only a comment\n\n   \n", "holds no key"),
    (f"{OLD_KEY}\nsecond key-with a space\n", "line 2: a key is printable ASCII"),
    ("caf\u00e9-key-000000\n", "line 1: a key is printable ASCII"),
])
def test_key_file_errors_name_the_file_and_never_the_key(tmp_path, text, message):
    path = tmp_path / "keys" if text is None else _key_file(tmp_path, text)
    with pytest.raises(ValueError, match=message) as err:
        read_key_file(path)
    assert str(path) in str(err.value)
    assert OLD_KEY not in str(err.value) and "second key" not in str(err.value)


def test_keys_in_both_places_or_none_in_the_variable_are_refused(tmp_path):
    path = _key_file(tmp_path, OLD_KEY)
    with pytest.raises(ValueError, match="not both"):
        load_api_keys(path, {ENV_API_KEY: NEW_KEY})
    with pytest.raises(ValueError, match="holds no key"):
        load_api_keys(None, {ENV_API_KEY: " , "})


@pytest.mark.parametrize("value, token", [
    (b"Bearer abc", b"abc"), (b"bearer   abc ", b"abc"), (b"BEARER abc", b"abc"),
    (b"Basic YTpi", None), (b"Bearer", None), (b"Bearer   ", None), (b"abc", None),
])
def test_bearer_token_is_the_credential_of_the_bearer_scheme_only(value, token):
    assert bearer_token([(b"host", b"x"), (b"authorization", value)]) == token
    assert bearer_token([(b"host", b"x")]) is None


# --------------------------------------------------------------------------------------------
# The app with keys


@pytest.fixture(scope="module")
def keyed_url(local_detector, tmp_path_factory):
    """The app with two keys (a rotation under way), served over loopback."""
    keys = read_key_file(_key_file(tmp_path_factory.mktemp("keys"), f"{OLD_KEY}\n{NEW_KEY}\n"))
    with served(create_app(local_detector, ServiceSettings(warmup=False), api_keys=keys)) as url:
        yield url


def _unauthorized(r: httpx.Response, challenge: str) -> None:
    assert r.status_code == 401, r.text
    assert r.headers["content-type"] == "application/problem+json"
    assert r.headers["www-authenticate"] == challenge
    body = r.json()
    assert body["type"] == "urn:scatterdet:problem:unauthorized" and body["status"] == 401


@pytest.mark.parametrize("method, path", PROTECTED)
def test_no_key_or_a_wrong_one_gets_401_problem(keyed_url, method, path):
    r = httpx.request(method, keyed_url + path, timeout=30)
    _unauthorized(r, 'Bearer realm="scatterdet"')
    assert "Authorization: Bearer" in r.json()["detail"]
    for headers in (_bearer("wrong-key-0000000000"), _bearer(OLD_KEY[:-1]),
                    {"Authorization": f"Basic {OLD_KEY}"}):
        r = httpx.request(method, keyed_url + path, headers=headers, timeout=30)
        if "Basic" in headers["Authorization"]:
            _unauthorized(r, 'Bearer realm="scatterdet"')
        else:
            _unauthorized(r, 'Bearer realm="scatterdet", error="invalid_token"')


def test_a_stranger_is_refused_before_the_body_is_read(keyed_url, request_of):
    req = request_of()
    r = httpx.post(keyed_url + "/detect", files=req.files(), data=req.data(), timeout=30)
    _unauthorized(r, 'Bearer realm="scatterdet"')
    assert r.headers["connection"] == "close"


@pytest.mark.parametrize("key", [OLD_KEY, NEW_KEY])
def test_every_key_of_a_rotation_is_accepted(keyed_url, request_of, key):
    assert httpx.get(keyed_url + "/v1/model", headers=_bearer(key), timeout=30).status_code == 200
    metrics = httpx.get(keyed_url + "/metrics", headers=_bearer(key), timeout=30)
    assert metrics.status_code == 200 and "scatterdet_http_requests_total" in metrics.text
    req = request_of()
    r = httpx.post(keyed_url + "/detect", files=req.files(), data=req.data(),
                   headers=_bearer(key), timeout=60)
    assert r.status_code == 200, r.text
    assert r.json()["keyframes"] and "detections" in r.json()


def test_probes_and_the_viewer_page_need_no_key(keyed_url):
    assert httpx.get(keyed_url + "/healthz", timeout=30).json() == {"status": "ok"}
    assert httpx.get(keyed_url + "/readyz", timeout=30).json()["status"] == "ready"
    page = httpx.get(keyed_url + "/viewer", timeout=30)  # its upload posts with the key
    assert page.status_code in (200, 404) and "unauthorized" not in page.text


def test_openapi_declares_the_bearer_scheme_on_every_protected_operation(keyed_url):
    doc = httpx.get(keyed_url + "/openapi.json", headers=_bearer(NEW_KEY), timeout=30).json()
    assert doc["components"]["securitySchemes"]["bearerAuth"] == {
        "type": "http", "scheme": "bearer", "description": doc["components"][
            "securitySchemes"]["bearerAuth"]["description"]}
    for path, item in doc["paths"].items():
        for op in item.values():
            if path in ("/healthz", "/readyz"):
                assert "security" not in op and "401" not in op["responses"]
            else:
                assert op["security"] == [{"bearerAuth": []}]
                assert op["responses"]["401"]["headers"]["WWW-Authenticate"]["required"]
    assert {path for path in doc["paths"]} >= {"/detect", "/v1/model", "/metrics"}


def test_without_keys_nothing_asks_for_one(local_detector):
    with served(create_app(local_detector, ServiceSettings(warmup=False))) as url:
        assert httpx.get(url + "/v1/model", timeout=30).status_code == 200
        doc = httpx.get(url + "/openapi.json", timeout=30).json()
    assert "securitySchemes" not in doc.get("components", {})
    assert all("security" not in op and "401" not in op["responses"]
               for item in doc["paths"].values() for op in item.values())


def test_no_key_appears_in_any_log_line(local_detector, request_of, caplog):
    keys = ApiKeys.of([("key 1", OLD_KEY), ("key 2", NEW_KEY)], "test")
    wrong = "wrong-key-5e5e5e5e5e"
    caplog.set_level(logging.DEBUG)
    app = create_app(local_detector, ServiceSettings(warmup=False), api_keys=keys)
    with served(app, log_level="debug", access_log=True, log_config=None) as url:
        req = request_of()
        for key in (wrong, OLD_KEY, NEW_KEY):
            for path in ("/v1/model", "/metrics", "/no/such/path"):
                httpx.get(url + path, headers=_bearer(key), timeout=30)
            httpx.post(url + "/detect", files=req.files(), data=req.data(),
                       headers=_bearer(key), timeout=60)
        httpx.post(url + "/detect", files=req.files(), data={"cameras": "[]"},  # refused 422
                   headers=_bearer(OLD_KEY), timeout=60)
    access = [r for r in caplog.records if r.name == "uvicorn.access"]
    assert len(access) >= 13  # the requests were logged
    assert any("API keys required: 2 key(s)" in r.getMessage() for r in caplog.records)
    for record in caplog.records:
        line = f"{record.getMessage()} {record.args!r} {record.exc_text or ''}"
        for key in (wrong, OLD_KEY, NEW_KEY):
            assert key not in line, (record.name, line)


# --------------------------------------------------------------------------------------------
# scatterdet serve


def _serve(capsys, *args: str) -> tuple[int, str]:
    """`scatterdet serve` with ``args`` in this process (service.cli.main), expected to stop
    before it listens: (exit status, what it printed to stderr)."""
    status = cli.main(list(args))
    return status, capsys.readouterr().err


def test_serve_with_a_key_file_keeps_strangers_out_and_never_logs_the_key(service_bundle, svc,
                                                                           tmp_path):
    path = _key_file(tmp_path, f"# keys of the test\n{OLD_KEY}\n{NEW_KEY}\n")
    # start_server turns every entry into a flag: --api-key-file, and the most verbose log
    server = svc.start_server(service_bundle, tmp_path / "server.log",
                              {**svc.settings, "api_key_file": str(path), "log_level": "debug"})
    try:
        url = server.base_url
        assert httpx.get(url + "/readyz", timeout=30).status_code == 200
        assert httpx.get(url + "/v1/model", timeout=30).status_code == 401
        assert httpx.get(url + "/v1/model", headers=_bearer("not-" + OLD_KEY),
                         timeout=30).status_code == 401
        for key in (OLD_KEY, NEW_KEY):
            assert httpx.get(url + "/v1/model", headers=_bearer(key), timeout=30).status_code \
                == 200
    finally:
        svc.stop_server(server)
    log = server.log()
    assert f"2 key(s) from API key file {path}" in log
    assert OLD_KEY not in log and NEW_KEY not in log


def test_serve_stops_on_a_bad_key_file_naming_it(tmp_path, capsys, monkeypatch):
    monkeypatch.delenv(ENV_API_KEY, raising=False)
    missing = tmp_path / "no-such-keys"
    status, err = _serve(capsys, "--bundle", str(tmp_path), "--api-key-file", str(missing))
    assert status == 2 and f"API key file {missing}: cannot read it" in err
    empty = _key_file(tmp_path, "# nothing yet\n")
    status, err = _serve(capsys, "--bundle", str(tmp_path), "--api-key-file", str(empty))
    assert status == 2 and f"API key file {empty} holds no key" in err
    assert "manifest.json" not in err  # refused before the bundle was read


def test_serving_beyond_loopback_warns_without_a_key_or_without_tls(tmp_path, capsys,
                                                                    monkeypatch):
    # a bundle that is not there stops the command after the warnings, before it listens
    bundle = str(tmp_path / "no-bundle")
    monkeypatch.delenv(ENV_API_KEY, raising=False)
    status, err = _serve(capsys, "--bundle", bundle, "--host", "0.0.0.0")
    assert status == 2
    assert "warning: binding 0.0.0.0 without an API key: anyone who can reach" in err
    monkeypatch.setenv(ENV_API_KEY, NEW_KEY)
    status, err = _serve(capsys, "--bundle", bundle, "--host", "0.0.0.0")
    assert status == 2 and "without an API key" not in err
    assert "warning: binding 0.0.0.0 without TLS" in err and NEW_KEY not in err
    assert f"1 key(s) from {ENV_API_KEY}" in err
    monkeypatch.delenv(ENV_API_KEY)
    status, err = _serve(capsys, "--bundle", bundle)  # loopback: no warning
    assert status == 2 and "warning:" not in err
    assert cli.exposure_warnings("10.0.0.5", keyed=True, tls=True) == []


def test_serve_passes_the_keys_and_tls_files_to_uvicorn(service_bundle, tmp_path, monkeypatch):
    import uvicorn

    cert, key = tmp_path / "cert.pem", tmp_path / "key.pem"
    calls = []
    monkeypatch.setattr(uvicorn, "run", lambda app, **kw: calls.append((app, kw)))
    monkeypatch.delenv(ENV_API_KEY, raising=False)
    parser = argparse.ArgumentParser()
    cli.add_arguments(parser)
    args = parser.parse_args(["--bundle", str(service_bundle), "--warmup", "false",
                              "--api-key-file", str(_key_file(tmp_path, NEW_KEY)),
                              "--ssl-certfile", str(cert), "--ssl-keyfile", str(key)])
    assert cli.run(args) == 0
    (app, kw), = calls
    assert kw["ssl_certfile"] == str(cert) and kw["ssl_keyfile"] == str(key)
    with served(app) as url:
        assert httpx.get(url + "/v1/model", timeout=30).status_code == 401
        assert httpx.get(url + "/v1/model", headers=_bearer(NEW_KEY), timeout=30).status_code \
            == 200
    with pytest.raises(ValueError, match="go together"):
        cli.tls_options(str(cert), None)
