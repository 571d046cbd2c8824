"""Fairness between clients (issue 16): who a request's client is, and a token bucket per client.

A client is its API key when the request carries a valid one, else its address. Searches and uploads take one
token from their client's bucket (``SPARSESHAPE_CLIENT_RATE_PER_S`` refilled per second, ``_BURST`` at most);
an empty bucket is 429 with ``Retry-After``. The client is also set in ``current_client`` for the request, so that
`app.services.compute.QueryPool` can hold each client to its share of the query pool, in arrival order.

Everything here lives in one API process: with several API processes each keeps its own buckets and queues.
"""

from __future__ import annotations

import threading
import time
from collections import OrderedDict
from contextvars import ContextVar
from dataclasses import dataclass

from app.errors import TooManyRequests

current_client: ContextVar[str | None] = ContextVar("sparseshape_client", default=None)

# Rejections counted in /metrics (`app.api.metrics.Metrics.rejections`), each label present from the start.
REJECTION_REASONS = ("client_rate", "client_queue", "query_memory", "query_time")


@dataclass
class _Bucket:
    tokens: float
    updated: float


class TokenBuckets:
    """One token bucket per client: ``rate_per_s`` tokens a second, at most ``burst``; ``rate_per_s`` 0 is no
    limit. At most ``max_clients`` buckets are kept (the least recently used is dropped: a full bucket again)."""

    def __init__(self, rate_per_s: float, burst: int, max_clients: int = 10_000) -> None:
        self.rate_per_s = rate_per_s
        self.burst = burst
        self.max_clients = max_clients
        self._buckets: OrderedDict[str, _Bucket] = OrderedDict()
        self._lock = threading.Lock()

    def take(self, client: str, now: float | None = None) -> None:
        """Take one token for ``client``, or raise ``TooManyRequests`` with the seconds until one is there."""
        if self.rate_per_s <= 0:
            return
        now = time.monotonic() if now is None else now
        with self._lock:
            bucket = self._buckets.pop(client, None) or _Bucket(float(self.burst), now)
            self._buckets[client] = bucket  # most recently used last
            if len(self._buckets) > self.max_clients:
                self._buckets.popitem(last=False)
            bucket.tokens = min(float(self.burst), bucket.tokens + (now - bucket.updated) * self.rate_per_s)
            bucket.updated = now
            if bucket.tokens >= 1.0:
                bucket.tokens -= 1.0
                return
            wait_s = (1.0 - bucket.tokens) / self.rate_per_s
        raise TooManyRequests(
            f"more than {self.rate_per_s:g} searches and uploads a second (bursts of {self.burst}) from this "
            f"client; retry in {wait_s:.1f} s",
            reason="client_rate",
            retry_after_s=wait_s,
        )


def client_of(key_id: str | None, address: str | None) -> str:
    """The fairness key of a request: ``key:<key id>`` for a valid API key, else ``addr:<address>``."""
    if key_id:
        return f"key:{key_id}"
    return f"addr:{address or 'unknown'}"
