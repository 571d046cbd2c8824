"""The realistic library and queries of `bench.scale`: dictionaries learned from perturbed real shapes.

Nothing here is committed or shipped: the meshes are `../shared/data` (research use only), and everything derived
from them is cached under ``artifacts/bench-scale/`` (ignored by git). The cache is keyed by ``REVISION``, the
robust preset's ``params_version`` and the shared set's file list; delete the folder to rebuild.

The library is one deterministic sequence of dictionaries, so a library of N shapes is the first N entries and
the 100k library is a prefix of the 1M one:

1. **real**: the robust dictionary of every shared mesh (400 `watertight07` + 47 `sumner_poses`), described by
   the pipeline exactly as a worker does (`sparseshape.describe`, robust preset);
2. **perturbed**: ``len(VARIANTS)`` perturbed copies of every mesh (a cut part or punched holes from
   `sparseshape.incomplete`, vertex-clustering decimation, edge-flip remeshing with tangential jitter,
   Gaussian noise along the normals; see ``VARIANTS``), each described and learned by the same pipeline;
3. **padding**: entry j takes base set ``(j - n_base) mod n_base`` (one of 1. and 2., round robin) and learns a
   K-SVD dictionary (the robust preset's K-SVD: greedy coding, unused atoms replaced; compiled here, see
   ``_ksvd_small``) from ``PAD_SUBSET`` of its descriptors drawn at random with seed j, in ``PAD_ITERATIONS``
   iterations, initial atoms in an order seeded with j. Distinct, realistic dictionaries (K-SVD of real I-HKS
   descriptors of a perturbed real shape) at ~1 ms each instead of ~0.4 s for a describe. Never random
   matrices.

Queries: every mesh complete (its own descriptors, as /similar would use them) and one incomplete version of
every mesh (parts or holes by turns, strength 1-3 by turns, seeds that no library variant uses), described with
``describe_query`` (robust preset, largest piece); and ``TIMING_QUERIES``: `sumner_poses` meshes subdivided once
(~24k vertices) and described with ``max_descriptors=15000``, for the 15k-descriptor timings.
"""

from __future__ import annotations

import csv
import dataclasses
import hashlib
import multiprocessing
import os
import warnings
from dataclasses import dataclass
from pathlib import Path

import numba
import numpy as np

ROOT = Path(__file__).resolve().parents[1]
DATA = ROOT.parent / "shared" / "data"
CACHE = ROOT / "artifacts" / "bench-scale"
REVISION = 1
CHUNK = 25_000  # library entries per cached file
PAD_SUBSET = 300
PAD_ITERATIONS = 10
PAD_POWER_STEPS = 12
TIMING_DESCRIPTORS = 15_000
# (structural change, its strength, local change): applied in this order to the complete mesh
VARIANTS = (
    ("parts", 1, "noise"),
    ("holes", 1, "flips"),
    (None, 0, "flips+noise"),
    ("parts", 2, "decimate"),
    ("holes", 2, "noise"),
    (None, 0, "decimate+noise"),
)
# sumner_poses meshes (labels.csv order) used as 15k-descriptor timing queries; the last one is cut (parts, 2)
TIMING_QUERIES = ((0, None), (19, None), (38, None), (9, "parts"))


@dataclass(frozen=True)
class Source:
    name: str  # "<set>/<file>"
    label: str
    path: Path


def sources() -> list[Source]:
    """Every shared mesh: watertight07 (1..400), then sumner_poses, each in its labels.csv order."""
    found = []
    for folder in ("watertight07", "sumner_poses"):
        with open(DATA / folder / "labels.csv", newline="") as handle:
            for row in csv.DictReader(handle):
                found.append(Source(f"{folder}/{row['file']}", row["class"], DATA / folder / "meshes" / row["file"]))
    return found


def robust():
    from sparseshape import PRESETS

    return PRESETS["robust"]


def base_key() -> str:
    """Identity of the described base sets and queries: the meshes, the preset's version, the perturbations."""
    names = "\n".join(s.name for s in sources())
    values = [REVISION, robust().version, names, VARIANTS, TIMING_QUERIES]
    return hashlib.sha256(repr(values).encode()).hexdigest()[:12]


def _folder(*parts: str) -> Path:
    folder = CACHE.joinpath(f"r{REVISION}-{base_key()}", *parts)
    folder.mkdir(parents=True, exist_ok=True)
    return folder


def _library_folder() -> Path:
    return _folder(f"library-{CHUNK}-{PAD_SUBSET}-{PAD_ITERATIONS}-{PAD_POWER_STEPS}")


def truth_folder() -> Path:
    """Where `bench.scale` caches exhaustive rankings of this library."""
    return _folder("truth")


# ---- perturbations -----------------------------------------------------------------------------------------


def _edges(faces: np.ndarray) -> np.ndarray:
    return np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]])


def _mean_edge(vertices: np.ndarray, faces: np.ndarray) -> float:
    e = _edges(faces)
    return float(np.linalg.norm(vertices[e[:, 0]] - vertices[e[:, 1]], axis=1).mean())


def _normals(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    import trimesh

    return np.asarray(trimesh.Trimesh(vertices, faces, process=False).vertex_normals)


def add_noise(vertices, faces, rng):
    """Gaussian displacement along the vertex normals, sigma 0.1-0.5 % of the bounding-box diagonal."""
    diagonal = float(np.linalg.norm(vertices.max(0) - vertices.min(0)))
    sigma = rng.uniform(0.001, 0.005) * diagonal
    return vertices + _normals(vertices, faces) * rng.normal(0.0, sigma, (len(vertices), 1)), faces


def decimate(vertices, faces, rng):
    """Vertex clustering on a randomly offset grid of 0.7-0.9 mean edge lengths (each cell's vertices merged to
    their mean; `clean_mesh` then drops the collapsed faces): ~25-45 % fewer vertices, a different sampling."""
    cell = rng.uniform(0.7, 0.9) * _mean_edge(vertices, faces)
    keys = np.floor((vertices + rng.random(3) * cell) / cell).astype(np.int64)
    _, inverse = np.unique(keys, axis=0, return_inverse=True)
    inverse = inverse.reshape(-1)
    n = int(inverse.max()) + 1
    merged = np.zeros((n, 3))
    np.add.at(merged, inverse, vertices)
    merged /= np.bincount(inverse, minlength=n)[:, None]
    return merged, inverse[faces]


def flip_edges(vertices, faces, rng, share: float = 0.3):
    """Remeshing of the connectivity: flip a random ~``share`` of the interior edges (an independent set, no flip
    that would duplicate an edge or fold a triangle), then jitter every vertex in its tangent plane by up to 20 %
    of the mean edge length."""
    faces = faces.copy()
    e = np.sort(_edges(faces), axis=1)
    face_of = np.tile(np.arange(len(faces)), 3)
    order = np.lexsort((e[:, 1], e[:, 0]))
    e, face_of = e[order], face_of[order]
    same = np.all(e[1:] == e[:-1], axis=1)
    pairs = np.flatnonzero(same)  # edge e[i] == e[i+1]: faces face_of[i], face_of[i+1]
    pairs = pairs[rng.random(pairs.size) < share]
    existing = {(int(a), int(b)) for a, b in e}
    used = np.zeros(len(faces), dtype=bool)
    normals = np.cross(vertices[faces[:, 1]] - vertices[faces[:, 0]], vertices[faces[:, 2]] - vertices[faces[:, 0]])
    for i in rng.permutation(pairs):
        f, g = int(face_of[i]), int(face_of[i + 1])
        if used[f] or used[g]:
            continue
        a, b = int(e[i, 0]), int(e[i, 1])
        c = int(next(v for v in faces[f] if v not in (a, b)))
        d = int(next(v for v in faces[g] if v not in (a, b)))
        if c == d or (min(c, d), max(c, d)) in existing:
            continue
        # orient the quad from face f: f = (a, b, c) in its own order -> new faces (a, d, c) and (d, b, c)
        row = list(faces[f])
        k = row.index(a)
        if row[(k + 1) % 3] != b:
            a, b = b, a
        new = np.array([[a, d, c], [d, b, c]])
        n_new = np.cross(vertices[new[:, 1]] - vertices[new[:, 0]], vertices[new[:, 2]] - vertices[new[:, 0]])
        if (n_new @ normals[f] <= 0).any():  # a fold: the quad is not convex this way
            continue
        faces[f], faces[g] = new
        used[f] = used[g] = True
        existing.add((min(c, d), max(c, d)))
    n = _normals(vertices, faces)
    step = rng.uniform(-0.2, 0.2, vertices.shape) * _mean_edge(vertices, faces)
    step -= n * np.einsum("ij,ij->i", step, n)[:, None]
    return vertices + step, faces


LOCAL = {"noise": add_noise, "decimate": decimate, "flips": flip_edges}


def perturbed_mesh(mesh, variant: int, seed: int):
    """The ``VARIANTS[variant]`` copy of ``mesh``, cleaned to its largest component as a stored shape is."""
    from sparseshape.incomplete import make_incomplete
    from sparseshape.mesh import clean_mesh

    style, strength, local = VARIANTS[variant]
    rng = np.random.default_rng(seed)
    vertices, faces = np.asarray(mesh.vertices), np.asarray(mesh.faces)
    if style is not None:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", RuntimeWarning)  # a cut off its target rate is still a cut
            cut = make_incomplete(mesh, strength, seed=seed, style=style)
        vertices, faces = cut.vertices, cut.faces
    for step in local.split("+"):
        vertices, faces = LOCAL[step](vertices, faces, rng)
    return clean_mesh(vertices, faces)


def incomplete_query(mesh, index: int):
    """The incomplete query of mesh ``index``: parts (even) or holes (odd), strength 1-3 by turns, seed
    10_000 + index (library variants use seeds below 10_000), every piece given to ``describe_query``."""
    from sparseshape.incomplete import make_incomplete

    style = "parts" if index % 2 == 0 else "holes"
    strength = 1 + (index // 2) % 3
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        cut = make_incomplete(mesh, strength, seed=10_000 + index, style=style)
    return cut.query_mesh(), f"{style}-{strength}", float(cut.missing_rate)


# ---- one mesh's base sets and queries (run in a pinned child) ---------------------------------------------


def _init_child() -> None:
    from app.runtime import prepare_compute_process

    prepare_compute_process()


def _describe_source(index: int) -> Path:
    """Describe mesh ``index``, its variants and its incomplete query; one cached .npz per mesh."""
    from sparseshape import describe, describe_query, load_mesh

    source = sources()[index]
    out = _folder("base") / f"{index:04d}.npz"
    if out.is_file():
        return out
    params = robust()
    mesh = load_mesh(source.path)
    sets, dictionaries, kinds = [], [], []
    full = describe(mesh, params)
    sets.append(full.descriptors)
    dictionaries.append(full.dictionary)
    kinds.append("complete")
    for variant in range(len(VARIANTS)):
        for attempt in range(3):  # a cut or remesh that leaves too little to describe: another seed
            seed = 1000 * attempt + len(VARIANTS) * index + variant
            try:
                described = describe(perturbed_mesh(mesh, variant, seed), params)
            except Exception:  # noqa: BLE001 - InvalidMeshError, SpectrumError: try the next seed
                continue
            sets.append(described.descriptors)
            dictionaries.append(described.dictionary)
            kinds.append("+".join(str(v) for v in VARIANTS[variant] if v is not None))
            break
    query, query_kind, missing = incomplete_query(mesh, index)
    incomplete = describe_query(query, params)
    offsets = np.cumsum([0] + [len(s) for s in sets])
    np.savez(
        out.with_suffix(".tmp.npz"), descriptors=np.concatenate(sets), offsets=offsets,
        dictionaries=np.stack(dictionaries), kinds=np.array(kinds), query=incomplete.descriptors,
        query_kind=np.array(query_kind), missing_rate=np.array(missing),
    )
    os.replace(out.with_suffix(".tmp.npz"), out)
    return out


def _timing_query(spec: int) -> Path:
    from trimesh.remesh import subdivide

    from sparseshape import describe_query, load_mesh
    from sparseshape.incomplete import make_incomplete
    from sparseshape.mesh import clean_mesh

    position, style = TIMING_QUERIES[spec]
    out = _folder("timing") / f"{spec}.npz"
    if out.is_file():
        return out
    sumner = [s for s in sources() if s.name.startswith("sumner_poses/")]
    mesh = load_mesh(sumner[position].path)
    vertices, faces = subdivide(mesh.vertices, mesh.faces)
    fine = clean_mesh(vertices, faces)
    if style is not None:
        fine = make_incomplete(fine, 2, seed=20_000 + spec, style=style).query_mesh()
    described = describe_query(fine, robust(), max_descriptors=TIMING_DESCRIPTORS)
    np.savez(out.with_suffix(".tmp.npz"), query=described.descriptors, name=np.array(sumner[position].name),
             kind=np.array(style or "complete"))
    os.replace(out.with_suffix(".tmp.npz"), out)
    return out


def _pool(processes: int):
    # A spawned child imports this module, hence numba, before its initializer pins the thread variables; numba
    # then refuses to compile (a cold cache) under a NUMBA_NUM_THREADS that changed after its pool started. The
    # children get the pinned value from the start, in their inherited environment.
    before = os.environ.get("NUMBA_NUM_THREADS")
    os.environ["NUMBA_NUM_THREADS"] = "1"
    try:
        return multiprocessing.get_context("spawn").Pool(processes, initializer=_init_child)
    finally:
        if before is None:
            del os.environ["NUMBA_NUM_THREADS"]
        else:
            os.environ["NUMBA_NUM_THREADS"] = before


def build_base(processes: int = 2) -> None:
    """Describe every mesh's base sets and queries, and the timing queries (cached; ~25 CPU-minutes cold)."""
    n = len(sources())
    todo = [i for i in range(n) if not (_folder("base") / f"{i:04d}.npz").is_file()]
    build_timing_queries(processes)
    if not todo:
        return
    with _pool(processes) as pool:  # the biggest first: the sumner meshes
        for _ in pool.imap_unordered(_describe_source, sorted(todo, reverse=True)):
            pass


def build_timing_queries(processes: int = 2) -> None:
    """Only the 15k-descriptor timing queries (cached; a few minutes cold), which ``bench.scale --synthetic``
    needs without the library."""
    timing = [i for i in range(len(TIMING_QUERIES)) if not (_folder("timing") / f"{i}.npz").is_file()]
    if timing:
        with _pool(processes) as pool:
            for _ in pool.imap_unordered(_timing_query, timing):
                pass


@dataclass(frozen=True)
class Base:
    """Every base set: ``descriptors[offsets[i]:offsets[i + 1]]`` and ``dictionaries[i]`` of set i (the real
    shapes first, then the perturbed copies), the source mesh of each set, and the queries."""

    descriptors: np.ndarray
    offsets: np.ndarray
    dictionaries: np.ndarray
    source_of: np.ndarray
    kinds: np.ndarray
    labels: list[str]
    queries: list[Query]

    @property
    def size(self) -> int:
        return int(self.dictionaries.shape[0])


@dataclass(frozen=True)
class Query:
    name: str  # "<set>/<file> <kind>"
    set: str
    kind: str  # "complete", "parts-2", ...
    descriptors: np.ndarray
    source: int


def load_base() -> Base:
    """The cached base sets, real shapes first (in `sources` order), then every mesh's perturbed copies."""
    found = sources()
    files = [np.load(_folder("base") / f"{i:04d}.npz") for i in range(len(found))]
    real, perturbed = [], []
    for i, data in enumerate(files):
        off = data["offsets"]
        for j in range(len(off) - 1):
            entry = (data["descriptors"][off[j]:off[j + 1]], data["dictionaries"][j], i, str(data["kinds"][j]))
            (real if j == 0 else perturbed).append(entry)
    entries = real + perturbed
    offsets = np.cumsum([0] + [len(e[0]) for e in entries])
    queries = []
    for i, (source, data) in enumerate(zip(found, files, strict=True)):
        folder = source.name.split("/")[0]
        queries.append(Query(f"{source.name} complete", folder, "complete", real[i][0], i))
        kind = str(data["query_kind"])
        queries.append(Query(f"{source.name} {kind}", folder, kind, data["query"], i))
    return Base(
        descriptors=np.concatenate([e[0] for e in entries]), offsets=offsets,
        dictionaries=np.stack([e[1] for e in entries]).astype(np.float32),
        source_of=np.array([e[2] for e in entries]), kinds=np.array([e[3] for e in entries]),
        labels=[s.label for s in found], queries=queries,
    )


def timing_queries() -> list[Query]:
    out = []
    for spec in range(len(TIMING_QUERIES)):
        with np.load(_folder("timing") / f"{spec}.npz") as data:
            out.append(Query(f"{data['name']} x4 {data['kind']}", "sumner_poses", str(data["kind"]),
                             data["query"], -1))
    return out


# ---- padding -----------------------------------------------------------------------------------------------
# The pipeline's K-SVD (`sparseshape.sparse.ksvd`) costs ~3-4 ms per call at this size on a quiet machine, mostly
# Python overhead per iteration: an hour of CPU for 1M, several under load. The padding runs the same algorithm
# compiled in one pass per dictionary: greedy OMP (T = 2) of every signal, then the rank-1 update of each atom over
# its users in atom order (the top eigenvector of E E^T by PAD_POWER_STEPS power steps from the old atom, the
# coefficients E^T u), an unused atom replaced by the worst represented signal: the robust preset's K-SVD (coding
# "greedy", replacement "unused"). `pad_check` compares both on the same subsets.



@numba.njit(cache=True, error_model="numpy")
def _ksvd_small(X, K, iterations, seed):  # pragma: no cover - compiled
    """A (d, K) K-SVD dictionary of the rows of X (n, d), T = 2; initial atoms: distinct rows in a seeded order."""
    n, d = X.shape
    np.random.seed(seed)
    order = np.random.permutation(n)
    D = np.zeros((d, K))
    k = 0
    for i in order:  # initial atoms: rows in random order, no two with |cos| > 0.99
        ok = True
        for j in range(k):
            acc = 0.0
            for t in range(d):
                acc += D[t, j] * X[i, t]
            if abs(acc) > 0.99:
                ok = False
                break
        if ok:
            for t in range(d):
                D[t, k] = X[i, t]
            k += 1
            if k == K:
                break
    while k < K:  # fewer distinct rows than atoms (never on real descriptor sets): random unit atoms
        v = np.random.standard_normal(d)
        D[:, k] = v / np.sqrt(np.sum(v * v))
        k += 1
    support = np.zeros((n, 2), dtype=np.int64)
    coef = np.zeros((n, 2))
    R = np.empty((n, d))
    G = np.empty((K, K))
    c = np.empty(K)
    E = np.empty((n, d))
    M = np.empty((d, d))
    v = np.empty(d)
    w = np.empty(d)
    users = np.empty(n, dtype=np.int64)
    slots = np.empty(n, dtype=np.int64)
    x = np.empty(n)
    for _ in range(iterations):
        for a in range(K):
            for b in range(K):
                acc = 0.0
                for t in range(d):
                    acc += D[t, a] * D[t, b]
                G[a, b] = acc
        for i in range(n):  # greedy OMP, T = 2
            j1 = 0
            for q in range(K):
                acc = 0.0
                for t in range(d):
                    acc += D[t, q] * X[i, t]
                c[q] = acc
                if abs(acc) > abs(c[j1]):
                    j1 = q
            best, j2 = -1.0, -1
            for q in range(K):
                if q != j1 and 1.0 - G[q, j1] * G[q, j1] > 1e-10:
                    r = abs(c[q] - G[q, j1] * c[j1])
                    if r > best:
                        best, j2 = r, q
            support[i, 0] = j1
            if j2 < 0:
                support[i, 1], coef[i, 0], coef[i, 1] = j1, c[j1], 0.0
            else:
                g = G[j1, j2]
                det = 1.0 - g * g
                support[i, 1] = j2
                coef[i, 0] = (c[j1] - g * c[j2]) / det
                coef[i, 1] = (c[j2] - g * c[j1]) / det
            for t in range(d):
                R[i, t] = X[i, t] - coef[i, 0] * D[t, support[i, 0]] - coef[i, 1] * D[t, support[i, 1]]
        for k in range(K):  # atom by atom, each update seeing the previous ones, as K-SVD does
            m = 0
            for i in range(n):
                for s in range(2):
                    if support[i, s] == k and coef[i, s] != 0.0:
                        users[m], slots[m] = i, s
                        m += 1
                        break
            if m == 0:  # unused: the worst represented signal
                worst, worst_r = 0, -1.0
                for i in range(n):
                    r = 0.0
                    for t in range(d):
                        r += R[i, t] * R[i, t]
                    if r > worst_r:
                        worst, worst_r = i, r
                nrm = 0.0
                for t in range(d):
                    nrm += X[worst, t] * X[worst, t]
                for t in range(d):
                    D[t, k] = X[worst, t] / np.sqrt(nrm)
                continue
            for u in range(m):
                i = users[u]
                for t in range(d):
                    E[u, t] = R[i, t] + coef[i, slots[u]] * D[t, k]
            for a in range(d):
                for b in range(a, d):
                    acc = 0.0
                    for u in range(m):
                        acc += E[u, a] * E[u, b]
                    M[a, b] = acc
                    M[b, a] = acc
            for t in range(d):
                v[t] = D[t, k]
            for _power in range(PAD_POWER_STEPS):  # the top eigenvector of E E^T from the old atom
                nrm = 0.0
                for a in range(d):
                    acc = 0.0
                    for b in range(d):
                        acc += M[a, b] * v[b]
                    w[a] = acc
                    nrm += acc * acc
                if not nrm > 0.0:  # E = 0 (its users are reconstructed exactly without it): keep the atom
                    break
                nrm = np.sqrt(nrm)
                for a in range(d):
                    v[a] = w[a] / nrm
            for t in range(d):
                D[t, k] = v[t]
            for u in range(m):
                acc = 0.0
                for t in range(d):
                    acc += E[u, t] * v[t]
                x[u] = acc
                i = users[u]
                coef[i, slots[u]] = acc
                for t in range(d):
                    R[i, t] = E[u, t] - acc * v[t]
    return D


@numba.njit(parallel=True, cache=True, error_model="numpy")
def _pad_kernel(descriptors, offsets, first, count, n_base, subset, K, iterations):  # pragma: no cover - compiled
    d = descriptors.shape[1]
    out = np.empty((count, d, K), dtype=np.float32)
    for e in numba.prange(count):
        j = first + e
        s = (j - n_base) % n_base
        lo, hi = offsets[s], offsets[s + 1]
        np.random.seed(j)
        rows = np.sort(np.random.permutation(hi - lo)[: min(subset, hi - lo)])
        X = np.empty((rows.size, d))
        for r in range(rows.size):
            for t in range(d):
                X[r, t] = descriptors[lo + rows[r], t]
        out[e] = _ksvd_small(X, K, iterations, j).astype(np.float32)
    return out


def pad_block(base: Base, first: int, count: int) -> np.ndarray:
    """Library entries ``first .. first + count - 1``: base dictionaries, then padding (see the module docstring)."""
    block = np.empty((count, *base.dictionaries.shape[1:]), dtype=np.float32)
    real = max(0, min(count, base.size - first))
    block[:real] = base.dictionaries[first:first + real]
    if real < count:
        X = np.ascontiguousarray(base.descriptors, dtype=np.float64)
        block[real:] = _pad_kernel(X, base.offsets, first + real, count - real, base.size, PAD_SUBSET,
                                   base.dictionaries.shape[2], PAD_ITERATIONS)
    return block


def build_library(n_shapes: int, processes: int = 2) -> None:
    """Describe the base (in ``processes`` pinned children), then learn the library's first ``n_shapes`` entries
    in this process (numba's threads), ``CHUNK`` per cached file."""
    build_base(processes)
    chunks = [c for c in range(-(-n_shapes // CHUNK)) if not (_library_folder() / f"{c:03d}.npy").is_file()]
    if not chunks:
        return
    base = load_base()
    for c in chunks:
        out = _library_folder() / f"{c:03d}.npy"
        np.save(out.with_suffix(".tmp.npy"), pad_block(base, c * CHUNK, CHUNK))
        os.replace(out.with_suffix(".tmp.npy"), out)


def pad_check(sets: int = 40, per_set: int = 5) -> dict:
    """The padding K-SVD against the pipeline's (`learn_dictionary`, robust preset, the same subset size and
    iterations) on the same random subsets of base sets: each dictionary's eq. 9 error on the whole base set,
    relative to the base set's own robust dictionary (learned by the pipeline on every descriptor)."""
    from sparseshape import score_many
    from sparseshape.pipeline import learn_dictionary

    base = load_base()
    params = dataclasses.replace(robust(), max_iter=PAD_ITERATIONS)
    picks = np.random.default_rng(0).choice(base.size, sets, replace=False)
    ours, pipeline = [], []
    for s in picks:
        X = base.descriptors[base.offsets[s]:base.offsets[s + 1]].astype(np.float64)
        own = score_many(base.dictionaries[s][None], X)[0]
        rng = np.random.default_rng(int(s))
        for j in range(per_set):
            sub = np.ascontiguousarray(X[np.sort(rng.choice(len(X), min(PAD_SUBSET, len(X)), replace=False))])
            D = np.stack([_ksvd_small(sub, base.dictionaries.shape[2], PAD_ITERATIONS, j),
                          learn_dictionary(sub, dataclasses.replace(params, seed=j)).dictionary])
            errors = score_many(D, X) / own
            ours.append(errors[0])
            pipeline.append(errors[1])
    quantiles = [10, 50, 90]
    return {"sets": sets, "per_set": per_set,
            "padding_error_vs_own": np.percentile(ours, quantiles).round(3).tolist(),
            "pipeline_error_vs_own": np.percentile(pipeline, quantiles).round(3).tolist()}


def library(n_shapes: int) -> tuple[np.ndarray, np.ndarray]:
    """(dictionaries (n_shapes, 10, 12) float32, C-contiguous; source mesh of each entry (n_shapes,))."""
    base = load_base()
    out = np.empty((n_shapes, *base.dictionaries.shape[1:]), dtype=np.float32)
    for c in range(-(-n_shapes // CHUNK)):
        lo, hi = c * CHUNK, min(n_shapes, (c + 1) * CHUNK)
        out[lo:hi] = np.load(_library_folder() / f"{c:03d}.npy", mmap_mode="r")[: hi - lo]
    j = np.arange(n_shapes)
    source = np.where(j < base.size, j, (j - base.size) % base.size)
    return out, base.source_of[source]


if __name__ == "__main__":  # python -m bench.scale_library [N | check]: build the cache for N shapes, or compare
    import json
    import sys

    if sys.argv[1:] == ["check"]:
        print(json.dumps(pad_check()))
    else:
        build_library(int(sys.argv[1]) if len(sys.argv) > 1 else 1_000_000)
