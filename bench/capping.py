"""`python -m bench.capping`: what each cap fairing costs when a partial query of ~10k vertices is described.

The query is the bumpy sphere of `bench.core` (10,242 vertices) with 4 holes punched to 10, 20 and 30 % missing
(`sparseshape.evaluation.incomplete`, the evaluation's own holes), its largest piece described by `describe_query`
under the `robust` preset with each `cap_fairing`. The fairings are interleaved, repeat by repeat, so a machine
that slows down mid-run slows both alike; the table gives the median over repeats of the capping stage and of the
whole description. BLAS is pinned to one thread (one worker core).
"""

from __future__ import annotations

import argparse
import json
import statistics
from dataclasses import replace

from threadpoolctl import threadpool_limits

from bench.meshes import bumpy_sphere
from sparseshape import PRESETS, describe_query
from sparseshape.capping import FAIRINGS
from sparseshape.evaluation.incomplete import make_incomplete
from sparseshape.mesh import clean_mesh


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--json", action="store_true", help="print one JSON object instead of a table")
    args = parser.parse_args()
    sphere = bumpy_sphere(5)
    complete = clean_mesh(sphere.vertices, sphere.faces)
    rows = []
    with threadpool_limits(1):
        for strength in (1, 2, 3):
            holes = make_incomplete(complete, strength, seed=0, style="holes").query_mesh(keep="largest")
            seconds: dict[str, dict[str, list[float]]] = {f: {"capping": [], "total": []} for f in FAIRINGS}
            for _ in range(args.repeats):
                for fairing in FAIRINGS:
                    described = describe_query(holes, replace(PRESETS["robust"], cap_fairing=fairing))
                    seconds[fairing]["capping"].append(described.timings["capping"])
                    seconds[fairing]["total"].append(sum(described.timings.values()))
            for fairing in FAIRINGS:
                rows.append({
                    "missing": f"{10 * strength} %", "vertices": holes.n_vertices, "fairing": fairing,
                    "capping_s": statistics.median(seconds[fairing]["capping"]),
                    "describe_s": statistics.median(seconds[fairing]["total"]),
                })
    if args.json:
        print(json.dumps({"rows": rows, "repeats": args.repeats}, indent=2))
        return
    print(f"| missing | vertices | fairing | capping (s) | describe (s) |   median of {args.repeats}, one thread")
    print("|---|---|---|---|---|")
    for row in rows:
        print(f"| {row['missing']} | {row['vertices']} | {row['fairing']} | {row['capping_s']:.3f} | "
              f"{row['describe_s']:.3f} |")


if __name__ == "__main__":
    main()
