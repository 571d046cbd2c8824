"""The connected pieces of a query mesh, and the rule for which of them are described.

The paper's method assumes one large connected component (its SHREC'17 caveat): a query whose holes split it (a
partial scan, a model with holes punched) otherwise keeps only its largest piece (`sparseshape.mesh.clean_mesh`
step 7). Cleaned with ``keep="pieces"``, every piece stays, and `sparseshape.pipeline.describe_query` describes
each piece that passes `unused_reason` on its own (its own Laplacian, spectrum, I-HKS times, caps and boundary
exclusion) and pools the descriptors, in piece order (`split_pieces`: largest area first).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from sparseshape.mesh import CleaningReport, Mesh, grow_mask, vertex_components


@dataclass(frozen=True, eq=False)
class Piece:
    """One connected piece of a mesh, as a mesh of its own.

    Attributes
    ----------
    mesh : Mesh
        The piece alone: its vertices in the order they have in the whole mesh, its faces in theirs.
    vertex_index : ndarray of shape (mesh.n_vertices,), int64
        Each of the piece's vertices' index in the whole mesh.
    area_share : float
        The piece's share of the whole mesh's surface area, in (0, 1].
    """

    mesh: Mesh
    vertex_index: np.ndarray
    area_share: float


@dataclass(frozen=True, eq=False)
class PieceInfo:
    """What `describe_query` did with one piece of its query (`ShapeDescription.pieces`, in piece order).

    Attributes
    ----------
    vertices, faces : int
        The piece's size.
    area_share : float
        Its share of the query's surface area.
    used : bool
        Whether its descriptors are among the query's.
    reason : str or None
        Why it is not used (None when it is).
    descriptors : int
        How many of the query's descriptors are its (0 when unused): its rows follow those of the pieces before it.
    eigenvalues : ndarray of shape (k,), or None
        Its own spectrum, from which its I-HKS times were chosen (None when unused).
    """

    vertices: int
    faces: int
    area_share: float
    used: bool
    reason: str | None = None
    descriptors: int = 0
    eigenvalues: np.ndarray | None = None


def split_pieces(mesh: Mesh) -> tuple[Piece, ...]:
    """The connected pieces (joined through shared vertices, as `clean_mesh` counts them) of ``mesh``, largest
    area first (ties: the piece with the lower first vertex first).

    A connected mesh is one piece holding ``mesh`` itself (the same object), so describing it is describing the
    mesh exactly as before pieces existed.
    """
    n_components, labels = vertex_components(mesh.faces, mesh.n_vertices)
    face_labels = labels[mesh.faces[:, 0]]
    if n_components == 1 or np.all(face_labels == face_labels[0]):
        return (Piece(mesh=mesh, vertex_index=np.arange(mesh.n_vertices, dtype=np.int64), area_share=1.0),)
    areas = np.bincount(face_labels, weights=mesh.face_areas, minlength=n_components)
    first_vertex = np.full(n_components, mesh.n_vertices, dtype=np.int64)
    np.minimum.at(first_vertex, labels, np.arange(mesh.n_vertices, dtype=np.int64))
    total = float(areas.sum())
    with_faces = np.flatnonzero(np.bincount(face_labels, minlength=n_components) > 0)
    order = with_faces[np.lexsort((first_vertex[with_faces], -areas[with_faces]))]
    # vertices and faces grouped by piece once (stable, so each piece keeps the whole mesh's order): one pass,
    # not one scan of the mesh per piece, which an upload of many specks would make quadratic
    vertex_order = np.argsort(labels, kind="stable").astype(np.int64)
    vertex_starts = np.searchsorted(labels[vertex_order], np.arange(n_components + 1))
    face_order = np.argsort(face_labels, kind="stable")
    face_starts = np.searchsorted(face_labels[face_order], np.arange(n_components + 1))
    local = np.empty(mesh.n_vertices, dtype=np.int64)
    local[vertex_order] = np.arange(mesh.n_vertices, dtype=np.int64) - vertex_starts[labels[vertex_order]]
    pieces = []
    for label in order:
        vertex_index = vertex_order[vertex_starts[label] : vertex_starts[label + 1]]
        faces = local[mesh.faces[face_order[face_starts[label] : face_starts[label + 1]]]]
        # the piece was cleaned as part of the whole mesh: its own cleaning removed nothing
        report = CleaningReport(input_vertices=int(vertex_index.size), input_faces=int(len(faces)))
        piece_mesh = Mesh(vertices=mesh.vertices[vertex_index], faces=faces, report=report)
        pieces.append(Piece(mesh=piece_mesh, vertex_index=vertex_index, area_share=float(areas[label]) / total))
    return tuple(pieces)


def unused_reason(
    piece: Piece, rank: int, *, min_share: float | None, n_eigenpairs: int, boundary_rings: int
) -> str | None:
    """Why the piece of rank ``rank`` (0: the largest) is not described, or None when it is.

    The rules, in order:

    1. the largest piece is always described, exactly as a one-piece query is (so its rows are those of a
       largest-only query, and its own size checks, `pipeline.MIN_VERTICES`, apply to the whole query);
    2. ``min_share`` None: no other piece (largest only);
    3. a piece under ``min_share`` of the area is left out;
    4. a piece of at most ``n_eigenpairs`` vertices is left out rather than described with fewer eigenpairs: the
       I-HKS times start at ``t_min = 4 ln 10 / lambda_max`` (paper eq. 5), so a shorter spectrum would move every
       time of the piece, and its descriptors would sample a different part of the heat diffusion than every
       database shape's (all described with ``n_eigenpairs``);
    5. a piece with every vertex on the boundary or within ``boundary_rings`` rings of it has no descriptor.
    """
    if rank == 0:
        return None
    if min_share is None:
        return "largest piece only (min_piece_share is None)"
    if piece.area_share < min_share:
        return f"area share {piece.area_share:.3g} is below min_piece_share {min_share:g}"
    if piece.mesh.n_vertices <= n_eigenpairs:
        return (
            f"{piece.mesh.n_vertices} vertices: {n_eigenpairs} eigenpairs need at least {n_eigenpairs + 1} "
            "(fewer would move its I-HKS times away from the database shapes')"
        )
    if grow_mask(piece.mesh.faces, piece.mesh.boundary_vertices, rings=boundary_rings).all():
        return f"every vertex is on the boundary or within {boundary_rings} ring(s) of it"
    return None
