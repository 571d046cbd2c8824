"""Describe time and peak memory of one upload with the compute budget off and on (issue 16 part 1): the figures
behind the default of SPARSESHAPE_VERTEX_BUDGET (docs/reliability.md).

    .venv/bin/python -m bench.describe_budget --sizes 10000 100000 --budgets 0 20000 [--mode job|query]
        [--mesh uvsphere|torus]

Every (size, budget) case runs in a fresh process set up like a worker or a query child (one thread, kernels
warmed up first), so the peaks are that case's alone. ``job`` is a worker's describe job without the database:
parse and clean, the budget (`sparseshape.budget`), ``describe`` (spectrum, I-HKS, K-SVD), the bag-of-features
and the thumbnail. ``query`` is the API's ``describe_upload`` under the same budget. Meshes: ``uvsphere`` is
`bench.describe_memory`'s bumped UV sphere (the 500k figure before the budget was measured on it), ``torus``
`bench.meshes.mesh_of_size`. Columns: vertices of the upload and described, seconds of the budget's
simplification, seconds of everything (parse to thumbnail) on the wall clock and in CPU time (the process runs
one thread, so CPU seconds are what the case costs on one core of its own, whatever else the machine runs), VmHWM
(peak resident) and VmPeak (peak address space) in MB.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys


def one_case(size: int, budget: int, mode: str, mesh_kind: str) -> dict[str, float]:
    from app.runtime import prepare_compute_process

    prepare_compute_process()  # one BLAS/numba thread, before numpy is imported, as in a worker or query child
    import io
    import time

    from bench.describe_memory import bumped_sphere_off, status_mb
    from bench.meshes import mesh_of_size

    if mesh_kind == "uvsphere":
        data = bumped_sphere_off(size)
    else:
        buffer = io.BytesIO()
        mesh_of_size(size).export(buffer, file_type="off")
        data = buffer.getvalue()

    from app.mesh_files import MeshLimits
    from app.services.compute import describe_upload
    from app.settings import Settings
    from sparseshape import describe, load_mesh
    from sparseshape.budget import apply_vertex_budget
    from workers.describe import global_features_or_none, render_thumbnail_or_none, warm_up

    params = Settings().params()
    warm_up(params)
    started, cpu_started = time.perf_counter(), time.process_time()
    if mode == "query":
        described = describe_upload(data, "off", params, MeshLimits(10**7, 10**7, budget))
        uploaded = described.info.simplified_from_vertices or described.info.vertices
        kept = described.info.vertices
        simplify_s = described.info.timings.get("simplify", 0.0) if described.info.timings else 0.0
    else:
        mesh = load_mesh(data, "off")
        simplifying = time.perf_counter()
        budgeted = apply_vertex_budget(mesh, budget, band_rings=params.boundary_rings)
        simplify_s = time.perf_counter() - simplifying
        uploaded, kept = mesh.n_vertices, budgeted.mesh.n_vertices
        del mesh
        description = describe(budgeted.mesh, params)
        global_features_or_none(budgeted.mesh, description, params)
        render_thumbnail_or_none(budgeted.mesh.vertices, budgeted.mesh.faces)
    return {
        "uploaded": uploaded,
        "described": kept,
        "simplify_s": simplify_s,
        "total_s": time.perf_counter() - started,
        "cpu_s": time.process_time() - cpu_started,
        "hwm_mb": status_mb("VmHWM"),
        "peak_mb": status_mb("VmPeak"),
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--sizes", type=int, nargs="+", default=[10_000, 100_000])
    parser.add_argument("--budgets", type=int, nargs="+", default=[0, 20_000], help="0: budget off")
    parser.add_argument("--mode", choices=("job", "query"), default="job")
    parser.add_argument("--mesh", choices=("uvsphere", "torus"), default="uvsphere")
    parser.add_argument("--one", nargs=2, type=int, metavar=("SIZE", "BUDGET"), help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.one:
        print(json.dumps(one_case(args.one[0], args.one[1], args.mode, args.mesh)))
        return
    print(f"mode {args.mode}, mesh {args.mesh}")
    print(f"{'budget':>7s} {'uploaded':>9s} {'described':>9s} {'simplify s':>10s} {'total s':>8s} {'CPU s':>7s} "
          f"{'VmHWM MB':>8s} {'VmPeak MB':>9s}")
    for size in args.sizes:
        for budget in args.budgets:
            command = [sys.executable, "-m", "bench.describe_budget", "--mode", args.mode, "--mesh", args.mesh,
                       "--one", str(size), str(budget)]
            output = subprocess.run(command, check=True, capture_output=True, text=True).stdout
            row = json.loads(output.strip().splitlines()[-1])
            print(f"{budget or 'off':>7} {row['uploaded']:9d} {row['described']:9d} {row['simplify_s']:10.2f} "
                  f"{row['total_s']:8.1f} {row['cpu_s']:7.1f} {row['hwm_mb']:8d} {row['peak_mb']:9d}", flush=True)


if __name__ == "__main__":
    main()
