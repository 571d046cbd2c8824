"""Issue 16's scenario, measured: one client keeps posting the largest allowed query while another posts a small
one every half second; prints the small client's p50/p99 with and without the fairness rules.

    .venv/bin/python -m bench.fairness [--seconds 60] [--max-vertices 20000] [--pool-size 2] [--vertex-budget N]

"with": the two clients use different API keys (their own queues; one query of each in flight at once).
"without": both anonymous from one address, so they are one client to the rules and share its arrival order,
which is how every query waited before issue 16 (one FIFO for all). Each case starts a fresh API (SQLite, no
worker) and runs the same load. ``--vertex-budget`` (default: the setting's default; 0: off) is the compute budget
the big query is simplified to before it is described (`sparseshape.budget`).
"""

from __future__ import annotations

import argparse
import tempfile
from pathlib import Path

from app.settings import Settings
from app.store.migrate import upgrade
from tests.conftest import mesh_bytes, start_service
from tests.reliability.scenario import run_scenario, torus_bytes

KEYS = ("ssk_benchbig_0123456789abcdef", "ssk_benchsmall_0123456789abcdef")


def run_case(fair: bool, args: argparse.Namespace) -> str:
    with tempfile.TemporaryDirectory(prefix="bench-fairness-") as tmp:
        settings = Settings(
            data_dir=Path(tmp),
            max_vertices=args.max_vertices,
            max_faces=2 * args.max_vertices,
            query_pool_size=args.pool_size,
            client_max_inflight=1 if fair else args.pool_size,
            client_max_queued=8,
            api_keys=list(KEYS),
            query_timeout_s=600.0,
            log_level="WARNING",
            vertex_budget=args.vertex_budget,
        )
        upgrade(settings)
        service = start_service(settings, workers=0)
        try:
            result = run_scenario(
                service.base_url,
                big=torus_bytes(args.max_vertices),
                small=mesh_bytes("sphere", 2),
                seconds=args.seconds,
                service_pids=[service.api.pid],
                big_headers={"Authorization": f"Bearer {KEYS[0]}"} if fair else None,
                small_headers={"Authorization": f"Bearer {KEYS[1]}"} if fair else None,
                big_threads=args.big_threads,
            )
        finally:
            service.stop()
    label = "with" if fair else "without"
    return (
        f"{label:8s} {result.percentile(50):8.2f} {result.percentile(99):8.2f} {len(result.small_latencies_s):6d}"
        f" {dict(result.small_statuses)!s:14s} {dict(result.big_statuses)!s:22s} {result.peak_rss_mb:8.0f}"
    )


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--seconds", type=float, default=60.0)
    parser.add_argument("--max-vertices", type=int, default=20_000)
    parser.add_argument("--pool-size", type=int, default=2)
    parser.add_argument("--big-threads", type=int, default=3, help="the big client's concurrent posts")
    parser.add_argument("--vertex-budget", type=int, default=Settings().vertex_budget, help="0: no budget")
    parser.add_argument("--only", choices=("with", "without"), default=None, help="run one case only")
    args = parser.parse_args()
    cases = [fair for fair in (False, True) if args.only is None or args.only == ("with" if fair else "without")]
    rows = [run_case(fair, args) for fair in cases]
    print(f"pool {args.pool_size}, big query {args.max_vertices} vertices x {args.big_threads}, budget "
          f"{args.vertex_budget or 'off'}, {args.seconds:g} s")
    print("rules     p50 s    p99 s  small  small statuses  big statuses           peak MB")
    for row in rows:
        print(row)


if __name__ == "__main__":
    main()
