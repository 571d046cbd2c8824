"""The compute budget: a cleaned mesh above a vertex budget, simplified by quadric decimation with its boundary kept.

Describing costs about linearly in the vertex count (the Laplacian, its factorisation and the eigen solve of
`sparseshape.spectrum`), so a mesh far finer than its shape needs would cost its uploader nothing and the service
minutes. Above the budget the mesh is decimated (Garland & Heckbert's quadric error metric, as implemented by
Sven Forstmann's Fast-Quadric-Mesh-Simplification through the ``fast-simplification`` package) before it is
described; at or under it, it comes back as the same object, so descriptors of such meshes keep their bytes.

Boundaries are kept, and the band along them: every face that touches a boundary vertex or its one-ring (the
vertices `Mesh.excluded_vertices` leaves out of the descriptors) is set aside unchanged, and only the rest is
decimated, with ``fast-simplification``'s ``preserve_border=True``, which never collapses an edge touching an
open border -- here the seam with the band. ``preserve_border`` alone would keep the boundary vertices but let
their one-ring collapse inwards (measured on a torus with five holes, 48,754 -> 5,000 vertices: the band's mean
distance from the boundary went from 0.018 to 0.048), widening the excluded band.
"""

from __future__ import annotations

import threading
import warnings
from dataclasses import dataclass

import numpy as np

from sparseshape.mesh import KEEP_CHOICES, Mesh, clean_mesh, grow_mask

# Below this a budget would leave too few vertices for a spectrum of the presets' 100 eigenpairs (0: no budget).
MIN_VERTEX_BUDGET = 200
# fast-simplification's default: how fast its error threshold grows per pass (higher: faster, coarser).
AGGRESSIVENESS = 7.0
# The decimation aims at a face count; when the cleaned result still has more vertices than the budget, it is
# decimated again from the input with a lower face target, at most this many times in all.
MAX_PASSES = 4

over_budget = (
    "the mesh keeps {kept} vertices after simplification, over the vertex budget of {budget} (the decimation "
    "stalled, or the {band} vertices of the band along the boundary, never removed, are too many)"
)

# fast-simplification keeps the mesh in one module-level C++ object between its load and return calls.
_decimation_lock = threading.Lock()


@dataclass(frozen=True, eq=False)
class BudgetedMesh:
    """A mesh as it is described under a vertex budget.

    Attributes
    ----------
    mesh : Mesh
        The mesh to describe: the input itself (the same object) when it was within the budget, else its
        simplification, cleaned again by `sparseshape.mesh.clean_mesh` with the input's cleaning report kept
        (what cleaning removed from the upload).
    original_vertices, original_faces : int
        The input's sizes.
    budget : int
        The budget applied (0: none).
    passes : int
        Decimation passes run (0 when the mesh came back untouched).
    """

    mesh: Mesh
    original_vertices: int
    original_faces: int
    budget: int
    passes: int = 0

    @property
    def simplified(self) -> bool:
        """Whether the mesh was decimated (False: `mesh` is the input itself)."""
        return self.passes > 0

    @property
    def described_vertices(self) -> int:
        return self.mesh.n_vertices

    @property
    def simplified_from_vertices(self) -> int | None:
        """The input's vertex count when it was simplified, else None (what the service reports)."""
        return self.original_vertices if self.simplified else None


def apply_vertex_budget(mesh: Mesh, budget: int, *, keep: str = "largest", band_rings: int = 1) -> BudgetedMesh:
    """The mesh itself when it has at most `budget` vertices, else a quadric decimation of it to at most `budget`
    vertices that leaves its boundary and the band along it as they are.

    Parameters
    ----------
    mesh : Mesh
        A cleaned mesh (`sparseshape.mesh.clean_mesh`), one component or several.
    budget : int
        The most vertices described; 0 turns the budget off. Otherwise at least ``MIN_VERTEX_BUDGET``.
    keep : {"largest", "pieces"}
        How the decimated mesh is cleaned again: as `mesh` was (`clean_mesh`'s step 7). "pieces" for a query
        cleaned with every piece kept.
    band_rings : int
        Edge rings around the boundary vertices that stay as they are (``Params.boundary_rings``, 1 in every
        preset): every face with a vertex in the boundary or these rings is kept, vertices and all, so the
        excluded band (`Mesh.excluded_vertices`) of the result is the input's, the same vertices at the same
        places.

    Returns
    -------
    BudgetedMesh
        Deterministic: the same input gives the same bytes.

    Raises
    ------
    ValueError
        `budget` is negative or between 1 and ``MIN_VERTEX_BUDGET - 1``, `band_rings` is negative, or `keep` is not
        one of ``KEEP_CHOICES``.

    Warns
    -----
    RuntimeWarning
        ``over_budget``: the decimation stopped above the budget, because the kept band alone is larger, or
        because it stalled: it refuses collapses that would fold or flatten a triangle, and a mesh of slivers
        leaves it few others (measured: a 498,434-vertex UV sphere, whose poles are fans of 1,416 slivers, stopped
        at 30,734 vertices for a budget of 20,000). The fewest vertices reached are described.

    Notes
    -----
    The faces touching the band are set aside and the rest (the interior) is decimated with
    ``preserve_border=True``: ``fast-simplification`` then never collapses an edge that touches the interior's
    own border, which is the seam with the band, so the seam's vertices stay where they are and the two parts
    are joined again by those vertices (`clean_mesh` merges the coincident copies). A closed mesh has no band
    and is decimated whole.

    The decimation aims at a face count, not a vertex count. A triangle mesh has about two faces per vertex it
    may remove plus one per border vertex, so the first target is ``2 (n - S) + S - 2`` faces for ``n`` interior
    vertices wanted and ``S`` seam vertices; a result still over the budget is decimated again from the input
    with the target lowered by twice the excess (at most ``MAX_PASSES`` in all). Re-cleaning drops what the
    collapses left degenerate or duplicated; its own report is not kept, the input's is (what cleaning removed
    from the upload).

    M. Garland and P. S. Heckbert, "Surface simplification using quadric error metrics", SIGGRAPH 1997.
    """
    if isinstance(budget, bool) or not isinstance(budget, (int, np.integer)):
        raise ValueError(f"budget must be an integer, got {budget!r}")
    if budget < 0 or 0 < budget < MIN_VERTEX_BUDGET:
        raise ValueError(f"budget must be 0 (off) or at least {MIN_VERTEX_BUDGET} vertices, got {budget}")
    if band_rings < 0:
        raise ValueError(f"band_rings must be >= 0, got {band_rings}")
    if keep not in KEEP_CHOICES:
        raise ValueError(f"keep must be one of {KEEP_CHOICES}, got {keep!r}")
    budget = int(budget)
    if budget == 0 or mesh.n_vertices <= budget:
        return BudgetedMesh(mesh, mesh.n_vertices, mesh.n_faces, budget)

    split = _split_band(mesh, band_rings)
    wanted_interior = budget - split.band_only_vertices
    target_faces = _face_target(wanted_interior, split.seam_vertices, len(split.interior_faces))
    floor = _floor_target(split.seam_vertices)
    simplified, passes = mesh, 0
    while passes < MAX_PASSES and target_faces < len(split.interior_faces):
        passes += 1
        previous, simplified = simplified, _decimate(mesh, split, target_faces, keep)
        excess = simplified.n_vertices - budget
        stalled = previous.n_vertices - simplified.n_vertices < max(1, (previous.n_vertices - budget) // 10)
        if excess <= 0 or target_faces <= floor or stalled:
            break  # within the budget, at the floor, or stalled (a lower target gained under a tenth of the excess)
        target_faces = max(floor, target_faces - 2 * excess - 2)
    if simplified.n_vertices > budget:
        warnings.warn(
            over_budget.format(kept=simplified.n_vertices, budget=budget, band=split.band_only_vertices),
            RuntimeWarning,
            stacklevel=2,
        )
    return BudgetedMesh(simplified, mesh.n_vertices, mesh.n_faces, budget, passes)


@dataclass(frozen=True, eq=False)
class _Split:
    """A mesh's faces in two: those touching the kept band, and the interior that is decimated."""

    band_faces: np.ndarray  # (m, 3) into the mesh's vertices
    interior_faces: np.ndarray  # (k, 3) into the mesh's vertices
    band_only_vertices: int  # vertices of band faces only (kept whatever the decimation does)
    seam_vertices: int  # vertices of both parts (the interior's border, kept too)


def _split_band(mesh: Mesh, band_rings: int) -> _Split:
    faces = mesh.faces
    if not mesh.boundary_vertices.any():
        return _Split(faces[:0], faces, 0, 0)
    band = grow_mask(faces, mesh.boundary_vertices, rings=band_rings)
    touches_band = band[faces].any(axis=1)
    in_band = np.zeros(mesh.n_vertices, dtype=bool)
    in_band[faces[touches_band].ravel()] = True
    in_interior = np.zeros(mesh.n_vertices, dtype=bool)
    in_interior[faces[~touches_band].ravel()] = True
    return _Split(
        band_faces=faces[touches_band],
        interior_faces=faces[~touches_band],
        band_only_vertices=int((in_band & ~in_interior).sum()),
        seam_vertices=int((in_band & in_interior).sum()),
    )


def _face_target(wanted_vertices: int, n_seam: int, n_faces: int) -> int:
    target = 2 * (wanted_vertices - n_seam) + n_seam - 2
    return int(min(n_faces, max(_floor_target(n_seam), target)))


def _floor_target(n_seam: int) -> int:
    # the faces along the seam cannot go; below this a target only makes the decimation run longer
    return max(4, n_seam)


def _decimate(mesh: Mesh, split: _Split, target_faces: int, keep: str) -> Mesh:
    import fast_simplification  # a compiled extension, imported only when a mesh is over its budget

    used = np.unique(split.interior_faces)
    local = np.searchsorted(used, split.interior_faces)
    with _decimation_lock:
        points, triangles = fast_simplification.simplify(
            np.ascontiguousarray(mesh.vertices[used], dtype=np.float64),
            np.ascontiguousarray(local, dtype=np.int64),
            target_count=target_faces,
            agg=AGGRESSIVENESS,
            preserve_border=True,
        )
    # the seam's vertices appear in both parts at the same coordinates (preserve_border never moves them) and are
    # merged by cleaning's duplicate-vertex step
    band_used = np.unique(split.band_faces)
    band_faces = np.searchsorted(band_used, split.band_faces)
    vertices = np.concatenate([mesh.vertices[band_used], np.asarray(points, dtype=np.float64)])
    faces = np.concatenate([band_faces, np.asarray(triangles, dtype=np.int64) + len(band_used)])
    cleaned = clean_mesh(vertices, faces, keep=keep)
    return Mesh(vertices=cleaned.vertices, faces=cleaned.faces, report=mesh.report)
