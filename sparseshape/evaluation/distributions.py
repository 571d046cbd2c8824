"""The D2 shape distribution of every database shape (`sparseshape.distribution`), run in worker processes.

Apart from `sparseshape.evaluation.tasks` on purpose: the cache keys descriptors by the source of the modules that
compute them (`sparseshape.evaluation.cache`), and a global descriptor added to the fusion must not re-describe.
"""

from __future__ import annotations

import numpy as np

from sparseshape.distribution import d2_or_none
from sparseshape.errors import ShapeError
from sparseshape.evaluation.cache import cache_file, entry_key, load, save
from sparseshape.mesh import load_mesh


def d2_task(path: str, sha256: str, key: str, cache: str | None) -> np.ndarray | None:
    """The D2 histogram of the mesh at ``path`` as the database task loads it, or None where it has none."""
    file = cache_file(cache, "distributions", entry_key(key, sha256))
    stored = load(file)
    if stored is not None:
        return None if stored["d2"].size == 0 else stored["d2"]
    try:
        mesh = load_mesh(path)
    except ShapeError:
        return None
    histogram = d2_or_none(mesh.vertices, mesh.faces)
    save(file, {"d2": np.zeros(0, dtype=np.uint8) if histogram is None else histogram})
    return histogram
