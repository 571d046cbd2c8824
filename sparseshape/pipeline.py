"""From a cleaned mesh to its HKS descriptors (`Params.signature`) and K-SVD dictionary, under one explicit
parameter set."""

from __future__ import annotations

import hashlib
import json
import time
import warnings
from collections.abc import Sequence
from dataclasses import asdict, dataclass, field, fields, replace

import numpy as np

from sparseshape.bof import N_EIGENPAIRS as GLOBAL_EIGENPAIRS
from sparseshape.bof import GlobalFeatures, global_descriptors_of
from sparseshape.bridging import bridge_pieces
from sparseshape.budget import apply_vertex_budget
from sparseshape.capping import CAP_RINGS, FAIRINGS, cap_holes
from sparseshape.descriptors import SIGNATURES, ihks, pair_basis, sihks, unit_rows, wks
from sparseshape.errors import InvalidMeshError, ShapeError, SpectrumError
from sparseshape.incomplete import PARTIAL_KINDS, make_incomplete, parse_kinds
from sparseshape.mesh import Mesh, boundary_vertex_mask, grow_mask
from sparseshape.pieces import Piece, PieceInfo, split_pieces, unused_reason
from sparseshape.sampling import farthest_point_subset
from sparseshape.sparse import KSVD_CODINGS, KSVD_REPLACEMENTS, KSVDResult, ksvd
from sparseshape.spectrum import LAPLACIAN_KINDS, eigenpairs, laplacian

# Bump when the code's meaning of a parameter set changes, so stored results are recomputed.
ALGORITHM_REVISION = 1

# A mesh this small has no meaningful spectrum of 100 eigenpairs; reject it rather than describe noise.
MIN_VERTICES = 20

# A partial version (`Params.augment`) is cut from the shape decimated to at most this many vertices, so that it
# costs a stored shape of any size about one 3,000-vertex query's description (a 10k-vertex ingest has a 3 s
# target). The shared meshes the lever was measured on have 771-6,058 vertices. Changing it changes the
# dictionaries of every preset that augments: bump ALGORITHM_REVISION with it.
VERSION_VERTEX_BUDGET = 3000
# `partial_versions`' draw k adds k times this to a shape's content seed (odd and far above an augment spec's item
# count, so no two (draw, item) pairs share a seed).
VERSION_DRAW_STRIDE = 7919

# Fields added after results were stored, each with the value that reproduces the code from before it existed. At
# that value a field is left out of `Params.version`, so the parameter sets of that time keep their version and
# their stored dictionaries stay valid; at any other value it enters the hash like every field.
UNVERSIONED_AT = {
    "ksvd_coding": "keep-better",
    "ksvd_replacement": "unused+duplicates",
    "min_piece_share": None,
    "signature": "ihks",
    "max_descriptors": None,
    "cap_fairing": "membrane",
    "cap_rings": "uniform",
    "augment": None,
    "augment_share": None,
    "bridge_share": None,
}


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
    signature : {"ihks", "sihks", "sihks+ihks", "sihks+ihks/10", "wks"}
        The local descriptor: "ihks" (paper) the HKS at ``n_times`` adaptive times, or "sihks" the scale-invariant
        HKS (`sparseshape.descriptors.sihks`: Fourier magnitudes of the log-HKS slope over a fixed log-time grid,
        ``n_times`` of them), which ignores `time_window`, or "sihks+ihks" both side by side (``2 * n_times``
        values, each half weighing the same; the I-HKS half reads `time_window`), or "sihks+ihks/10" that pair
        projected on the shipped 10-d basis (`sparseshape.descriptors.pair_basis`; ``n_times`` must be 10), or
        "wks" the wave kernel signature at ``n_times`` energies (`sparseshape.descriptors.wks`), which ignores
        `time_window`.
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
    ksvd_coding : {"greedy", "keep-better"}
        K-SVD's sparse-coding stage (`sparseshape.sparse.ksvd`'s ``coding``). "greedy" (paper): every descriptor
        is re-coded by greedy OMP in every iteration, so the dictionary fits the codes the score finds;
        "keep-better": a descriptor keeps its previous code when that is better (monotone training error).
    ksvd_replacement : {"unused", "unused+duplicates"}
        Atoms K-SVD replaces (``ksvd``'s ``replacement``): "unused" (paper) only atoms no descriptor uses;
        "unused+duplicates" also near-duplicate atoms (|cos| > 0.99), frequent with coherent I-HKS descriptors.
    laplacian : {"robust", "cotangent"}
    coding : {"greedy", "exact"}
        Sparse coding used for scoring: greedy OMP (paper) or the best support by enumeration (T <= 2).
    cap_holes : bool
        Close boundary loops with a smooth cap before computing the spectrum (not in the paper; see
        `sparseshape.capping`). The caps' vertices never contribute descriptors.
    cap_fairing : {"membrane", "biharmonic"}
        How a cap's inner vertices are placed (`sparseshape.capping.cap_holes`): "membrane" (the behaviour from
        before the field) relaxes them towards a flat, minimal-area disc; "biharmonic" solves the thin-plate
        equation with the loop and the surface ring next to it fixed, so the cap continues the surface's slope (a
        dome, a rounded tip) and its area is closer to the missing part's. Read only when `cap_holes` is set.
    cap_rings : {"uniform", "adaptive"}
        How a cap is triangulated (`sparseshape.capping.cap_holes`): "uniform" (the behaviour from before the
        field) gives every ring the loop's vertex count, so triangles thin to slivers at the centre; "adaptive"
        shrinks each ring's count with its circumference: about half the cap's vertices, and so a smaller eigen
        problem for a query with large holes. Read only when `cap_holes` is set.
    min_piece_share : float in (0, 1], or None
        A query in several connected pieces (not in the paper, which assumes one): None (default, the behaviour
        from before the field) describes its largest piece only; a share describes, beside the largest, every
        piece with at least that share of the area and more than `n_eigenpairs` vertices, each on its own (see
        `describe_query` and `sparseshape.pieces`). 0.02 is the value to measure first: a piece weighs in the
        mean of eq. 9 about as its share of the vertices, so one under 2 % moves a score by little, and at that
        size it is mostly a sliver between holes. Whether the presets use pieces is not decided yet.
    max_descriptors : int or None
        Describe each shape and each query by at most this many descriptors, at vertices spread evenly over the
        surface (farthest-point sampling, `sparseshape.sampling.farthest_point_subset`); None (the paper, and
        the behaviour from before the field): every usable vertex. The mean of eq. 9 and K-SVD's training are
        means over descriptors, so with every vertex a densely meshed region outweighs a coarse one of the same
        area; an even subset weighs the surface about evenly, whatever the meshing. The spectrum is still
        computed on the whole mesh. A caller's own ``describe_query(max_descriptors=...)`` bound applies too.
    augment : str or None
        Partial versions of a stored shape its dictionary also learns from (not in the paper; issue 13):
        ``"KIND:STRENGTH"`` items, comma-separated, with KIND ``cuts`` (tips cut off) or ``holes`` (4 holes
        punched) and STRENGTH 1..3 (10 / 20 / 30 % of the area gone, `sparseshape.incomplete.make_incomplete`),
        e.g. ``"cuts:2"`` (a kind may repeat: ``"cuts:2,cuts:2"`` is two different cuts); None (the paper, and
        the behaviour from before the field): its own descriptors only.
        Each version is cut from the shape itself (decimated to ``VERSION_VERTEX_BUDGET`` vertices), seeded by
        its content, and described as a query is (`partial_versions`): K-SVD then has atoms for what the shape's
        own parts look like when the rest is missing, where a partial query's descriptors near its caps are
        otherwise unlike every complete shape's. Read only by `describe` (the dictionary); a shape's stored
        descriptors and every query's are unchanged.
    augment_share : float in (0, 1) or None
        The share of K-SVD's training set the partial versions weigh (`training_descriptors`): their rows are
        repeated or thinned, evenly, to ``augment_share`` of own + versions. None (the behaviour from before the
        field): their rows as they come, so their share falls with the mesh's resolution, since the own
        descriptors are one per vertex and the versions are cut from at most ``VERSION_VERTEX_BUDGET`` vertices
        (0.42 on watertight07's 2,500-vertex meshes, 0.26 on sumner_poses's 6,000, about 0.1 at the service's
        20,000-vertex budget, where the lever was measured to all but vanish: docs/evaluation.md).
    bridge_share : float in (0, 1], or None
        A query in several connected pieces (not in the paper): None (the behaviour from before the field) as
        `min_piece_share` says; a share joins every piece with at least that share of the area and a boundary
        loop to the largest, by a tube between nearest loops (`sparseshape.bridging`), caps what stays open, and
        describes the joined mesh with one spectrum, so heat crosses where the holes cut the shape apart; the
        tubes' vertices, like the caps', give no descriptor, and smaller pieces are left out. Excludes
        `min_piece_share`.
    """

    preset: str = "paper"
    n_eigenpairs: int = 100
    n_times: int = 10
    signature: str = "ihks"
    time_window: float = 0.1
    boundary_rings: int = 1
    n_atoms: int = 12
    sparsity: int = 2
    max_iter: int = 1000
    tolerance: float = 0.0
    seed: int = 0
    ksvd_coding: str = "greedy"
    ksvd_replacement: str = "unused"
    laplacian: str = "robust"
    coding: str = "greedy"
    cap_holes: bool = False
    cap_fairing: str = "membrane"
    cap_rings: str = "uniform"
    min_piece_share: float | None = None
    max_descriptors: int | None = None
    augment: str | None = None
    augment_share: float | None = None
    bridge_share: float | None = None

    def __post_init__(self) -> None:
        checks = [
            (self.n_eigenpairs >= 3, "n_eigenpairs must be >= 3"),
            (self.n_times >= 2, "n_times must be >= 2"),
            (self.signature in SIGNATURES, f"signature must be one of {SIGNATURES}"),
            (self.signature != "sihks+ihks/10" or self.n_times == 10, "sihks+ihks/10 needs n_times = 10"),
            (0 < self.time_window <= 1, "time_window must be in (0, 1]"),
            (self.boundary_rings >= 0, "boundary_rings must be >= 0"),
            (self.n_atoms >= 2, "n_atoms must be >= 2"),
            (1 <= self.sparsity <= min(self.n_atoms, self.n_times), "sparsity must be in [1, min(n_atoms, n_times)]"),
            (self.max_iter >= 1, "max_iter must be >= 1"),
            (self.tolerance >= 0, "tolerance must be >= 0"),
            (self.ksvd_coding in KSVD_CODINGS, f"ksvd_coding must be one of {KSVD_CODINGS}"),
            (self.ksvd_replacement in KSVD_REPLACEMENTS, f"ksvd_replacement must be one of {KSVD_REPLACEMENTS}"),
            (self.laplacian in LAPLACIAN_KINDS, f"laplacian must be one of {LAPLACIAN_KINDS}"),
            (self.coding in ("greedy", "exact"), "coding must be 'greedy' or 'exact'"),
            (self.min_piece_share is None or 0 < self.min_piece_share <= 1,
             "min_piece_share must be None or in (0, 1]"),
            (self.cap_fairing in FAIRINGS, f"cap_fairing must be one of {FAIRINGS}"),
            (self.cap_rings in CAP_RINGS, f"cap_rings must be one of {CAP_RINGS}"),
            (self.max_descriptors is None or self.max_descriptors >= self.n_atoms,
             "max_descriptors must be None or at least n_atoms"),
            (self.augment_share is None or 0 < self.augment_share < 1, "augment_share must be None or in (0, 1)"),
            (self.bridge_share is None or 0 < self.bridge_share <= 1, "bridge_share must be None or in (0, 1]"),
            (self.bridge_share is None or self.min_piece_share is None,
             "bridge_share and min_piece_share are two ways to use a query's pieces: set one, the other None "
             "(robust sets bridge_share: add bridge_share=None to describe pieces alone)"),
        ]
        for ok, message in checks:
            if not ok:
                raise ValueError(f"{message}; got {self}")
        if self.augment is not None:
            parse_kinds(self.augment)  # raises on a malformed spec, with the item in the message

    @property
    def uses_pieces(self) -> bool:
        """Whether a query is cleaned with every connected piece kept (``clean_mesh(keep="pieces")``), because
        `describe_query` would describe or join pieces beyond the largest."""
        return self.min_piece_share is not None or self.bridge_share is not None

    @property
    def descriptor_size(self) -> int:
        """Values per descriptor, the rows of every dictionary: ``n_times``, twice that for "sihks+ihks"."""
        return 2 * self.n_times if self.signature == "sihks+ihks" else self.n_times  # "/10": 10 = n_times

    @property
    def version(self) -> str:
        """Stable short hash of every parameter that changes results (not the preset's name; not a field of
        `UNVERSIONED_AT` at its value there, which is the behaviour of the code from before the field)."""
        values = {f.name: getattr(self, f.name) for f in fields(self) if f.name != "preset"}
        for name, old_behaviour in UNVERSIONED_AT.items():
            if values[name] == old_behaviour:
                del values[name]
        values["algorithm_revision"] = ALGORITHM_REVISION
        digest = hashlib.sha256(json.dumps(values, sort_keys=True).encode()).hexdigest()
        return f"r{ALGORITHM_REVISION}-{digest[:12]}"

    def as_dict(self) -> dict[str, object]:
        return asdict(self)


PRESETS: dict[str, Params] = {
    # The paper's method and parameters (§5.1), bit for bit; its K-SVD codes with plain greedy OMP and replaces
    # unused atoms only (issue 13).
    "paper": Params(),
    # Beyond the paper (issues 8 and 13, docs/evaluation.md): holes capped before the spectrum, and K-SVD stopped
    # at 50 iterations, with the paper's own K-SVD (greedy coding, unused atoms replaced). Under the issue 13
    # protocol (every shape a query source, both shared sets, paired): greedy coding beat the keep-better coding
    # of issue 8 (pooled partial Top-3 +2.2 [+0.9, +3.5] points, complete NN +0.047, FT +0.033), and 1000
    # iterations did worse than 50 (partial -1.5 [-2.8, -0.1], NN -0.038). I-HKS times over the first fifth of
    # [t_min, t_max] instead of the paper's tenth: pooled partial Top-3 +2.2 [+0.9, +3.5] (watertight07 +2.4,
    # sumner_poses +0.4 [-2.1, +2.9]), complete FT +0.008 [+0.003, +0.012]; over the first three tenths instead of
    # the first fifth: pooled partial Top-3 +1.8 [+0.6, +2.9] (watertight07 +2.0 [+0.7, +3.2], sumner_poses +0.0
    # [-2.4, +2.4]), complete FT +0.005 [+0.001, +0.008]; over four tenths: +1.5 [+0.3, +2.6]. Then the
    # scale-invariant HKS instead of I-HKS (no window; measured against the window of 0.4): holes Top-3 +2.4
    # [+0.4, +4.3] pooled, cuts +0.1 [-2.1, +2.2], complete FT +0.015 [+0.009, +0.022]. Then that signature
    # beside I-HKS (window 0.4), projected on the shipped 10-d basis (`sihks+ihks/10`: today's width, so today's
    # cost per pair), with three draws of queries: pooled partial Top-3 +1.1 [+0.0, +2.2], +1.8 [+0.7, +2.9] and
    # +1.3 [+0.3, +2.4] points, Top-1 +3.6 / +4.4 / +5.5; sumner_poses +0.0 / -1.4 / -0.4, never worse beyond
    # the interval. Then the caps faired biharmonically (C1 with the surface, not a flat membrane), three draws:
    # pooled partial Top-3 +1.0 [+0.4, +1.7], +0.5 [-0.0, +1.0], +1.0 [+0.5, +1.6]; all 8046 queries +0.9
    # [+0.5, +1.2], holes at 30 % +2.5 [+1.4, +3.6]; sumner_poses +0.6 [-0.3, +1.6]. Then the caps' rings thinned
    # with their circumference (half the cap's vertices), three draws: all 8046 queries +0.2 [+0.0, +0.5], Top-1
    # +0.4 [+0.2, +0.7], sumner_poses +1.5 [+0.6, +2.7] (its open faces), watertight07 +0.1 [-0.1, +0.3]; describing
    # a partial 10k-vertex query 5 % faster at 10 % missing, 30 % at 30 % (`python -m bench.capping`).
    # Then each dictionary also learns one partial version of its shape (`augment`, two tips cut to 20 % missing),
    # three measurements: the evaluation's own versions at full resolution, seeds 0 / 1: pooled partial Top-3
    # +2.4 [+1.4, +3.4] / +2.9 [+1.7, +4.2]; the core's (content-seeded, cut from a 3,000-vertex decimation), seed
    # 0: +2.3 [+1.4, +3.2], Top-1 +2.9 [+1.8, +4.0], watertight07 cuts at 30 % 77.8 -> 84.5 %, no sumner_poses
    # query lost, complete queries unchanged; a 10k-vertex ingest about 0.5 s more. Then the version weighs half
    # of K-SVD's training set whatever the mesh's resolution (`augment_share`): as its rows came, its share fell
    # with the vertex count (0.42 on watertight07, 0.26 on sumner_poses, ~0.1 at the 20,000-vertex budget), and
    # at 0.11 the lever was all but gone (pooled partial Top-3 0.11 -> 0.5: +2.2 [+1.3, +3.0]; rows as they came
    # -> 0.5 on these sets: +0.4 [-0.4, +1.1]). Then a holed query's pieces of at least a tenth of its area
    # joined to its largest by straight tubes, one spectrum for all (`bridge_share`, `sparseshape.bridging`),
    # hole queries only, three draws: pooled holes Top-3 +1.9 [+1.0, +2.9], +0.4 [-0.1, +1.0] (p@5 +1.1 [+0.6,
    # +1.6]), +2.5 [+1.6, +3.4]; watertight07 holes at 30 % +4.0 / +5.0 on draws 0 / 2; no sumner_poses query
    # lost. Each change changed its version (r1-5e5677548244 -> r1-a43341858290 -> r1-806f7e61eba9 ->
    # r1-be9c309a53f9 -> r1-5955440e9ca7 -> r1-d5501a18385b -> r1-38f6b707f7b1 -> r1-b44b2be7284f ->
    # r1-2164ed4eb90f -> r1-916967a66df5 -> r1-302955292124 -> this one): stored shapes need `sparseshape
    # reindex`, although only queries are described differently (a stored shape is cleaned to its largest piece).
    "robust": Params(
        preset="robust", cap_holes=True, cap_fairing="biharmonic", cap_rings="adaptive", max_iter=50,
        signature="sihks+ihks/10", time_window=0.4, augment="cuts:2", augment_share=0.5, bridge_share=0.1,
    ),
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
        Mean squared reconstruction error of the descriptors K-SVD learned from (with `Params.augment`, those of
        the partial versions too) under their dictionary.
    eigenvalues : ndarray of shape (k,)
        The spectrum (of the largest piece, for a query in several pieces).
    timings : dict of str to float
        Seconds per stage.
    pieces : tuple of PieceInfo
        What was done with each connected piece, in the order of the descriptors' rows (one entry for a connected
        mesh).
    version_descriptors : ndarray of shape (n, n_times), float32, or None
        The descriptors of the shape's partial versions that K-SVD learned from beside its own (`Params.augment`;
        None without it, and from `describe_query`).
    version_meshes : tuple of Mesh
        The partial versions themselves (`partial_versions`; empty without ``Params.augment`` and from
        `describe_query`), for what else is taken of them (the service's shape distribution of the version)
        without a second cut.
    global_features : GlobalFeatures or None
        The HKS bag-of-features and Shape-DNA of the largest piece (`sparseshape.bof.global_descriptors`, what a
        complete query is fused with), from this description's own eigen solve: given where that solve was of
        the piece as it is (no caps added, no bridges), so that the service needs no second solve; else None
        (`sparseshape.bof.global_descriptors` solves it).
    capped_features : GlobalFeatures or None
        The same descriptors of the surface this description's solve was of where holes were capped first (a
        partial query's, or a partial version's: the capped, or joined and capped, largest piece), read at the
        mesh's own vertices only; None where nothing was capped. What a partial query is compared with its
        candidates' partial versions by (`sparseshape.bof.partial_l1_distances`).
    version_features : GlobalFeatures or None
        ``capped_features`` of the first partial version (`Params.augment`; None without it, and from
        `describe_query`).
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
    pieces: tuple[PieceInfo, ...] = ()
    version_descriptors: np.ndarray | None = None
    version_meshes: tuple[Mesh, ...] = ()
    global_features: GlobalFeatures | None = None
    capped_features: GlobalFeatures | None = None
    version_features: GlobalFeatures | None = None

    @property
    def n_descriptors(self) -> int:
        return int(self.descriptors.shape[0])


def local_descriptors(eigenvalues: np.ndarray, eigenvectors: np.ndarray, params: Params) -> np.ndarray:
    """Every vertex's descriptor ``(n_vertices, params.descriptor_size)`` from its spectrum: `Params.signature`'s
    choice."""
    if params.signature == "sihks":
        return sihks(eigenvalues, eigenvectors, params.n_times)
    if params.signature == "wks":
        return wks(eigenvalues, eigenvectors, params.n_times)
    if params.signature in ("sihks+ihks", "sihks+ihks/10"):  # both halves unit rows: each weighs the same
        both = (sihks(eigenvalues, eigenvectors, params.n_times), ihks(eigenvalues, eigenvectors, params.n_times,
                                                                        params.time_window))
        pair = unit_rows(np.hstack(both))
        return pair if params.signature == "sihks+ihks" else unit_rows(pair @ pair_basis())
    return ihks(eigenvalues, eigenvectors, params.n_times, params.time_window)


def describe(mesh: Mesh, params: Params | None = None) -> ShapeDescription:
    """HKS descriptors (`Params.signature`) and the K-SVD dictionary of a database shape.

    The dictionary is learned from the shape's descriptors, and with `Params.augment` from those of its
    `partial_versions` too (``timings["versions"]``); ``descriptors`` are the shape's own either way.

    Raises
    ------
    InvalidMeshError
        Too few vertices, or fewer usable descriptors than dictionary atoms.
    SpectrumError
        The eigenproblem could not be solved.
    """
    params = params or Params()
    query = describe_query(mesh, params)
    timings = dict(query.timings)
    training, versions, version_features = query.descriptors, None, None
    version_meshes: tuple[Mesh, ...] = ()
    if params.augment is not None:
        started = time.perf_counter()
        version_meshes = tuple(partial_versions(mesh, params))
        versions, version_features = _version_rows(version_meshes, params)
        training = training_descriptors(training, versions, params)
        timings["versions"] = time.perf_counter() - started
    started = time.perf_counter()
    learned = learn_dictionary(training, params)
    timings["ksvd"] = time.perf_counter() - started
    return replace(
        query,
        dictionary=np.asarray(learned.dictionary, dtype=np.float32),
        training_error=float(learned.errors[-1]) if len(learned.errors) else None,
        ksvd_iterations=int(learned.n_iter),
        timings=timings,
        version_descriptors=versions,
        version_meshes=version_meshes,
        version_features=version_features,
    )


def partial_versions(mesh: Mesh, params: Params, draw: int = 0) -> list[Mesh]:
    """The partial versions of a stored shape its dictionary learns from (`Params.augment`), as cleaned meshes
    with every piece, in the order of the spec; none without ``augment``.

    Each is cut from ``mesh`` decimated to at most ``VERSION_VERTEX_BUDGET`` vertices
    (`sparseshape.budget.apply_vertex_budget`), by `sparseshape.incomplete.make_incomplete` with a seed drawn
    from the decimated mesh's bytes (plus the item's position in the spec, so ``"cuts:2,cuts:2"`` is two
    different cuts): the same shape gets the same versions whatever else is stored or in what order it arrived. A
    version that cannot be cut (a mesh too small) is left out; a cut that missed its target rate by more than the
    generator's tolerance is kept (it is training data, not a measured query).

    ``draw`` > 0 gives another draw of the versions (the seed moved by ``draw * VERSION_DRAW_STRIDE``), as
    deterministic as the first. The service always uses draw 0; the evaluation's ``--version-draw`` measures how
    much of a result is the luck of the draw, which every query of a run shares.
    """
    if draw < 0:
        raise ValueError(f"draw must be >= 0, got {draw}")
    if params.augment is None:
        return []
    with warnings.catch_warnings():  # the decimation's over_budget and the cut's no_good_cut: both still usable
        warnings.simplefilter("ignore", RuntimeWarning)
        base = apply_vertex_budget(mesh, VERSION_VERTEX_BUDGET, band_rings=params.boundary_rings).mesh
        seed = (_content_seed(base) + draw * VERSION_DRAW_STRIDE) % 2**64
        versions = []
        for index, (kind, strength) in enumerate(parse_kinds(params.augment)):
            try:  # item i is cut with seed + i: a kind named twice gives two different versions
                cut = make_incomplete(base, strength, seed=(seed + index) % 2**64, style=PARTIAL_KINDS[kind])
                versions.append(cut.query_mesh(keep="pieces"))
            except ShapeError:
                continue
    return versions


def version_descriptors(mesh: Mesh, params: Params, draw: int = 0) -> np.ndarray:
    """The descriptors of `partial_versions` (``draw`` as there), each described as a query is
    (`describe_query`), stacked ``(n, params.descriptor_size)`` float32; a version whose description fails adds
    none."""
    return version_description(mesh, params, draw)[0]


def version_description(mesh: Mesh, params: Params, draw: int = 0) -> tuple[np.ndarray, GlobalFeatures | None]:
    """`version_descriptors`, and the first version's `ShapeDescription.capped_features` (None where it has none)."""
    return _version_rows(partial_versions(mesh, params, draw), params)


def _version_rows(versions: Sequence[Mesh], params: Params) -> tuple[np.ndarray, GlobalFeatures | None]:
    stacked = [np.zeros((0, params.descriptor_size), dtype=np.float32)]
    first: GlobalFeatures | None = None
    for index, version in enumerate(versions):
        try:
            described = describe_query(version, params)
        except ShapeError:
            continue
        stacked.append(described.descriptors)
        if index == 0:
            first = described.capped_features
    return np.vstack(stacked), first


def training_descriptors(own: np.ndarray, versions: np.ndarray, params: Params) -> np.ndarray:
    """What K-SVD learns a stored shape's dictionary from: its own descriptors and its versions' (`Params.augment`),
    the versions' rows weighing ``params.augment_share`` of the whole when it is set.

    The rows are repeated or thinned at evenly spaced positions (no randomness: the same shape always gets the
    same training set); a shape without version rows learns from its own alone.
    """
    if len(versions) == 0:
        return own
    if params.augment_share is None:
        return np.vstack([own, versions])
    share = params.augment_share
    count = max(1, round(share / (1 - share) * len(own)))
    positions = (np.arange(count) * len(versions)) // count
    return np.vstack([own, versions[positions]])


def _content_seed(mesh: Mesh) -> int:
    digest = hashlib.sha256(np.ascontiguousarray(mesh.vertices, dtype=np.float64).tobytes())
    digest.update(np.ascontiguousarray(mesh.faces, dtype=np.int64).tobytes())
    return int.from_bytes(digest.digest()[:8], "little")


def learn_dictionary(descriptors: np.ndarray, params: Params) -> KSVDResult:
    """The K-SVD dictionary of descriptors ``(n, n_times)`` under ``params``: the one call `describe` makes, for
    callers that already have the descriptors (every K-SVD field of `Params` is passed here, and only here).

    The result's ``dictionary`` is float64; `describe` stores it as float32.
    """
    return ksvd(
        np.asarray(descriptors, dtype=np.float64),
        n_atoms=params.n_atoms,
        sparsity=params.sparsity,
        max_iter=params.max_iter,
        tol=params.tolerance,
        seed=params.seed,
        coding=params.ksvd_coding,
        replacement=params.ksvd_replacement,
    )


def describe_query(
    mesh: Mesh, params: Params | None = None, *, max_descriptors: int | None = None
) -> ShapeDescription:
    """I-HKS descriptors only (what a query needs); ``dictionary`` is None.

    ``max_descriptors`` (default None: all) keeps at most that many descriptors, a deterministic, spatially even
    subset of the usable vertices (:func:`sparseshape.sampling.farthest_point_subset`), to bound the scoring time
    of very large queries. This argument is a property of the query, not of the method, so it never changes
    ``params_version`` (stored shapes stay valid); `Params.max_descriptors` is the method's own bound, for stored
    shapes and queries alike. Never fewer than ``params.n_atoms``; the spectrum is still computed on the whole
    mesh.

    A mesh in several connected pieces (``clean_mesh(keep="pieces")``) is described piece by piece
    (`sparseshape.pieces`): the largest piece always, every other one only when ``params.min_piece_share`` is set,
    it has at least that share of the area and more than ``params.n_eigenpairs`` vertices
    (`sparseshape.pieces.unused_reason` has the rules and their reasons). Each described piece has its own
    Laplacian, spectrum, I-HKS times, caps and boundary exclusion, so its rows are those of describing it alone;
    the rows are pooled in piece order (largest first), ``kept_vertices`` index the whole mesh, ``eigenvalues``
    are the largest piece's, ``pieces`` records every piece, and the ``pieces`` timing is the split. The
    ``n_atoms`` bound and ``max_descriptors`` apply to the pooled descriptors. A connected mesh is described as
    before pieces existed: the same bytes and the same timings. ``params.max_descriptors``, when set, bounds the
    descriptors as ``max_descriptors`` does (the smaller of the two applies).
    """
    params = params or Params()
    started = time.perf_counter()
    bounds = [b for b in (max_descriptors, params.max_descriptors) if b is not None]
    max_descriptors = min(bounds) if bounds else None
    pieces = split_pieces(mesh)
    if len(pieces) == 1:
        return _describe_connected(mesh, params, max_descriptors)
    if params.bridge_share is not None:
        try:
            return _describe_bridged(
                mesh, pieces, params, params.bridge_share, max_descriptors, split_s=time.perf_counter() - started
            )
        except SpectrumError:
            pass  # the joined mesh has no spectrum: described as without bridges, largest piece only
    return _describe_pieces(mesh, pieces, params, max_descriptors, split_s=time.perf_counter() - started)


def _describe_connected(mesh: Mesh, params: Params, max_descriptors: int | None) -> ShapeDescription:
    _require_vertices(mesh)
    spectral = _spectral_descriptors(mesh, params)
    timings, kept_vertices = spectral.timings, spectral.kept_vertices
    if max_descriptors is not None and kept_vertices.size >= params.n_atoms:
        started = time.perf_counter()
        kept_vertices = farthest_point_subset(mesh.vertices, kept_vertices, max(max_descriptors, params.n_atoms))
        timings["sampling"] = time.perf_counter() - started
    _require_descriptors(kept_vertices.size, mesh.n_vertices, params)
    piece = PieceInfo(
        vertices=mesh.n_vertices, faces=mesh.n_faces, area_share=1.0, used=True,
        descriptors=int(kept_vertices.size), eigenvalues=spectral.eigenvalues,
    )
    return _query_description(
        mesh, params, spectral.descriptors[kept_vertices], kept_vertices, spectral.eigenvalues,
        int(spectral.excluded.sum()), timings, (piece,), spectral.global_features, spectral.capped_features,
    )


def _describe_pieces(
    mesh: Mesh, pieces: tuple[Piece, ...], params: Params, max_descriptors: int | None, split_s: float
) -> ShapeDescription:
    infos: list[PieceInfo] = []
    blocks: list[np.ndarray] = []
    kept: list[np.ndarray] = []
    timings: dict[str, float] = {}
    excluded = 0
    largest: GlobalFeatures | None = None
    largest_capped: GlobalFeatures | None = None
    for rank, piece in enumerate(pieces):
        reason = unused_reason(
            piece, rank, min_share=params.min_piece_share, n_eigenpairs=params.n_eigenpairs,
            boundary_rings=params.boundary_rings,
        )
        spectral = None
        if reason is None:
            if rank == 0:
                _require_vertices(piece.mesh)
            try:  # the largest piece's solve also gives the global descriptors (`ShapeDescription.global_features`)
                spectral = _spectral_descriptors(piece.mesh, params, globals_too=rank == 0)
            except SpectrumError as exc:
                if rank == 0:  # the largest piece fails as a one-piece query would
                    raise
                reason = f"its spectrum could not be computed: {exc}"
        if spectral is None:
            infos.append(PieceInfo(piece.mesh.n_vertices, piece.mesh.n_faces, piece.area_share, False, reason))
            continue
        for stage, seconds in spectral.timings.items():
            timings[stage] = timings.get(stage, 0.0) + seconds
        if rank == 0:
            largest, largest_capped = spectral.global_features, spectral.capped_features
        blocks.append(spectral.descriptors[spectral.kept_vertices])
        kept.append(piece.vertex_index[spectral.kept_vertices])
        excluded += int(spectral.excluded.sum())
        infos.append(PieceInfo(
            piece.mesh.n_vertices, piece.mesh.n_faces, piece.area_share, True,
            descriptors=int(spectral.kept_vertices.size), eigenvalues=spectral.eigenvalues,
        ))
    descriptors, kept_vertices = np.concatenate(blocks), np.concatenate(kept)
    if max_descriptors is not None and kept_vertices.size >= params.n_atoms:
        started = time.perf_counter()
        subset = farthest_point_subset(mesh.vertices, kept_vertices, max(max_descriptors, params.n_atoms))
        chosen = np.isin(kept_vertices, subset)  # keeps the rows in piece order
        descriptors, kept_vertices = descriptors[chosen], kept_vertices[chosen]
        piece_of_row = np.repeat(np.arange(len(infos)), [info.descriptors for info in infos])
        counts = np.bincount(piece_of_row[chosen], minlength=len(infos))
        infos = [replace(info, descriptors=int(count)) for info, count in zip(infos, counts, strict=True)]
        timings["sampling"] = time.perf_counter() - started
    _require_descriptors(kept_vertices.size, mesh.n_vertices, params)
    timings["pieces"] = split_s
    eigenvalues = infos[0].eigenvalues if infos[0].eigenvalues is not None else np.zeros(0)
    return _query_description(
        mesh, params, descriptors, kept_vertices, eigenvalues, excluded, timings, tuple(infos), largest,
        largest_capped,
    )


def _describe_bridged(
    mesh: Mesh, pieces: tuple[Piece, ...], params: Params, share: float, max_descriptors: int | None,
    split_s: float,
) -> ShapeDescription:
    """`Params.bridge_share`: every piece of at least that share with a boundary joined to the largest
    (`sparseshape.bridging`) and described with one spectrum; a smaller piece, or a closed one, which no hole cut
    off, is left out."""
    _require_vertices(pieces[0].mesh)
    started = time.perf_counter()
    large = [rank == 0 or piece.area_share >= share for rank, piece in enumerate(pieces)]
    candidates = [piece for piece, keep in zip(pieces, large, strict=True) if keep]
    bridged = bridge_pieces([(piece.mesh.vertices, piece.mesh.faces) for piece in candidates])
    outcome = iter(bridged.joined)
    used_flags = [keep and next(outcome) for keep in large]
    joined = [piece for piece, used in zip(pieces, used_flags, strict=True) if used]
    # each piece's rows are excluded near its own boundary, the loops the tubes closed included
    excluded = np.concatenate([
        grow_mask(piece.mesh.faces, piece.mesh.boundary_vertices, rings=params.boundary_rings) for piece in joined
    ])
    row_piece = np.repeat(np.flatnonzero(used_flags), [piece.mesh.n_vertices for piece in joined])
    spectral = _joint_spectral_descriptors(
        bridged.vertices, bridged.faces, bridged.n_original_vertices, excluded, params,
        timings={"pieces": split_s, "bridging": time.perf_counter() - started},
    )
    vertex_index = np.concatenate([piece.vertex_index for piece in joined])
    rows = spectral.kept_vertices  # in piece order, as the rows of _describe_pieces
    if max_descriptors is not None and rows.size >= params.n_atoms:
        sampled = time.perf_counter()
        subset = farthest_point_subset(mesh.vertices, vertex_index[rows], max(max_descriptors, params.n_atoms))
        rows = rows[np.isin(vertex_index[rows], subset)]
        spectral.timings["sampling"] = time.perf_counter() - sampled
    _require_descriptors(rows.size, mesh.n_vertices, params)
    counts = np.bincount(row_piece[rows], minlength=len(pieces))
    infos = tuple(
        PieceInfo(
            piece.mesh.n_vertices, piece.mesh.n_faces, piece.area_share, used,
            None if used else _unbridged_reason(piece, keep, share),
            descriptors=int(count), eigenvalues=spectral.eigenvalues if used else None,
        )
        for piece, used, keep, count in zip(pieces, used_flags, large, counts, strict=True)
    )
    return _query_description(
        mesh, params, spectral.descriptors[rows], vertex_index[rows], spectral.eigenvalues, int(excluded.sum()),
        spectral.timings, infos, capped_features=spectral.capped_features,
    )


def _query_description(
    mesh: Mesh, params: Params, descriptors: np.ndarray, kept_vertices: np.ndarray, eigenvalues: np.ndarray,
    boundary_excluded: int, timings: dict[str, float], pieces: tuple[PieceInfo, ...],
    global_features: GlobalFeatures | None = None,
    capped_features: GlobalFeatures | None = None,
) -> ShapeDescription:
    """`describe_query`'s result, however the mesh's pieces were described: rows as float32, no dictionary."""
    return ShapeDescription(
        descriptors=descriptors.astype(np.float32),
        kept_vertices=kept_vertices.astype(np.int64),
        dictionary=None,
        training_error=None,
        eigenvalues=eigenvalues,
        n_vertices=mesh.n_vertices,
        n_faces=mesh.n_faces,
        area=mesh.area,
        boundary_vertices_excluded=boundary_excluded,
        components_removed=mesh.report.components_removed,
        params_version=params.version,
        timings=timings,
        pieces=pieces,
        global_features=global_features,
        capped_features=capped_features,
    )


def _unbridged_reason(piece: Piece, large: bool, share: float) -> str:
    if not large:
        return f"area share {piece.area_share:.3g} is below bridge_share {share:g}"
    return "no boundary loop to join it by, or none left open to join it to"


@dataclass(frozen=True, eq=False)
class _Spectral:
    """One connected mesh's I-HKS descriptors of every vertex (float64), before exclusion and sampling."""

    descriptors: np.ndarray
    excluded: np.ndarray
    kept_vertices: np.ndarray
    eigenvalues: np.ndarray
    timings: dict[str, float]
    global_features: GlobalFeatures | None = None
    capped_features: GlobalFeatures | None = None


def _require_vertices(mesh: Mesh) -> None:
    if mesh.n_vertices < MIN_VERTICES:
        raise InvalidMeshError(
            f"the mesh has {mesh.n_vertices} vertices after cleaning; at least {MIN_VERTICES} are needed"
        )


def _require_descriptors(n_kept: int, n_vertices: int, params: Params) -> None:
    if n_kept < params.n_atoms:
        raise InvalidMeshError(
            f"only {n_kept} of {n_vertices} vertices are away from the boundary; "
            f"at least {params.n_atoms} usable descriptors are needed (the mesh is mostly boundary)"
        )


def _spectral_descriptors(mesh: Mesh, params: Params, globals_too: bool = True) -> _Spectral:
    excluded = grow_mask(mesh.faces, mesh.boundary_vertices, rings=params.boundary_rings)
    return _joint_spectral_descriptors(
        mesh.vertices, mesh.faces, mesh.n_vertices, excluded, params, globals_too=globals_too
    )


def _joint_spectral_descriptors(
    vertices: np.ndarray, faces: np.ndarray, n_rows: int, excluded: np.ndarray, params: Params,
    timings: dict[str, float] | None = None, globals_too: bool = False,
) -> _Spectral:
    """Descriptors of the first ``n_rows`` vertices of a mesh (the rest are bridges' and never rows), with the
    mesh's open loops capped first; ``excluded`` marks the rows near the boundary. With ``globals_too`` (a mesh
    of one piece, no bridges), a mesh solved as it is (nothing capped) also gets its `GlobalFeatures`; a mesh
    whose loops were capped always gets those of the capped surface at its first ``n_rows`` vertices."""
    timings = dict(timings or {})
    caps_added = bool(params.cap_holes and boundary_vertex_mask(faces, len(vertices)).any())
    if caps_added:
        started = time.perf_counter()
        capped = cap_holes(vertices, faces, fairing=params.cap_fairing, rings=params.cap_rings)
        vertices, faces = capped.vertices, capped.faces
        timings["capping"] = time.perf_counter() - started
    started = time.perf_counter()
    L, M = laplacian(vertices, faces, params.laplacian)
    timings["laplacian"] = time.perf_counter() - started

    # the global descriptors' solve is the same problem (`sparseshape.bof.global_descriptors`, one eigenpair
    # more), so one solve serves both: the first n_eigenpairs of it are the I-HKS's
    with_globals = globals_too and not caps_added
    k = max(params.n_eigenpairs, GLOBAL_EIGENPAIRS + 1) if with_globals or caps_added else params.n_eigenpairs
    started = time.perf_counter()
    eigenvalues, eigenvectors = eigenpairs(L, M, k=k)
    timings["eigenpairs"] = time.perf_counter() - started
    global_features = capped_features = None
    if with_globals or caps_added:
        started = time.perf_counter()
        features = _global_features_or_none(eigenvalues, eigenvectors[:n_rows], float(M.diagonal().sum()))
        if with_globals:
            global_features = features
        else:
            capped_features = features
        timings["global"] = time.perf_counter() - started
        eigenvalues, eigenvectors = eigenvalues[: params.n_eigenpairs], eigenvectors[:, : params.n_eigenpairs]

    started = time.perf_counter()
    # rows past n_rows belong to cap (or bridge) vertices and are never kept
    all_descriptors = local_descriptors(eigenvalues, eigenvectors[:n_rows], params)
    kept_vertices = np.flatnonzero(~excluded)
    timings["descriptors"] = time.perf_counter() - started
    return _Spectral(all_descriptors, excluded, kept_vertices, eigenvalues, timings, global_features, capped_features)


def _global_features_or_none(values: np.ndarray, vectors: np.ndarray, area: float) -> GlobalFeatures | None:
    """`global_descriptors_of` on the first ``GLOBAL_EIGENPAIRS + 1`` eigenpairs; None for a spectrum too short
    for a Shape-DNA (a piece of very few vertices, which `global_descriptors` refuses the same way)."""
    try:
        return global_descriptors_of(values[: GLOBAL_EIGENPAIRS + 1], vectors[:, : GLOBAL_EIGENPAIRS + 1], area)
    except ValueError:
        return None
