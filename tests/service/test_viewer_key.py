"""The viewer page's upload with an API key (service.auth): refused 401 and said so without
the key, served with the key typed into its form, in headless chromium.

(A file of its own, after test_scheduling.py: the session's sync Playwright keeps an event
loop running in the main thread once started, and asyncio.run fails there.)
"""

from __future__ import annotations

import pytest

from service.app import create_app
from service.auth import ApiKeys
from service.limits import ServiceSettings
from tests.service.serving import served

KEY = "viewer-key-9d8c7b6a5f"


@pytest.fixture(scope="module")
def keyed_url(local_detector):
    keys = ApiKeys.of([("key 1", KEY)], "test")
    with served(create_app(local_detector, ServiceSettings(warmup=False), api_keys=keys)) as url:
        yield url


def test_viewer_upload_sends_the_key_given_in_its_form(keyed_url, request_of, tmp_path,
                                                     new_browser_page):
    req = request_of()
    frames = []
    for i, data in enumerate(req.images):
        frames.append(tmp_path / f"{i}.png")
        frames[-1].write_bytes(data)
    cameras = tmp_path / "cameras.json"
    cameras.write_text(req.data()["cameras"])
    viewer = new_browser_page()
    page = viewer.page
    try:
        page.goto(keyed_url + "/viewer")
        page.wait_for_selector("body[data-ready='form']", timeout=30_000)
        page.set_input_files("#frames-input", [str(f) for f in frames])
        page.set_input_files("#cameras-input", str(cameras))
        with page.expect_response("**/detect", timeout=60_000) as answer:
            page.click("#detect-button")  # no key given: refused, and said so
        assert answer.value.status == 401
        page.wait_for_selector("#problem:not([hidden])")
        assert page.text_content("#problem").startswith("401 Unauthorized")
        page.fill("#key-input", f" {KEY} ")
        with page.expect_response("**/detect", timeout=60_000) as answer:
            page.click("#detect-button")
        assert answer.value.status == 200
        page.wait_for_selector("body[data-ready='true']", timeout=30_000)
        assert page.locator("#problem").is_hidden()
        assert [e for e in viewer.errors if "status of 401" not in e] == []
    finally:
        viewer.close()
