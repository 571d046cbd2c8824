"""Functions the query-pool tests run in its children (importable by a spawned process)."""

from __future__ import annotations

import os
import time


def add(a: int, b: int) -> int:
    return a + b


def pid() -> int:
    return os.getpid()


def allocate_mb(megabytes: int) -> int:
    import numpy as np

    return int(np.ones(megabytes * 1024 * 1024 // 8).sum())


def sleep_then(seconds: float, value: str) -> str:
    time.sleep(seconds)
    return value


def fail(message: str) -> None:
    raise ValueError(message)


def die() -> None:
    os._exit(3)
