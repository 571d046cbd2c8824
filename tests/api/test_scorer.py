"""The API scores queries itself (``app.services.compute.Scorer``): one call at a time, a bounded wait (503), the
kernel does not hold the GIL, and ``POST /v1/search`` scores in the API process while ``/healthz`` still answers."""

from __future__ import annotations

import os
import threading
import time

import numpy as np
import pytest
from fastapi.testclient import TestClient

import sparseshape
from app.errors import ServiceUnavailable
from app.main import create_app
from app.services import compute
from app.services.compute import Scorer
from tests.conftest import mesh_bytes


def _index(shapes: int, descriptors: int) -> tuple[np.ndarray, np.ndarray]:
    rng = np.random.default_rng(0)
    dictionaries = rng.standard_normal((shapes, 10, 12)).astype(np.float32)
    dictionaries /= np.linalg.norm(dictionaries, axis=1, keepdims=True)
    return dictionaries, rng.random((descriptors, 10))


def test_scorer_runs_one_call_at_a_time(monkeypatch):
    active, most = [0], [0]
    guard = threading.Lock()

    def slow_score(dictionaries, descriptors, sparsity):
        with guard:
            active[0] += 1
            most[0] = max(most[0], active[0])
        time.sleep(0.1)
        with guard:
            active[0] -= 1
        return np.zeros(len(dictionaries))

    monkeypatch.setattr(sparseshape, "score_many", slow_score)
    scorer = Scorer(timeout_s=10.0)
    dictionaries, descriptors = _index(3, 16)
    results: list[tuple[np.ndarray, float]] = []
    threads = [
        threading.Thread(target=lambda: results.append(scorer.score(dictionaries, descriptors, 2)))
        for _ in range(3)
    ]
    for thread in threads:
        thread.start()
    for thread in threads:
        thread.join()
    assert most[0] == 1
    assert len(results) == 3 and all(seconds >= 0.1 for _, seconds in results)


@pytest.fixture
def blocked_scoring(monkeypatch):
    """score_many replaced by a call that signals ``entered`` and waits for ``release``."""
    entered, release = threading.Event(), threading.Event()

    def blocking_score(dictionaries, descriptors, sparsity):
        entered.set()
        release.wait(10)
        return np.zeros(len(dictionaries))

    monkeypatch.setattr(sparseshape, "score_many", blocking_score)
    yield entered, release
    release.set()


def test_scorer_busy_past_the_timeout_is_503(blocked_scoring):
    entered, release = blocked_scoring
    scorer = Scorer(timeout_s=0.2)
    dictionaries, descriptors = _index(2, 16)
    holder = threading.Thread(target=scorer.score, args=(dictionaries, descriptors, 2))
    holder.start()
    try:
        assert entered.wait(10)
        started = time.monotonic()
        with pytest.raises(ServiceUnavailable):
            scorer.score(dictionaries, descriptors, 2)
        assert 0.15 <= time.monotonic() - started < 5
    finally:
        release.set()
        holder.join()
    distances, _ = scorer.score(dictionaries, descriptors, 2)  # free again once the holder is done
    assert distances.shape == (2,)


def test_scorer_refuses_callers_beyond_the_waiting_cap(blocked_scoring):
    entered, release = blocked_scoring
    scorer = Scorer(timeout_s=10.0, max_waiting=1)
    dictionaries, descriptors = _index(2, 16)
    holder = threading.Thread(target=scorer.score, args=(dictionaries, descriptors, 2))
    waiter = threading.Thread(target=scorer.score, args=(dictionaries, descriptors, 2))
    holder.start()
    try:
        assert entered.wait(10)
        waiter.start()  # the one caller allowed to wait
        deadline = time.monotonic() + 5
        while scorer._waiting._value and time.monotonic() < deadline:  # noqa: SLF001 - until it waits
            time.sleep(0.01)
        started = time.monotonic()
        with pytest.raises(ServiceUnavailable, match="waiting"):
            scorer.score(dictionaries, descriptors, 2)
        assert time.monotonic() - started < 1  # refused at once, not after the timeout
    finally:
        release.set()
        holder.join()
        waiter.join()


def test_scoring_releases_the_gil():
    """While the real kernel scores 16 M pairs in another thread, this thread keeps running Python."""
    dictionaries, descriptors = _index(8000, 2000)
    scorer = Scorer(timeout_s=60.0)
    scorer.score(dictionaries[:2], descriptors[:16], 2)  # load or compile the kernel first
    out: list[tuple[np.ndarray, float]] = []
    worker = threading.Thread(target=lambda: out.append(scorer.score(dictionaries, descriptors, 2)))
    last = time.perf_counter()
    gaps = []
    worker.start()
    while worker.is_alive():
        sum(range(200))  # Python work: needs the GIL
        now = time.perf_counter()
        gaps.append(now - last)
        last = now
    worker.join()
    (distances, seconds), = out
    assert np.array_equal(distances, sparseshape.score_many(dictionaries, descriptors, 2))
    # a kernel holding the GIL would stall this loop for (almost) the whole call
    assert max(gaps) < 0.5 * seconds, (max(gaps), seconds)


@pytest.mark.parametrize("backend", ["sqlite"])
def test_search_scores_in_the_api_process_and_healthz_answers(make_settings, backend, monkeypatch):
    entered, release = threading.Event(), threading.Event()
    calls: list[tuple[int, tuple[int, ...]]] = []
    real_score = Scorer.score

    def watched_score(self, dictionaries, descriptors, sparsity, *args, **kwargs):  # top_k, calibration
        calls.append((os.getpid(), descriptors.shape))
        entered.set()
        release.wait(30)
        return real_score(self, dictionaries, descriptors, sparsity, *args, **kwargs)

    monkeypatch.setattr(Scorer, "score", watched_score)
    monkeypatch.setattr(Scorer, "warm_up_in_background", lambda self: None)  # only the search's call is watched
    assert not hasattr(compute, "search_upload")  # the child no longer scores
    with TestClient(create_app(make_settings(backend))) as client:
        responses = []
        search = threading.Thread(
            target=lambda: responses.append(
                client.post("/v1/search", files={"file": ("q.off", mesh_bytes("sphere", 2))})
            )
        )
        search.start()
        try:
            assert entered.wait(120), "the search never reached the scorer"
            assert client.get("/healthz").json() == {"status": "ok"}  # answered while the search scores
        finally:
            release.set()
            search.join(120)
    (response,) = responses
    assert response.status_code == 200, response.text
    body = response.json()
    assert calls == [(os.getpid(), (body["query"]["descriptors"], 10))]
    assert body["matches"] == [] and set(body["timing_ms"]) == {"describe", "score", "total"}
