"""Peak memory and time of describing one mesh, in a process set up like a query child or a worker (one thread):
the measurement behind the defaults of SPARSESHAPE_QUERY_MEMORY_MB / _JOB_MEMORY_MB (docs/reliability.md).

    .venv/bin/python -m bench.describe_memory VERTICES [CEILING_MB] [query|job]

VERTICES: about this many vertices (a bumped UV sphere; 500000 gives 498,434, 40000 gives 39,202). CEILING_MB:
RLIMIT_AS set after the imports (0: none), to see whether a describe still runs under it. ``query`` runs the
API's ``describe_upload``, ``job`` the worker's ``sparseshape.describe`` (with K-SVD). Prints the address space
after the imports, then ok or MemoryError, the seconds, VmPeak and VmHWM (peak resident), in MB.
"""

from app.runtime import limit_address_space, prepare_compute_process

prepare_compute_process()  # before numpy is imported, as in a query child

import io  # noqa: E402
import sys  # noqa: E402
import time  # noqa: E402

import numpy as np  # noqa: E402
import trimesh  # noqa: E402

from app.mesh_files import MeshLimits  # noqa: E402
from app.services.compute import _warm_up, describe_upload  # noqa: E402
from app.settings import Settings  # noqa: E402


def status_mb(key: str) -> int:
    for line in open("/proc/self/status"):
        if line.startswith(key):
            return int(line.split()[1]) // 1024
    return -1


def bumped_sphere_off(vertices: int) -> bytes:
    side = int(np.sqrt(vertices / 2) / 1.41)
    mesh = trimesh.creation.uv_sphere(radius=1.0, count=[side, 2 * side])
    bumps = 1 + 0.05 * np.sin(5 * mesh.vertices[:, :1]) * np.cos(3 * mesh.vertices[:, 1:2])
    buffer = io.BytesIO()
    trimesh.Trimesh(mesh.vertices * bumps, mesh.faces, process=True).export(buffer, file_type="off")
    return buffer.getvalue()


def main() -> None:
    vertices = int(sys.argv[1])
    ceiling_mb = int(sys.argv[2]) if len(sys.argv) > 2 else 0
    mode = sys.argv[3] if len(sys.argv) > 3 else "query"
    data = bumped_sphere_off(vertices)
    _warm_up()
    params = Settings().params()
    print("vertices", int(data.split(b"\n")[1].split()[0]), "after imports VmSize", status_mb("VmSize"), flush=True)
    limit_address_space(ceiling_mb)
    started = time.perf_counter()
    try:
        if mode == "query":
            describe_upload(data, "off", params, MeshLimits(10**7, 10**7))
        else:
            from sparseshape import describe, load_mesh

            describe(load_mesh(data, "off"), params)
        outcome = "ok"
    except MemoryError:
        outcome = "MemoryError"
    seconds = time.perf_counter() - started
    print(mode, outcome, f"{seconds:.1f} s", "VmPeak", status_mb("VmPeak"), "VmHWM", status_mb("VmHWM"))


if __name__ == "__main__":
    main()
