"""`python -m bench.bridging`: what joining a query's pieces by tubes (`Params.bridge_share`) costs its description.

The query is the bumpy torus of `bench.meshes` (about 10k vertices) cut in two by two opposite sectors, together
10, 20 and 30 % of the area: two halves, each with two boundary loops. It is described by `describe_query` under
`robust` (``bridge_share=0.1``: both halves joined by one tube, the two loops left capped) and under `robust` with
``bridge_share=None`` (its largest half only, capped, as before `r1-14e60978bcb1`); the complete torus, connected,
is described once per repeat for scale. The variants are interleaved, repeat by repeat, so a machine that slows
down mid-run slows all alike; the table gives the median over repeats of the bridging stage, the eigen solve and
the whole description, with the rows described. BLAS is pinned to one thread (one worker core).
"""

from __future__ import annotations

import argparse
import json
import statistics
from dataclasses import replace

import numpy as np
from threadpoolctl import threadpool_limits

from bench.meshes import bumpy_torus
from sparseshape import PRESETS, describe_query
from sparseshape.mesh import Mesh, clean_mesh, triangle_areas

VARIANTS = {"largest piece": replace(PRESETS["robust"], bridge_share=None), "bridged": PRESETS["robust"]}


def cut_in_two(mesh: Mesh, missing: float) -> Mesh:
    """The torus without two opposite sectors around its axis that hold `missing` of its area between them."""
    centroids = mesh.vertices[mesh.faces].mean(axis=1)
    angle = np.abs(np.arctan2(centroids[:, 1], centroids[:, 0]))  # 0 .. pi, symmetric about the x axis
    distance = np.minimum(angle, np.pi - angle)  # to the nearer of the cuts at 0 and pi
    areas = triangle_areas(mesh.vertices, mesh.faces)
    order = np.argsort(distance)
    removed = order[: np.searchsorted(np.cumsum(areas[order]), missing * areas.sum())]
    kept = np.setdiff1d(np.arange(len(mesh.faces)), removed)
    return clean_mesh(mesh.vertices, mesh.faces[kept], keep="pieces")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--json", action="store_true", help="print one JSON object instead of a table")
    args = parser.parse_args()
    torus = bumpy_torus(10_000)
    complete = clean_mesh(torus.vertices, torus.faces)
    rows = []
    with threadpool_limits(1):
        whole = [describe_query(complete, PRESETS["robust"]) for _ in range(args.repeats)]
        rows.append({
            "missing": "0 %", "vertices": complete.n_vertices, "variant": "complete", "rows": len(whole[0].descriptors),
            "bridging_s": 0.0, "eigenpairs_s": statistics.median(d.timings["eigenpairs"] for d in whole),
            "total_s": statistics.median(sum(d.timings.values()) for d in whole),
        })
        for missing in (0.1, 0.2, 0.3):
            query = cut_in_two(complete, missing)
            seconds: dict[str, dict[str, list[float]]] = {
                name: {"bridging": [], "eigenpairs": [], "total": []} for name in VARIANTS
            }
            described_rows = {}
            for _ in range(args.repeats):
                for name, params in VARIANTS.items():
                    described = describe_query(query, params)
                    timings = described.timings
                    for stage in ("bridging", "eigenpairs"):
                        seconds[name][stage].append(timings.get(stage, 0.0))
                    seconds[name]["total"].append(sum(timings.values()))
                    described_rows[name] = len(described.descriptors)
            for name in VARIANTS:
                rows.append({
                    "missing": f"{round(100 * missing)} %", "vertices": query.n_vertices, "variant": name,
                    "rows": described_rows[name],
                    **{f"{stage}_s": statistics.median(values) for stage, values in seconds[name].items()},
                })
    if args.json:
        print(json.dumps({"rows": rows, "repeats": args.repeats}, indent=2))
        return
    print(f"| missing | vertices | variant | rows | bridging (s) | eigenpairs (s) | describe (s) |"
          f"   median of {args.repeats}, one thread")
    print("|---|---|---|---|---|---|---|")
    for row in rows:
        print(f"| {row['missing']} | {row['vertices']} | {row['variant']} | {row['rows']} | {row['bridging_s']:.3f} | "
              f"{row['eigenpairs_s']:.3f} | {row['total_s']:.3f} |")


if __name__ == "__main__":
    main()
