"""``/docs`` in headless Chromium with every request off this service refused: the OpenAPI reference renders
(Swagger UI from the package, not a CDN), every operation listed."""

from __future__ import annotations

from urllib.parse import urlsplit

import pytest

from tests.e2e.conftest import CHROMIUM_ARGS

pytestmark = [pytest.mark.browser, pytest.mark.slow]


def test_docs_render_with_no_network_beyond_the_service(e2e_service, chromium_path):
    from playwright.sync_api import sync_playwright

    origin = urlsplit(e2e_service.base_url).netloc
    refused: list[str] = []

    def only_the_service(route) -> None:
        if urlsplit(route.request.url).netloc == origin:
            route.continue_()
        else:
            refused.append(route.request.url)
            route.abort()

    with sync_playwright() as playwright:
        browser = playwright.chromium.launch(executable_path=chromium_path, args=CHROMIUM_ARGS)
        try:
            page = browser.new_page()
            errors: list[str] = []
            page.on("pageerror", lambda exc: errors.append(str(exc)))
            page.route("**/*", only_the_service)
            page.goto(e2e_service.base_url + "/docs")
            page.wait_for_selector(".opblock", timeout=30_000)
            paths = set(page.eval_on_selector_all(".opblock-summary-path", "els => els.map(e => e.dataset.path)"))
        finally:
            browser.close()
    assert refused == [] and errors == []
    assert {"/v1/search", "/v1/shapes/{shape_id}", "/v1/shapes/{shape_id}/similar"} <= paths, paths
