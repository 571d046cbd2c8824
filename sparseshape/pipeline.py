"""From a cleaned mesh to its I-HKS descriptors and K-SVD dictionary, under one explicit parameter set."""

from __future__ import annotations

import hashlib
import json
import time
from dataclasses import asdict, dataclass, field, fields, replace

import numpy as np

from sparseshape.capping import cap_holes
from sparseshape.descriptors import ihks
from sparseshape.errors import InvalidMeshError
from sparseshape.mesh import Mesh, grow_mask
from sparseshape.sampling import farthest_point_subset
from sparseshape.spectrum import LAPLACIAN_KINDS, eigenpairs, laplacian

# Bump when the code's meaning of a parameter set changes, so stored results are recomputed.
ALGORITHM_REVISION = 1

# A mesh this small has no meaningful spectrum of 100 eigenpairs; reject it rather than describe noise.
MIN_VERTICES = 20


@dataclass(frozen=True)
class Params:
    """Every parameter of the method. Defaults are the paper's (§5.1).

    Attributes
    ----------
    preset : str
        Name of the preset these came from (a label only; not part of `version`).
    n_eigenpairs : int
        Laplace-Beltrami eigenpairs used for the HKS (paper: 100).
    n_times : int
        Dimension of an I-HKS descriptor (paper: 10).
    time_window : float
        Share of ``[t_min, t_max]`` the times span (paper: 1/10).
    boundary_rings : int
        Edge rings around boundary vertices whose descriptors are excluded, beyond the boundary itself (paper: 1).
    n_atoms : int
        Dictionary size (paper: 12).
    sparsity : int
        OMP sparsity T for learning and for scoring (paper: 2).
    max_iter : int
        K-SVD iterations (paper: 1000).
    tolerance : float
        K-SVD stops early when the mean training error improves by less than this, relatively, for a few
        iterations in a row (see `sparseshape.sparse.ksvd`). The paper runs a fixed 1000 iterations, so the
        default is 0 (never stop early): with 1e-6, K-SVD stopped after about 50 iterations.
    seed : int
        Seed of K-SVD's initial atoms.
    laplacian : {"robust", "cotangent"}
    coding : {"greedy", "exact"}
        Sparse coding used for scoring: greedy OMP (paper) or the best support by enumeration (T <= 2).
    cap_holes : bool
        Close boundary loops with a smooth cap before computing the spectrum (not in the paper; see
        `sparseshape.capping`). The caps' vertices never contribute descriptors.
    """

    preset: str = "paper"
    n_eigenpairs: int = 100
    n_times: int = 10
    time_window: float = 0.1
    boundary_rings: int = 1
    n_atoms: int = 12
    sparsity: int = 2
    max_iter: int = 1000
    tolerance: float = 0.0
    seed: int = 0
    laplacian: str = "robust"
    coding: str = "greedy"
    cap_holes: bool = False

    def __post_init__(self) -> None:
        checks = [
            (self.n_eigenpairs >= 3, "n_eigenpairs must be >= 3"),
            (self.n_times >= 2, "n_times must be >= 2"),
            (0 < self.time_window <= 1, "time_window must be in (0, 1]"),
            (self.boundary_rings >= 0, "boundary_rings must be >= 0"),
            (self.n_atoms >= 2, "n_atoms must be >= 2"),
            (1 <= self.sparsity <= min(self.n_atoms, self.n_times), "sparsity must be in [1, min(n_atoms, n_times)]"),
            (self.max_iter >= 1, "max_iter must be >= 1"),
            (self.tolerance >= 0, "tolerance must be >= 0"),
            (self.laplacian in LAPLACIAN_KINDS, f"laplacian must be one of {LAPLACIAN_KINDS}"),
            (self.coding in ("greedy", "exact"), "coding must be 'greedy' or 'exact'"),
        ]
        for ok, message in checks:
            if not ok:
                raise ValueError(f"{message}; got {self}")

    @property
    def version(self) -> str:
        """Stable short hash of every parameter that changes results (not the preset's name)."""
        values = {f.name: getattr(self, f.name) for f in fields(self) if f.name != "preset"}
        values["algorithm_revision"] = ALGORITHM_REVISION
        digest = hashlib.sha256(json.dumps(values, sort_keys=True).encode()).hexdigest()
        return f"r{ALGORITHM_REVISION}-{digest[:12]}"

    def as_dict(self) -> dict[str, object]:
        return asdict(self)


PRESETS: dict[str, Params] = {
    # The paper's method and parameters (§5.1), bit for bit.
    "paper": Params(),
    # Beyond the paper (issue 8, docs/evaluation.md): holes capped before the spectrum, and K-SVD stopped at 50
    # iterations, where dictionaries still describe their own shape but not yet everything else.
    "robust": Params(preset="robust", cap_holes=True, max_iter=50),
}


@dataclass(frozen=True, eq=False)
class ShapeDescription:
    """What `describe` computes for one shape.

    Attributes
    ----------
    descriptors : ndarray of shape (n_kept, n_times), float32
        Unit-norm I-HKS descriptors of the vertices away from the boundary.
    kept_vertices : ndarray of shape (n_kept,), int64
        Index of each descriptor's vertex in the cleaned mesh.
    dictionary : ndarray of shape (n_times, n_atoms), float32, or None
        The K-SVD dictionary (None from `describe_query`).
    training_error : float or None
        Mean squared reconstruction error of the descriptors under their own dictionary.
    eigenvalues : ndarray of shape (k,)
    timings : dict of str to float
        Seconds per stage.
    """

    descriptors: np.ndarray
    kept_vertices: np.ndarray
    dictionary: np.ndarray | None
    training_error: float | None
    eigenvalues: np.ndarray
    n_vertices: int
    n_faces: int
    area: float
    boundary_vertices_excluded: int
    components_removed: int
    params_version: str
    ksvd_iterations: int | None = None
    timings: dict[str, float] = field(default_factory=dict)

    @property
    def n_descriptors(self) -> int:
        return int(self.descriptors.shape[0])


def describe(mesh: Mesh, params: Params | None = None) -> ShapeDescription:
    """I-HKS descriptors and the K-SVD dictionary of a database shape.

    Raises
    ------
    InvalidMeshError
        Too few vertices, or fewer usable descriptors than dictionary atoms.
    SpectrumError
        The eigenproblem could not be solved.
    """
    from sparseshape.sparse import ksvd

    params = params or Params()
    query = describe_query(mesh, params)
    started = time.perf_counter()
    learned = ksvd(
        query.descriptors.astype(np.float64),
        n_atoms=params.n_atoms,
        sparsity=params.sparsity,
        max_iter=params.max_iter,
        tol=params.tolerance,
        seed=params.seed,
    )
    timings = dict(query.timings, ksvd=time.perf_counter() - started)
    return replace(
        query,
        dictionary=np.asarray(learned.dictionary, dtype=np.float32),
        training_error=float(learned.errors[-1]) if len(learned.errors) else None,
        ksvd_iterations=int(learned.n_iter),
        timings=timings,
    )


def describe_query(
    mesh: Mesh, params: Params | None = None, *, max_descriptors: int | None = None
) -> ShapeDescription:
    """I-HKS descriptors only (what a query needs); ``dictionary`` is None.

    ``max_descriptors`` (default None: all) keeps at most that many descriptors, a deterministic, spatially even
    subset of the usable vertices (:func:`sparseshape.sampling.farthest_point_subset`), to bound the scoring time
    of very large queries. It is a property of the query, not of the method: not a `Params` field, so it never
    changes ``params_version`` (stored shapes stay valid). Never fewer than ``params.n_atoms``; the spectrum is
    still computed on the whole mesh.
    """
    params = params or Params()
    if mesh.n_vertices < MIN_VERTICES:
        raise InvalidMeshError(
            f"the mesh has {mesh.n_vertices} vertices after cleaning; at least {MIN_VERTICES} are needed"
        )
    timings: dict[str, float] = {}
    vertices, faces = mesh.vertices, mesh.faces
    if params.cap_holes and mesh.boundary_vertices.any():
        started = time.perf_counter()
        capped = cap_holes(vertices, faces)
        vertices, faces = capped.vertices, capped.faces
        timings["capping"] = time.perf_counter() - started
    started = time.perf_counter()
    L, M = laplacian(vertices, faces, params.laplacian)
    timings["laplacian"] = time.perf_counter() - started

    started = time.perf_counter()
    eigenvalues, eigenvectors = eigenpairs(L, M, k=params.n_eigenpairs)
    timings["eigenpairs"] = time.perf_counter() - started

    started = time.perf_counter()
    # rows past n_vertices belong to cap vertices and are never kept
    all_descriptors = ihks(eigenvalues, eigenvectors[: mesh.n_vertices], params.n_times, params.time_window)
    excluded = grow_mask(mesh.faces, mesh.boundary_vertices, rings=params.boundary_rings)
    kept_vertices = np.flatnonzero(~excluded)
    timings["descriptors"] = time.perf_counter() - started
    if max_descriptors is not None and kept_vertices.size >= params.n_atoms:
        started = time.perf_counter()
        kept_vertices = farthest_point_subset(mesh.vertices, kept_vertices, max(max_descriptors, params.n_atoms))
        timings["sampling"] = time.perf_counter() - started
    if kept_vertices.size < params.n_atoms:
        raise InvalidMeshError(
            f"only {kept_vertices.size} of {mesh.n_vertices} vertices are away from the boundary; "
            f"at least {params.n_atoms} usable descriptors are needed (the mesh is mostly boundary)"
        )
    return ShapeDescription(
        descriptors=all_descriptors[kept_vertices].astype(np.float32),
        kept_vertices=kept_vertices.astype(np.int64),
        dictionary=None,
        training_error=None,
        eigenvalues=eigenvalues,
        n_vertices=mesh.n_vertices,
        n_faces=mesh.n_faces,
        area=mesh.area,
        boundary_vertices_excluded=int(excluded.sum()),
        components_removed=mesh.report.components_removed,
        params_version=params.version,
        timings=timings,
    )
