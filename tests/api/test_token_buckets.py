"""TokenBuckets: a burst, then the rate; one bucket per client; bounded memory; rate 0 is off."""

from __future__ import annotations

import pytest

from app.errors import TooManyRequests
from app.services.fairness import TokenBuckets, client_of


def test_a_burst_then_the_rate_per_client() -> None:
    buckets = TokenBuckets(rate_per_s=2.0, burst=3)
    for _ in range(3):
        buckets.take("a", now=0.0)
    with pytest.raises(TooManyRequests) as caught:
        buckets.take("a", now=0.0)
    assert caught.value.status_code == 429 and caught.value.reason == "client_rate"
    assert caught.value.headers == {"Retry-After": "1"}  # 0.5 s to the next token, rounded up
    buckets.take("b", now=0.0)  # another client is not affected
    buckets.take("a", now=0.5)  # one token back after 1 / rate seconds
    with pytest.raises(TooManyRequests):
        buckets.take("a", now=0.5)
    for _ in range(3):
        buckets.take("a", now=100.0)  # refilled, but never above the burst
    with pytest.raises(TooManyRequests):
        buckets.take("a", now=100.0)


def test_memory_is_bounded_and_rate_zero_is_off() -> None:
    buckets = TokenBuckets(rate_per_s=1.0, burst=1, max_clients=2)
    for client in ("a", "b", "c"):
        buckets.take(client, now=0.0)
    buckets.take("a", now=0.0)  # "a" was dropped as least recently used: a full bucket again
    off = TokenBuckets(rate_per_s=0.0, burst=1)
    for _ in range(100):
        off.take("a", now=0.0)


def test_client_keys() -> None:
    assert client_of("abc123", "10.0.0.1") == "key:abc123"
    assert client_of(None, "10.0.0.1") == "addr:10.0.0.1"
    assert client_of(None, None) == "addr:unknown"
