"""`python -m bench.capping`: what each cap (fairing x triangulation) costs a partial ~10k-vertex query.

The query is the bumpy sphere of `bench.core` (10,242 vertices) with 4 holes punched to 10, 20 and 30 % missing
(`sparseshape.incomplete`, the evaluation's own holes), its largest piece described by `describe_query`
under the `robust` preset with each `cap_fairing` and `cap_rings`. The variants are interleaved, repeat by repeat,
so a machine that slows down mid-run slows all alike; the table gives the median over repeats of the capping stage,
the eigen solve and the whole description, and the cap's vertices. BLAS is pinned to one thread (one worker core).
"""

from __future__ import annotations

import argparse
import json
import statistics
from dataclasses import replace

from threadpoolctl import threadpool_limits

from bench.meshes import bumpy_sphere
from sparseshape import PRESETS, describe_query
from sparseshape.capping import CAP_RINGS, FAIRINGS, cap_holes
from sparseshape.incomplete import make_incomplete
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
            variants = [(fairing, rings) for fairing in FAIRINGS for rings in CAP_RINGS]
            seconds: dict[tuple[str, str], dict[str, list[float]]] = {
                v: {"capping": [], "eigenpairs": [], "total": []} for v in variants
            }
            for _ in range(args.repeats):
                for fairing, rings in variants:
                    params = replace(PRESETS["robust"], cap_fairing=fairing, cap_rings=rings)
                    timings = describe_query(holes, params).timings
                    for stage in ("capping", "eigenpairs"):
                        seconds[fairing, rings][stage].append(timings[stage])
                    seconds[fairing, rings]["total"].append(sum(timings.values()))
            for fairing, rings in variants:
                capped = cap_holes(holes.vertices, holes.faces, fairing=fairing, rings=rings)
                rows.append({
                    "missing": f"{10 * strength} %", "vertices": holes.n_vertices, "fairing": fairing,
                    "rings": rings, "cap_vertices": int(capped.cap_vertices.sum()),
                    **{f"{stage}_s": statistics.median(values) for stage, values in seconds[fairing, rings].items()},
                })
    if args.json:
        print(json.dumps({"rows": rows, "repeats": args.repeats}, indent=2))
        return
    print(f"| missing | vertices | fairing | rings | cap vertices | capping (s) | eigenpairs (s) | describe (s) |"
          f"   median of {args.repeats}, one thread")
    print("|---|---|---|---|---|---|---|---|")
    for row in rows:
        print(f"| {row['missing']} | {row['vertices']} | {row['fairing']} | {row['rings']} | {row['cap_vertices']} | "
              f"{row['capping_s']:.3f} | {row['eigenpairs_s']:.3f} | {row['total_s']:.3f} |")


if __name__ == "__main__":
    main()
