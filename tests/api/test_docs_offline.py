"""``/docs`` works without internet: the page references only URLs the service itself serves (Swagger UI is
vendored under ``app/web/static/vendor/swagger-ui``), each of which answers 200; ReDoc is not offered."""

from __future__ import annotations

import re

import pytest
from fastapi.testclient import TestClient

from app.main import STATIC_DIR, create_app

_REFERENCE = re.compile(r"""(?:src|href)\s*=\s*["']([^"']+)["']|\burl\s*:\s*["']([^"']+)["']""")


@pytest.fixture(scope="module")
def client(make_settings):
    # no lifespan (no `with`): the docs need neither the database nor the query pool
    return TestClient(create_app(make_settings("sqlite")))


def test_docs_reference_only_local_urls_and_each_answers_200(client):
    page = client.get("/docs")
    assert page.status_code == 200 and "text/html" in page.headers["content-type"]
    html = page.text
    assert not re.search(r"(?i)\b(?:https?:)?//[a-z0-9.-]+\.[a-z]{2,}", html), "an absolute URL in /docs"
    urls = {a or b for a, b in _REFERENCE.findall(html)}
    assets = "/static/vendor/swagger-ui"
    assert {"/openapi.json", f"{assets}/swagger-ui-bundle.js", f"{assets}/swagger-ui.css"} <= urls
    for url in sorted(urls):
        assert url.startswith("/") and not url.startswith("//"), url
        response = client.get(url)
        assert response.status_code == 200 and response.content, url
    bundle = client.get("/static/vendor/swagger-ui/swagger-ui-bundle.js")
    assert "javascript" in bundle.headers["content-type"] and b"SwaggerUIBundle" in bundle.content


def test_vendored_swagger_ui_ships_with_its_licence():
    folder = STATIC_DIR / "vendor" / "swagger-ui"
    assert "Apache License" in (folder / "LICENSE").read_text()
    assert (folder / "swagger-ui-bundle.js.LICENSE.txt").is_file()  # the bundled libraries' licences


def test_redoc_is_not_offered(client):
    # it would load its script and fonts from a CDN; /docs is the one reference page
    assert client.get("/redoc").status_code == 404
