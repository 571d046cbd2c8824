"""Real data through the service: Sumner pose sets (cat, lion, horse); a new cat pose must rank a cat first.

Uses ``../shared/data/sumner_poses`` (research-only data, never copied into the project); skipped without it.
Kept to six database meshes and one query (each ~5000-6000 vertices) so it fits a small CI machine.
"""

import time

import pytest

from tests.conftest import SUMNER_DIR, start_service

DATABASE = [
    ("cat", "cat-poses/0001.obj"),
    ("cat", "cat-poses/0002.obj"),
    ("lion", "lion-poses/1.obj"),
    ("lion", "lion-poses/2.obj"),
    ("horse", "horse-poses/1.obj"),
    ("horse", "horse-poses/2.obj"),
]
QUERIES = [("cat", "cat-poses/0005.obj"), ("horse", "horse-poses/5.obj")]


@pytest.mark.slow
def test_pose_of_same_class_ranks_first(make_settings):
    if not (SUMNER_DIR / "meshes").is_dir():
        pytest.skip(f"real benchmark meshes not present at {SUMNER_DIR}")
    settings = make_settings("sqlite", ksvd_max_iter=50, max_upload_bytes=20_000_000)
    service = start_service(settings, workers=2)
    try:
        started = time.monotonic()
        ids = []
        for label, path in DATABASE:
            data = (SUMNER_DIR / "meshes" / path).read_bytes()
            response = service.upload(data, path.replace("/", "_"), label=label)
            assert response.status_code == 202, response.text
            ids.append(response.json()["id"])
        records = service.wait_status(ids, "ready", timeout=240)
        print(
            f"{len(ids)} Sumner meshes described in {time.monotonic() - started:.1f} s; per shape (s): "
            f"{[round(sum(r['timings'].values()), 2) for r in records]}"
        )
        for label, path in QUERIES:
            body = service.search(
                (SUMNER_DIR / "meshes" / path).read_bytes(), path.split("/")[-1], top_k=6
            ).json()
            print(label, body["timing_ms"], [(m["label"], round(m["distance"], 5)) for m in body["matches"]])
            assert body["matches"][0]["label"] == label
    finally:
        service.stop()
