"""The page in headless Chromium against a live service: upload, live status, search, 3D viewers, heat map."""

from __future__ import annotations

import re
from pathlib import Path
from urllib.parse import urlsplit

import pytest

from tests.conftest import mesh_bytes, start_service
from tests.e2e.conftest import ARTIFACTS, CHROMIUM_ARGS, write_mesh

pytestmark = [pytest.mark.browser, pytest.mark.slow]

# Opaque pixels in a WebGL canvas (the renderer clears to transparent, so anything opaque is the mesh).
CANVAS_COVERAGE_JS = """(selector) => {
  const source = document.querySelector(selector);
  if (!source || !source.width) return -1;
  const copy = document.createElement('canvas');
  copy.width = source.width; copy.height = source.height;
  const ctx = copy.getContext('2d');
  ctx.drawImage(source, 0, 0);
  const data = ctx.getImageData(0, 0, copy.width, copy.height).data;
  let drawn = 0, colours = new Set();
  for (let i = 0; i < data.length; i += 4) {
    if (data[i + 3] < 200) continue;
    drawn++;
    const key = ((data[i] >> 3) << 10) | ((data[i + 1] >> 3) << 5) | (data[i + 2] >> 3);
    if (colours.size < 500) colours.add(key);
  }
  return { coverage: drawn / (copy.width * copy.height), colours: colours.size };
}"""


@pytest.fixture(scope="module")
def browser(chromium_path):
    from playwright.sync_api import sync_playwright

    with sync_playwright() as playwright:
        instance = playwright.chromium.launch(executable_path=chromium_path, args=CHROMIUM_ARGS)
        try:
            yield instance
        finally:
            instance.close()


@pytest.fixture
def page(browser):
    context = browser.new_context(viewport={"width": 1360, "height": 1000}, device_scale_factor=1)
    page = context.new_page()
    page.errors = []  # type: ignore[attr-defined]
    page.on("pageerror", lambda exc: page.errors.append(str(exc)))  # type: ignore[attr-defined]
    page.set_default_timeout(30_000)
    yield page
    context.close()


def test_upload_wait_search_and_explain(page, e2e_service, tmp_path: Path):
    torus = write_mesh(tmp_path, "torus", "torus", 0)
    sphere = write_mesh(tmp_path, "sphere", "sphere", 0, fmt="ply")
    query = write_mesh(tmp_path, "query-torus", "torus", 2, fmt="obj")
    bad = tmp_path / "broken.off"
    bad.write_text("OFF\nthis is not a mesh\n")

    page.goto(e2e_service.base_url + "/")
    page.wait_for_selector("body[data-ready='1']")
    page.wait_for_selector("#health.ok")

    # Upload: two good meshes with a label, one broken file whose error must be shown in words.
    page.fill("#upload-label", "procedural")
    page.set_input_files("#upload-input", [str(torus), str(sphere)])
    page.set_input_files("#upload-input", [str(bad)])
    error_row = page.locator("[data-testid=upload-row].error")
    error_row.wait_for()
    assert "broken.off" in error_row.inner_text()
    assert re.search(r"could not be used|not supported", error_row.inner_text(), re.I), error_row.inner_text()

    # Live status: both cards reach "ready" by polling, with their server-rendered thumbnails.
    cards = page.locator("[data-testid=shape-card]")
    page.wait_for_function(
        "document.querySelectorAll('[data-testid=shape-card][data-status=ready]').length === 2",
        timeout=180_000,
    )
    assert sorted(cards.locator(".name").all_inner_texts()) == ["sphere", "torus"]
    assert set(cards.locator(".label").all_inner_texts()) == {"procedural"}
    page.wait_for_function(
        "[...document.querySelectorAll('[data-testid=shape-card] .thumb img')].filter(i => i.complete && "
        "i.naturalWidth > 0).length === 2",
        timeout=30_000,
    )

    # Search: the matches appear ranked, the same class first, distances ascending.
    sent = _record_requests(page)
    page.click("[data-testid=tab-search]")
    page.set_input_files("#search-input", str(query))
    page.wait_for_selector("[data-testid=match]", timeout=120_000)
    matches = page.locator("[data-testid=match]")
    assert matches.count() == 2
    assert [matches.nth(i).get_attribute("data-rank") for i in range(2)] == ["1", "2"]
    assert matches.locator(".name").all_inner_texts() == ["torus", "sphere"]
    distances = [float(t) for t in matches.locator(".distance-value").all_inner_texts()]
    assert distances == sorted(distances)

    # Rank 1 is opened automatically: the query carries the heat map, the match is in the second viewer.
    page.wait_for_selector("#query-viewer[data-heat='1']", timeout=120_000)
    page.wait_for_selector("#match-viewer[data-rendered='1']")
    assert page.locator("#heat-legend").is_visible()
    for selector in ("#query-viewer canvas", "#match-viewer canvas"):
        drawn = page.evaluate(CANVAS_COVERAGE_JS, selector)
        assert drawn != -1, f"no canvas at {selector}"
        assert drawn["coverage"] > 0.02, f"{selector} looks blank: {drawn}"
        assert drawn["colours"] > 10, f"{selector} is not shaded: {drawn}"
    # One upload per search: the heat map of match #1 comes from the query the search kept (its handle).
    assert _searches(sent) == 1, sent
    assert _explains_by_handle(sent) == 1, sent

    # Clicking the second match explains it by the same handle (no upload) and opens it on the right.
    matches.nth(1).click()
    page.wait_for_selector("[data-testid=match][data-rank='2'].selected")
    page.wait_for_function("document.querySelector('#match-title').textContent.includes('sphere')")
    page.wait_for_function(
        "document.querySelector('#query-title').textContent.includes('sphere')", timeout=120_000
    )
    page.wait_for_selector("#query-viewer[data-heat='1']")
    assert _searches(sent) == 1 and _explains_by_handle(sent) == 2, sent

    ARTIFACTS.mkdir(exist_ok=True)
    page.evaluate("window.scrollTo(0, 0)")  # a sticky header is drawn mid-page otherwise
    page.screenshot(path=str(ARTIFACTS / "browser-search.png"), full_page=True)
    page.click("[data-testid=tab-library]")
    page.screenshot(path=str(ARTIFACTS / "browser-library.png"), full_page=True)
    assert page.errors == []  # type: ignore[attr-defined]


EXPLAIN_BY_HANDLE = re.compile(r"/v1/search/[\w-]+/explain/\d+")


def _record_requests(page) -> list[tuple[str, str, str]]:
    """(method, path, query) of every request the page makes from now on."""
    sent: list[tuple[str, str, str]] = []

    def record(request) -> None:
        url = urlsplit(request.url)
        sent.append((request.method, url.path, url.query))

    page.on("request", record)
    return sent


def _searches(sent: list[tuple[str, str, str]]) -> int:
    return sum(method == "POST" and path == "/v1/search" for method, path, _ in sent)


def _explains_by_handle(sent: list[tuple[str, str, str]]) -> int:
    return sum(method == "GET" and EXPLAIN_BY_HANDLE.fullmatch(path) is not None for method, path, _ in sent)


def test_an_expired_handle_falls_back_to_searching_again(page, e2e_service, tmp_path: Path):
    """Another API process, or an expired handle: the explain answers 404 and the page re-posts with explain."""
    response = e2e_service.upload(mesh_bytes("torus", 1), "torus-again.off", label="ring")
    assert response.status_code in (200, 202), response.text
    e2e_service.wait_status([response.json()["id"]], timeout=180)
    expired = '{"error": "NotFound", "detail": "the query expired; search again"}'
    page.route(
        re.compile(r".*/v1/search/[\w-]+/explain/\d+$"),
        lambda route: route.fulfill(status=404, content_type="application/json", body=expired),
    )
    query = write_mesh(tmp_path, "query-ring", "torus", 3, fmt="obj")
    page.goto(e2e_service.base_url + "/#search")
    page.wait_for_selector("body[data-ready='1']")
    sent = _record_requests(page)
    page.set_input_files("#search-input", str(query))
    page.wait_for_selector("#query-viewer[data-heat='1']", timeout=120_000)
    posts = [q for method, path, q in sent if method == "POST" and path == "/v1/search"]
    assert _explains_by_handle(sent) == 1 and len(posts) == 2 and posts[1].startswith("explain_shape_id="), sent
    assert page.errors == []  # type: ignore[attr-defined]


def test_api_errors_are_shown_in_words(page, e2e_service, tmp_path: Path):
    page.goto(e2e_service.base_url + "/#search")
    page.wait_for_selector("body[data-ready='1']")
    unknown = tmp_path / "notes.txt"
    unknown.write_text("hello")
    page.set_input_files("#search-input", str(unknown))
    status = page.locator("#search-status.error")
    status.wait_for()
    assert "format" in status.inner_text().lower()
    assert page.errors == []  # type: ignore[attr-defined]


def test_filter_similar_and_delete(page, e2e_service):
    response = e2e_service.upload(mesh_bytes("capsule", 0), "capsule.off", label="pill")
    assert response.status_code == 202, response.text
    capsule_id = response.json()["id"]
    e2e_service.wait_status([capsule_id], timeout=180)

    page.goto(e2e_service.base_url + "/")
    page.wait_for_selector(f"[data-testid=shape-card][data-id='{capsule_id}'][data-status=ready]")
    page.select_option("#filter-label", "pill")
    page.wait_for_function("document.querySelectorAll('[data-testid=shape-card]').length === 1")
    assert page.locator("[data-testid=shape-card] .name").inner_text() == "capsule"
    page.click("#filter-status .chip[data-status=failed]")
    page.wait_for_selector("#library-empty:not([hidden])")
    assert "Nothing matches" in page.locator("#library-empty").inner_text()
    page.click("#filter-status .chip[data-status='']")
    page.select_option("#filter-label", "")

    # "Find similar": the stored shape becomes the query (its own mesh in the left viewer).
    card = page.locator(f"[data-testid=shape-card][data-id='{capsule_id}']")
    card.hover()
    card.locator(".similar").click()
    page.wait_for_selector("#view-search:not([hidden]) [data-testid=match]")
    page.wait_for_selector("#query-viewer[data-rendered='1']")
    assert str(capsule_id) not in page.locator("[data-testid=match]").evaluate_all(
        "items => items.map(i => i.dataset.shapeId)"
    )

    # Delete asks for a second click, then the card goes and the API no longer has it.
    page.click("[data-testid=tab-library]")
    card.hover()
    card.locator(".delete").click()
    assert card.count() == 1
    card.locator(".delete").click()
    card.wait_for(state="detached")
    assert e2e_service.client.get(f"/v1/shapes/{capsule_id}").status_code == 404
    assert page.errors == []  # type: ignore[attr-defined]


def test_api_key_is_asked_for_and_sent(page, make_settings, tmp_path: Path):
    service = start_service(make_settings("sqlite", api_keys=["s3cret"]), workers=0)
    try:
        mesh = write_mesh(tmp_path, "sphere", "sphere", 0)
        page.goto(service.base_url + "/")
        page.wait_for_selector("body[data-ready='1']")
        page.set_input_files("#upload-input", str(mesh))
        refused = page.locator("[data-testid=upload-row].error")
        refused.wait_for()
        assert "API key" in refused.inner_text()

        page.click("#key-btn")
        page.fill("#api-key", "s3cret")
        page.click("#key-pop button[type=submit]")
        page.set_input_files("#upload-input", str(mesh))
        page.wait_for_selector("[data-testid=upload-row].done")
        page.wait_for_selector("[data-testid=shape-card]")
        assert page.errors == []  # type: ignore[attr-defined]
    finally:
        service.stop()
