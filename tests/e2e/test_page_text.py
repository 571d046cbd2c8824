"""The page's words and boxes in headless Chromium: titles of shapes named by file stems, a whole upload list."""

from __future__ import annotations

from pathlib import Path

import pytest

from tests.conftest import mesh_bytes
from tests.e2e.conftest import write_mesh
from tests.e2e.test_browser import browser, page  # noqa: F401 (fixtures)

pytestmark = [pytest.mark.browser, pytest.mark.slow]

ROWS_IN_VIEW_JS = """() => {
  const list = document.querySelector('#upload-list');
  const box = list.getBoundingClientRect();
  const bottom = box.top + list.clientHeight;  // the part of the list on screen (a scrolled list clips below it)
  return [...list.children].map((row) => {
    const r = row.getBoundingClientRect();
    return { text: row.querySelector('.file').textContent, inside: r.top >= box.top - 0.5 && r.bottom <= bottom + 0.5 };
  });
}"""


def test_titles_of_shapes_named_by_file_stems_show_the_label_and_the_file(page, e2e_service, tmp_path: Path):  # noqa: F811
    ids = {}
    for stem, kind, label in (("2", "torus", "ring"), ("3", "sphere", "ball")):
        response = e2e_service.upload(mesh_bytes(kind, 0), filename=f"{stem}.off", label=label)
        assert response.status_code == 202, response.text
        ids[stem] = response.json()["id"]
    e2e_service.wait_status(list(ids.values()), timeout=180)
    query = write_mesh(tmp_path, "query", "torus", 2)

    page.goto(e2e_service.base_url + "/#search")
    page.wait_for_selector("body[data-ready='1']")
    page.set_input_files("#search-input", str(query))
    page.wait_for_selector("[data-testid=match][data-rank='1'].selected", timeout=120_000)
    assert page.locator("#match-title").inner_text() == "#1 ring · 2.off"  # not "#1 2"
    page.wait_for_selector("#query-viewer[data-heat='1']", timeout=120_000)
    assert page.locator("#query-title").inner_text().endswith("explained by ring · 2.off")

    page.goto(e2e_service.base_url + "/#library")
    card = page.locator(f"[data-testid=shape-card][data-id='{ids['3']}'][data-status=ready]")
    card.locator(".similar").click()
    page.wait_for_selector("[data-testid=match]", timeout=120_000)
    assert page.locator("#query-title").inner_text().startswith("ball · 3.off")


def test_the_upload_list_shows_every_row_of_a_few_uploads_whole(page, e2e_service, tmp_path: Path):  # noqa: F811
    page.set_viewport_size({"width": 1000, "height": 900})
    good = [
        write_mesh(tmp_path, f"{kind}-with-a-long-descriptive-file-name", kind, 1, fmt=fmt)
        for kind, fmt in (("sphere", "ply"), ("torus", "obj"), ("capsule", "stl"))
    ]
    bad = tmp_path / "broken.off"
    bad.write_text("OFF\nthis is not a mesh\n")
    page.goto(e2e_service.base_url + "/")
    page.wait_for_selector("body[data-ready='1']")
    page.set_input_files("#upload-input", [str(good[0])])
    page.set_input_files("#upload-input", [str(bad)])  # an error row, its reason in words over several lines
    page.set_input_files("#upload-input", [str(p) for p in good[1:]])
    page.wait_for_function(
        "document.querySelectorAll('[data-testid=upload-row].done, [data-testid=upload-row].error').length === 4"
    )
    rows = page.evaluate(ROWS_IN_VIEW_JS)
    assert len(rows) == 4 and all(row["inside"] for row in rows), rows
