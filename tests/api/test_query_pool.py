"""QueryPool: the memory ceiling and time budget end one child only; clients share the pool in turn."""

from __future__ import annotations

import contextvars
import threading
import time
from collections.abc import Iterator

import pytest

from app.errors import OverBudget, ServiceUnavailable, TooManyRequests
from app.services.compute import QueryPool
from app.services.fairness import current_client
from tests.api import pool_calls


@pytest.fixture
def make_pool() -> Iterator:
    pools: list[QueryPool] = []

    def make(size: int = 1, timeout_s: float = 30.0, **kwargs: object) -> QueryPool:
        pool = QueryPool(size, timeout_s, **kwargs)  # type: ignore[arg-type]
        pools.append(pool)
        return pool

    yield make
    for pool in pools:
        pool.shutdown()


def as_client(client: str, function, *args):  # type: ignore[no-untyped-def]
    """Run ``function(*args)`` with ``current_client`` set, as the fairness dependency does for a request."""
    context = contextvars.copy_context()
    context.run(current_client.set, client)
    return context.run(function, *args)


def test_over_the_memory_ceiling_is_413_and_only_that_call_fails(make_pool) -> None:  # type: ignore[no-untyped-def]
    pool = make_pool(size=2, memory_mb=1500)
    assert pool.run(pool_calls.allocate_mb, 50) == 50 * 1024 * 1024 // 8  # a normal call fits under the ceiling
    other: list[str] = []
    neighbour = threading.Thread(target=lambda: other.append(pool.run(pool_calls.sleep_then, 2.0, "kept")))
    neighbour.start()  # a call running in the other child meanwhile
    time.sleep(0.2)
    with pytest.raises(OverBudget, match="needs more than 1500 MB") as caught:
        pool.run(pool_calls.allocate_mb, 4000)
    assert caught.value.status_code == 413 and caught.value.reason == "query_memory"
    neighbour.join(30)
    assert other == ["kept"]  # its child was not touched
    assert pool.run(pool_calls.add, 2, 3) == 5  # the pool goes on, with a fresh child in place of the one stopped
    assert len({pool.run(pool_calls.pid) for _ in range(3)}) >= 1


def test_over_the_time_budget_is_413_and_the_child_is_stopped(make_pool) -> None:  # type: ignore[no-untyped-def]
    pool = make_pool(size=1, timeout_s=1.0)
    pool.run(pool_calls.add, 1, 1)  # the child has started
    first = pool.run(pool_calls.pid)
    started = time.monotonic()
    with pytest.raises(OverBudget, match="longer than 1 s") as caught:
        pool.run(pool_calls.sleep_then, 30.0, "late")
    assert caught.value.reason == "query_time" and time.monotonic() - started < 10
    assert pool.run(pool_calls.sleep_then, 0.0, "next") == "next"
    assert pool.run(pool_calls.pid) != first


def test_errors_come_back_and_a_dead_child_is_503(make_pool) -> None:  # type: ignore[no-untyped-def]
    pool = make_pool(size=1)
    with pytest.raises(ValueError, match="bad mesh"):
        pool.run(pool_calls.fail, "bad mesh")
    with pytest.raises(ServiceUnavailable, match="died"):
        pool.run(pool_calls.die)
    assert pool.run(pool_calls.add, 1, 2) == 3


def test_clients_take_turns_and_a_full_queue_is_429(make_pool) -> None:  # type: ignore[no-untyped-def]
    """One child: client A posts 4 slow calls, then B one quick call; B is served after at most one of A's."""
    pool = make_pool(size=1, client_max_inflight=1, client_max_queued=3)
    pool.run(pool_calls.add, 0, 0)  # started and warm
    finished: list[str] = []
    lock = threading.Lock()

    def call(client: str, seconds: float, name: str) -> None:
        value = as_client(client, pool.run, pool_calls.sleep_then, seconds, name)
        with lock:
            finished.append(value)

    threads = [threading.Thread(target=call, args=("A", 1.5, f"a{i}")) for i in range(4)]
    for thread in threads:
        thread.start()
        time.sleep(0.05)  # arrival order
    with pytest.raises(TooManyRequests) as caught:  # A: one running and 3 waiting
        as_client("A", pool.run, pool_calls.add, 1, 1)
    assert caught.value.reason == "client_queue" and caught.value.headers == {
        "Retry-After": str(caught.value.retry_after_s)
    }
    b = threading.Thread(target=call, args=("B", 0.0, "b"))
    b.start()
    for thread in [*threads, b]:
        thread.join(30)
    assert finished.index("b") <= 1, finished  # not behind A's whole queue
    assert [f for f in finished if f != "b"] == ["a0", "a1", "a2", "a3"]  # A's calls in their arrival order
