"""The scenario of issue 16, against a running API: one client keeps posting the largest allowed query while
another posts small ones; the small client's latencies, every status, and the service's memory are recorded.

Used by ``tests/reliability/test_fairness.py`` (CI size) and ``python -m bench.fairness`` (the figures in
docs/reliability.md).
"""

from __future__ import annotations

import threading
import time
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path

import httpx
import numpy as np
import trimesh


def torus_bytes(vertices: int) -> bytes:
    """A closed torus with ``vertices`` vertices or a few fewer (major × minor sections), as OFF."""
    minor = 100
    mesh = trimesh.creation.torus(1.0, 0.35, major_sections=max(3, vertices // minor), minor_sections=minor)
    return mesh.export(file_type="off").encode()


def tree_rss_mb(pid: int) -> float:
    """Resident memory of ``pid`` and all its descendants, in MB (from /proc)."""
    parents: dict[int, int] = {}
    for entry in Path("/proc").iterdir():
        if entry.name.isdigit():
            try:
                parents[int(entry.name)] = int((entry / "stat").read_text().rsplit(")", 1)[1].split()[1])
            except (OSError, ValueError, IndexError):
                continue
    tree, frontier = {pid}, [pid]
    while frontier:
        parent = frontier.pop()
        children = [p for p, pp in parents.items() if pp == parent and p not in tree]
        tree.update(children)
        frontier.extend(children)
    total_kb = 0
    for member in tree:
        try:
            for line in Path(f"/proc/{member}/status").read_text().splitlines():
                if line.startswith("VmRSS:"):
                    total_kb += int(line.split()[1])
        except OSError:
            continue
    return total_kb / 1024


@dataclass
class ScenarioResult:
    small_latencies_s: list[float] = field(default_factory=list)
    small_statuses: Counter[int] = field(default_factory=Counter)
    big_statuses: Counter[int] = field(default_factory=Counter)
    big_latencies_s: list[float] = field(default_factory=list)
    big_queries: list[dict] = field(default_factory=list)  # the ``query`` of each big search answered 200
    peak_rss_mb: float = 0.0

    def percentile(self, q: float) -> float:
        return float(np.percentile(self.small_latencies_s, q)) if self.small_latencies_s else float("nan")

    def summary(self) -> str:
        return (
            f"small client: {len(self.small_latencies_s)} searches, statuses {dict(self.small_statuses)}, "
            f"p50 {self.percentile(50):.2f} s, p99 {self.percentile(99):.2f} s; big client: statuses "
            f"{dict(self.big_statuses)}, {len(self.big_latencies_s)} answered 200 (median "
            f"{np.median(self.big_latencies_s) if self.big_latencies_s else float('nan'):.1f} s); "
            f"peak RSS of the service's processes {self.peak_rss_mb:.0f} MB"
        )


def run_scenario(
    base_url: str,
    *,
    big: bytes,
    small: bytes,
    seconds: float,
    service_pids: list[int],
    big_headers: dict[str, str] | None = None,
    small_headers: dict[str, str] | None = None,
    big_threads: int = 3,
    small_interval_s: float = 0.5,
) -> ScenarioResult:
    """Run the scenario for ``seconds``; ``service_pids`` are the roots whose process trees' RSS is sampled."""
    result = ScenarioResult()
    lock = threading.Lock()
    deadline = time.monotonic() + seconds

    def post(client: httpx.Client, data: bytes, headers: dict[str, str] | None) -> tuple[httpx.Response, float, float]:
        started = time.monotonic()
        response = client.post("/v1/search", files={"file": ("q.off", data)}, headers=headers or {})
        retry = float(response.headers.get("retry-after", "0") or 0)
        return response, time.monotonic() - started, retry

    def big_client() -> None:
        with httpx.Client(base_url=base_url, timeout=600) as client:
            while time.monotonic() < deadline:
                response, took, retry = post(client, big, big_headers)
                status = response.status_code
                with lock:
                    result.big_statuses[status] += 1
                    if status == 200:
                        result.big_latencies_s.append(took)
                        result.big_queries.append(response.json()["query"])
                if status == 429:
                    time.sleep(min(retry, max(0.0, deadline - time.monotonic())))

    def small_client() -> None:
        with httpx.Client(base_url=base_url, timeout=600) as client:
            while time.monotonic() < deadline:
                started = time.monotonic()
                response, took, _ = post(client, small, small_headers)
                status = response.status_code
                with lock:
                    result.small_statuses[status] += 1
                    if status == 200:
                        result.small_latencies_s.append(took)
                time.sleep(max(0.0, small_interval_s - (time.monotonic() - started)))

    def sample_memory() -> None:
        while time.monotonic() < deadline + 1:
            rss = sum(tree_rss_mb(pid) for pid in service_pids)
            result.peak_rss_mb = max(result.peak_rss_mb, rss)
            time.sleep(0.25)

    threads = [threading.Thread(target=big_client) for _ in range(big_threads)]
    threads += [threading.Thread(target=small_client), threading.Thread(target=sample_memory)]
    for thread in threads:
        thread.start()
        time.sleep(0.1)  # the big client's queries arrive first
    for thread in threads:
        thread.join()
    return result
