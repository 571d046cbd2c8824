"""Load, bounded for CI (localhost only): concurrent clients uploading and searching against the API and two
workers on PostgreSQL. Zero errors, and as many shapes stored as uploads accepted. The /healthz p99 is printed
(and recorded in docs/reliability.md from `python -m bench.soak`), not asserted: timing on a shared CI
machine is not a property of the code."""

from __future__ import annotations

import pytest

from bench.soak import run_load, stored_count, wait_drained
from tests.conftest import start_service
from tests.reliability.checks import assert_consistent

CLIENTS, DURATION_S = 6, 12.0


@pytest.mark.postgres
def test_concurrent_uploads_and_searches_without_errors(make_settings):
    settings = make_settings("postgres")
    service = start_service(settings, workers=2)
    try:
        result = run_load(service.base_url, clients=CLIENTS, duration_s=DURATION_S)
        stored, statuses = stored_count(service.base_url)
        p50, p99 = result.percentile(result.health_ms, 50), result.percentile(result.health_ms, 99)
        print(
            f"{CLIENTS} clients x {DURATION_S:.0f} s: {dict(result.requests)} requests, "
            f"{result.total_errors} errors, {dict(result.throttled)} throttled (429, waited out); "
            f"/healthz p50 {p50:.1f} ms p99 {p99:.1f} ms "
            f"({len(result.health_ms)} probes); accepted {len(result.uploaded_ids)}, stored {stored} {statuses}"
        )
        assert result.total_errors == 0, result.error_samples
        assert result.requests["upload"] > 0 and result.requests["search"] > 0
        assert stored == len(result.uploaded_ids)
        drained = wait_drained(service.base_url, timeout_s=240)
        assert drained is not None, "the workers did not drain the queue"
        _, final = stored_count(service.base_url)
        assert final.get("ready", 0) == stored, final
        assert_consistent(settings)
    finally:
        service.stop()
