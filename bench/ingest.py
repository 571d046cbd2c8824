"""`python -m bench.ingest`: ingestion per stage, worker scaling with and without thread pinning, search over HTTP.

1. Per-stage seconds of `describe` (load+clean, Laplacian, eigenpairs, I-HKS, partial versions, K-SVD) for
   ~5k/10k/15k/30k-vertex meshes (`bench.meshes.mesh_of_size`), on one core (BLAS and numba pinned to one thread),
   under each preset: `paper` (K-SVD's fixed 1,000 iterations) and `robust` (the service's default: hole capping,
   50 iterations, one partial version of the shape learned too); then what the describe job computes beside it
   (`workers.describe`: the global descriptors complete queries are fused with, the shape distributions of the shape
   and its version, the thumbnail), and ``job_total``, the whole job but its database and blob writes.
2. Throughput (shapes/minute) of 1 and 2 worker processes describing a batch, with the native thread pools pinned
   to one thread per process (what `app.runtime` does) and not pinned (library defaults).
3. `POST /v1/search` over HTTP on localhost: a ~10k-vertex query against 1,200 ready shapes inserted directly
   into a temporary SQLite database (synthetic dictionaries), uvicorn started as in tests/conftest.py, under the
   service's default preset.

    python -m bench.ingest [--sizes 5000 10000 15000 30000] [--presets paper robust] [--batch 4]
                           [--batch-size 5000] [--skip-scaling] [--skip-http]
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from app.runtime import THREAD_VARIABLES  # only os: safe before numpy in the children

ROOT = Path(__file__).resolve().parents[1]


# ---- 1. stages -------------------------------------------------------------------------------------------


def stage_rows(sizes: list[int], repeats: int, presets: list[str]) -> list[dict]:
    import numba
    from threadpoolctl import threadpool_limits

    from bench.meshes import mesh_of_size
    from sparseshape import PRESETS, describe, load_mesh
    from workers.describe import job_extras

    rows = []
    with threadpool_limits(1):
        numba.set_num_threads(1)
        for preset in presets:  # compile / load the kernels of every path (capping, the thumbnail's too)
            warm = load_mesh(mesh_of_size(600).export(file_type="ply"), "ply")
            job_extras(warm, describe(warm, PRESETS[preset]), PRESETS[preset])
        for size, preset in ((size, preset) for size in sizes for preset in presets):
            data = mesh_of_size(size).export(file_type="ply")
            runs = []
            for _ in range(repeats):
                started, cpu = time.perf_counter(), time.process_time()
                mesh = load_mesh(data, "ply")
                load_s = time.perf_counter() - started
                described = describe(mesh, PRESETS[preset])
                total = time.perf_counter() - started
                extras = job_extras(mesh, described, PRESETS[preset]).timings
                # CPU seconds of this (single-threaded) process: what one free core would take, when other
                # processes share the cores and stretch the wall clock
                runs.append({"load+clean": load_s, **described.timings, "total": total, **extras,
                             "job_total": time.perf_counter() - started, "cpu_total": time.process_time() - cpu})
            row = {"preset": preset, "vertices": described.n_vertices, "n_descriptors": described.n_descriptors,
                   "ksvd_iterations": described.ksvd_iterations, "repeats": repeats}
            row.update({k: statistics.median(r[k] for r in runs) for k in runs[0]})
            rows.append(row)
            print(json.dumps(row), file=sys.stderr, flush=True)  # progress: slow on a loaded machine
    return rows


# ---- 2. worker scaling -----------------------------------------------------------------------------------


def _child(size: int, count: int, seed: int) -> None:
    """Describe `count` meshes of ~`size` vertices (what a worker does per job); print seconds as JSON."""
    from bench.meshes import mesh_of_size
    from sparseshape import describe, load_mesh

    datas = [mesh_of_size(size + 37 * (seed + i)).export(file_type="ply") for i in range(count)]
    describe(load_mesh(mesh_of_size(600).export(file_type="ply"), "ply"))  # kernels loaded before the clock
    started, cpu = time.perf_counter(), time.process_time()
    for data in datas:
        describe(load_mesh(data, "ply"))
    print(json.dumps({"seconds": time.perf_counter() - started, "cpu_s": time.process_time() - cpu, "count": count}))


def scaling_rows(batch: int, size: int) -> list[dict]:
    rows = []
    for pinned in (True, False):
        env = {k: v for k, v in os.environ.items() if k not in THREAD_VARIABLES}
        if pinned:
            from app.runtime import pin_environment

            pin_environment(env)
        env["PYTHONPATH"] = os.pathsep.join([str(ROOT), env.get("PYTHONPATH", "")]).rstrip(os.pathsep)
        for processes in (1, 2):
            shares = [batch // processes + (1 if i < batch % processes else 0) for i in range(processes)]
            started = time.perf_counter()
            children = [
                subprocess.Popen(
                    [sys.executable, "-m", "bench.ingest", "--child", str(size), str(n), str(i)],
                    env=env, cwd=ROOT, stdout=subprocess.PIPE,
                )
                for i, n in enumerate(shares)
            ]
            outputs = [json.loads(c.communicate()[0].decode().strip().splitlines()[-1]) for c in children]
            wall = time.perf_counter() - started
            busy = max(o["seconds"] for o in outputs)  # the describing only (no start-up or mesh building)
            print(json.dumps({"pinned": pinned, "processes": processes, "seconds": busy}), file=sys.stderr,
                  flush=True)
            rows.append({"pinned": pinned, "processes": processes, "batch": batch, "vertices": size,
                         "seconds": busy, "wall_s": wall, "shapes_per_min": 60 * batch / busy,
                         "cpu_s": sum(o["cpu_s"] for o in outputs),
                         "s_per_shape_per_process": statistics.mean(o["seconds"] / o["count"] for o in outputs)})
    return rows


# ---- 3. search over HTTP ---------------------------------------------------------------------------------


def _settings_env(settings) -> dict[str, str]:
    env = {k: v for k, v in os.environ.items() if not k.startswith("SPARSESHAPE_")} | settings.environment()
    env["PYTHONPATH"] = os.pathsep.join([str(ROOT), env.get("PYTHONPATH", "")]).rstrip(os.pathsep)
    return env


def _insert_ready_shapes(settings, n_shapes: int) -> None:
    from sqlalchemy.orm import Session

    from app.store.db import make_engine
    from app.store.models import Shape, ShapeStatus
    from app.store.repositories import ShapeRepository
    from bench.search import learned_dictionaries, perturbed

    version = settings.params().version
    bases, _ = learned_dictionaries(max_iter=100, n_shared=2)
    dictionaries = perturbed(bases, n_shapes)
    engine = make_engine(settings)
    with Session(engine) as session:
        repository = ShapeRepository(session)
        for i in range(n_shapes):
            shape = Shape(name=f"synthetic-{i}", label=f"class-{i % 20}", sha256=f"{i:064x}",
                          filename=f"synthetic-{i}.ply", format="ply", size_bytes=0, file_key=f"none-{i}",
                          status=ShapeStatus.READY, params_version=version, n_vertices=0, n_faces=0)
            session.add(shape)
            session.flush()
            repository.put_dictionary(shape.id, version, dictionaries[i], None)
        session.commit()
    engine.dispose()


def http_rows(n_shapes: int, query_vertices: int, repeats: int) -> list[dict]:
    import httpx

    from app.settings import Settings
    from app.store.migrate import upgrade
    from bench.meshes import mesh_of_size

    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        settings = Settings(data_dir=Path(tmp), log_level="WARNING", index_refresh_s=0.2, query_pool_size=1)
        upgrade(settings)
        _insert_ready_shapes(settings, n_shapes)
        import socket

        with socket.socket() as sock:
            sock.bind(("127.0.0.1", 0))
            port = sock.getsockname()[1]
        api = subprocess.Popen(
            [sys.executable, "-m", "uvicorn", "--factory", "app.main:create_app", "--host", "127.0.0.1",
             "--port", str(port), "--log-level", "warning"],
            env=_settings_env(settings), cwd=ROOT,
        )
        try:
            client = httpx.Client(base_url=f"http://127.0.0.1:{port}", timeout=300)
            deadline = time.monotonic() + 120
            while True:
                try:
                    if client.get("/readyz", timeout=2).status_code == 200:
                        break
                except httpx.TransportError:
                    pass
                if time.monotonic() > deadline or api.poll() is not None:
                    raise RuntimeError("the API did not become ready")
                time.sleep(0.2)
            data = mesh_of_size(query_vertices).export(file_type="ply")
            for attempt in range(repeats + 1):  # the first warms the query process (imports, kernels)
                started = time.perf_counter()
                response = client.post("/v1/search", files={"file": ("query.ply", data)}, params={"top_k": 10})
                wall = time.perf_counter() - started
                response.raise_for_status()
                body = response.json()
                if body["database_size"] != n_shapes:
                    raise RuntimeError(f"the index holds {body['database_size']} shapes, not {n_shapes}")
                rows.append({"warm": attempt > 0, "http_s": wall, **{f"{k}_s": v / 1000
                             for k, v in body["timing_ms"].items()},
                             "descriptors": body["query"]["descriptors"], "vertices": body["query"]["vertices"]})
            client.close()
        finally:
            api.terminate()
            api.wait(timeout=30)
    return rows


# ---- main ------------------------------------------------------------------------------------------------


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--sizes", type=int, nargs="*", default=[5000, 10_000, 15_000, 30_000])
    parser.add_argument("--presets", nargs="*", default=["paper", "robust"], help="default: paper robust")
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--batch", type=int, default=4, help="meshes per scaling run")
    parser.add_argument("--batch-size", type=int, default=5000, help="vertices per batch mesh")
    parser.add_argument("--skip-scaling", action="store_true")
    parser.add_argument("--skip-http", action="store_true")
    parser.add_argument("--http-shapes", type=int, default=1200)
    parser.add_argument("--json", action="store_true")
    parser.add_argument("--child", nargs=3, type=int, help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.child:
        _child(*args.child)
        return
    load_start = os.getloadavg()[0]
    result: dict = {"nproc": os.cpu_count(), "load_1min": load_start}
    result["stages"] = stage_rows(args.sizes, args.repeats, args.presets) if args.sizes else []
    result["scaling"] = [] if args.skip_scaling else scaling_rows(args.batch, args.batch_size)
    result["http"] = [] if args.skip_http else http_rows(args.http_shapes, 10_000, args.repeats)
    result["load_1min_end"] = os.getloadavg()[0]
    if args.json:
        print(json.dumps(result))
        return
    print(f"# bench.ingest: {result['nproc']} CPUs, load {load_start:.1f} -> {result['load_1min_end']:.1f}")
    if result["stages"]:
        keys = ["load+clean", "laplacian", "eigenpairs", "global", "descriptors", "versions", "ksvd", "total", "bof",
                "distribution", "thumbnail", "job_total", "cpu_total"]
        print(f"{'preset':>7} {'vertices':>8} {'desc':>6} {'iters':>5} " + " ".join(f"{k:>11}" for k in keys)
              + "   (median s, 1 thread)")
        for r in result["stages"]:
            print(f"{r['preset']:>7} {r['vertices']:>8} {r['n_descriptors']:>6} {r['ksvd_iterations']:>5} "
                  + " ".join(f"{r.get(k, 0.0):>11.3f}" for k in keys))
    for r in result["scaling"]:
        print(f"pinned={r['pinned']!s:<5} processes={r['processes']} batch={r['batch']}x{r['vertices']}: "
              f"{r['seconds']:.2f} s, {r['shapes_per_min']:.1f} shapes/min, "
              f"{r['s_per_shape_per_process']:.2f} s/shape in each process, {r['cpu_s']:.1f} CPU s in all")
    for r in result["http"]:
        print(f"POST /v1/search ({'warm' if r['warm'] else 'cold'}): HTTP {r['http_s']:.3f} s; server total "
              f"{r['total_s']:.3f} s, describe {r['describe_s']:.3f} s, score {r['score_s']:.3f} s "
              f"({r['descriptors']} descriptors)")


if __name__ == "__main__":
    main()
