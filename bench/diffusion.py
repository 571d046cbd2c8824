"""`python -m bench.diffusion`: what the neighbour-graph walk adds to a complete query's ranking.

`app.services.search._diffused_scores` on a synthetic index: S candidates, each linked to 5 others at random
(ids and uint8 affinities as the index holds them), fused scores at random. The walk covers the candidates the
scorer gave a finite distance: every shape up to ``exhaustive_up_to`` (5,000), the cascade's shortlist above (at
least 200; `sparseshape.cascade.CascadeParams`), so these sizes bound it. Median of ``--repeats`` warm calls.

    python -m bench.diffusion                    # 200, 1,000, 5,000 and 20,000 candidates
    python -m bench.diffusion --candidates 5000 --repeats 50
"""

from __future__ import annotations

import argparse
import statistics
import time

import numpy as np

from app.services.search import _diffused_scores
from app.store.index import N_LINKS, IndexSnapshot
from sparseshape.ranking import PRESET_RANKINGS


def synthetic_candidates(size: int, seed: int = 0) -> IndexSnapshot:
    rng = np.random.default_rng(seed)
    ids = np.arange(1, size + 1, dtype=np.int64)
    link_ids = rng.integers(1, size + 1, (size, N_LINKS)).astype(np.int32)
    affinities = np.sort(rng.integers(94, 256, (size, N_LINKS)), axis=1)[:, ::-1].astype(np.uint8)
    unused = np.zeros((size, 0))  # the walk reads only the ids and the links
    return IndexSnapshot(ids, *[unused] * 10, link_ids, affinities, np.ones(size, dtype=bool))


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--candidates", type=int, nargs="*", default=[200, 1000, 5000, 20_000])
    parser.add_argument("--repeats", type=int, default=20)
    args = parser.parse_args(argv)
    ranking = PRESET_RANKINGS["robust"]
    print("| candidates | walk (ms, median) | min | max |\n|---|---|---|---|")
    for size in args.candidates:
        candidates = synthetic_candidates(size)
        scores = np.random.default_rng(1).standard_normal(size)
        scored = np.arange(size)
        _diffused_scores(ranking, candidates, scores, scored)  # warm
        seconds = []
        for _ in range(args.repeats):
            started = time.perf_counter()
            _diffused_scores(ranking, candidates, scores, scored)
            seconds.append(time.perf_counter() - started)
        print(f"| {size:,} | {1000 * statistics.median(seconds):.2f} | {1000 * min(seconds):.2f} | "
              f"{1000 * max(seconds):.2f} |")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
