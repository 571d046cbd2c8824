"""Joining the pieces of a query that its holes cut apart, before its spectrum is computed (issue 13 item 3).

A hole punched around a limb, or two holes that meet, leave a piece that the rest of the shape no longer touches:
heat cannot cross to it, so described alone it has a spectrum of its own (and describing it so was measured to
hurt), and left out it takes its share of the surface with it. Here each such piece is joined back by a tube
stitched between one of its boundary loops and the nearest open loop of what is joined so far: the tube stands in
for the missing surface between them as a cap stands in for a missing tip. Its vertices, like a cap's, never
contribute descriptors. Its rings are straight blends of the two loops, not faired as a biharmonic cap is
(`sparseshape.capping`): faired with both loops fixed, a tube pinches into a neck, and the neck, not the shape,
sets the low end of the spectrum (a horse that lost 30 % to holes, its two cut-off pieces joined back: the
area-normalised second eigenvalue 2.95 with straight tubes, 0.013 faired, 5.90 complete).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from sparseshape.capping import _directed_boundary, _orient, _zip_rings, boundary_loops

# Offsets tried when lining one loop up with another (a share of the loop's length each).
_ALIGNMENT_STEPS = 64
# At most this many rings along a tube (as many as one ring per boundary edge length otherwise).
_MAX_TUBE_RINGS = 30


@dataclass(frozen=True, eq=False)
class BridgedMesh:
    """Several pieces as one mesh.

    Attributes
    ----------
    vertices : ndarray of shape (n_original_vertices + n_tube_vertices, 3)
        The joined pieces' vertices first, piece after piece in the order given, then the tubes'.
    faces : ndarray
        The pieces' faces (indexed into ``vertices``), then the tubes'.
    n_original_vertices : int
    joined : tuple of bool
        For each piece given, whether it is part of the mesh: the first always; another when it had a boundary
        loop to join by and an open loop was left to join it to (a closed piece, which no hole cut off, is left
        out, vertices and faces).
    """

    vertices: np.ndarray
    faces: np.ndarray
    n_original_vertices: int
    joined: tuple[bool, ...]


def bridge_pieces(pieces: Sequence[tuple[np.ndarray, np.ndarray]]) -> BridgedMesh:
    """Join ``pieces`` (each ``(vertices, faces)``, the first the one the others join) into one mesh.

    In the order given, each further piece is joined to what is joined so far by one tube: between the pair of
    boundary loops, one its own and one still open on the joined mesh, whose centroids are nearest. The tube runs
    in rings (about one boundary edge length apart, at most 30) from one loop to the other, each ring the two
    loops blended at the same share of their length (the second loop's start chosen so the loops line up best),
    and is oriented as the pieces are, so the joined mesh stays oriented. The loops that stay open are the
    caller's to cap.
    """
    offsets = np.cumsum([0] + [len(v) for v, _ in pieces])
    vertices = np.concatenate([np.asarray(v, dtype=np.float64) for v, _ in pieces])
    face_blocks = [np.asarray(f, dtype=np.int64) + offset for (_, f), offset in zip(pieces, offsets[:-1], strict=True)]
    piece_loops = [_oriented_loops(f) for f in face_blocks]
    open_loops = list(piece_loops[0])
    joined = [True] + [False] * (len(pieces) - 1)
    tube_points: list[np.ndarray] = []
    next_index = len(vertices)
    for index in range(1, len(pieces)):
        own = piece_loops[index]
        if not own or not open_loops:
            continue
        centroids_open = np.array([vertices[loop].mean(axis=0) for loop in open_loops])
        centroids_own = np.array([vertices[loop].mean(axis=0) for loop in own])
        distance = np.linalg.norm(centroids_open[:, None, :] - centroids_own[None, :, :], axis=2)
        i, j = np.unravel_index(int(np.argmin(distance)), distance.shape)
        points, faces = _tube(vertices, open_loops[i], own[j][::-1].copy(), next_index)
        tube_points.append(points)
        face_blocks.append(faces)
        next_index += len(points)
        joined[index] = True
        del open_loops[i]
        open_loops.extend(loop for k, loop in enumerate(own) if k != j)
    # drop the pieces left out (unreferenced vertices would have no mass in the Laplacian)
    kept = np.repeat(joined, np.diff(offsets))
    n_kept = int(kept.sum())
    n_tube = next_index - len(vertices)
    renumber = np.concatenate([np.cumsum(kept) - 1, n_kept + np.arange(n_tube)])
    piece_faces = [block for block, keep in zip(face_blocks[: len(pieces)], joined, strict=True) if keep]
    all_faces = renumber[np.concatenate(piece_faces + face_blocks[len(pieces) :])]
    all_vertices = np.concatenate([vertices[kept], *tube_points])
    return BridgedMesh(vertices=all_vertices, faces=all_faces, n_original_vertices=n_kept, joined=tuple(joined))


def _oriented_loops(faces: np.ndarray) -> list[np.ndarray]:
    """The piece's boundary loops, each ordered along its faces' half-edges."""
    loops = boundary_loops(faces)
    if not loops:
        return []
    directed = _directed_boundary(faces)
    return [_orient(loop, directed) for loop in loops]


def _arc_params(points: np.ndarray) -> tuple[np.ndarray, np.ndarray, float]:
    """Each point's share of the closed polyline's length from its first point; the cumulative arc; the length."""
    steps = np.linalg.norm(np.roll(points, -1, axis=0) - points, axis=1)
    arc = np.concatenate([[0.0], np.cumsum(steps)])
    length = max(float(arc[-1]), 1e-300)
    return arc[:-1] / length, arc, length


def _at(points: np.ndarray, arc: np.ndarray, length: float, params: np.ndarray) -> np.ndarray:
    """Points of the closed polyline at the given shares of its length."""
    closed = np.vstack([points, points[:1]])
    at = (params % 1.0) * length
    return np.column_stack([np.interp(at, arc, closed[:, axis]) for axis in range(3)])


def _tube(
    vertices: np.ndarray, first: np.ndarray, second: np.ndarray, first_new: int
) -> tuple[np.ndarray, np.ndarray]:
    """The tube from loop ``first`` (ordered along its faces' half-edges) to loop ``second`` (ordered against
    its own): new vertices (indices from ``first_new``) and faces."""
    a, b = vertices[first], vertices[second]
    a_params, a_arc, a_length = _arc_params(a)
    b_params, b_arc, b_length = _arc_params(b)
    samples = np.arange(_ALIGNMENT_STEPS) / _ALIGNMENT_STEPS
    on_a = _at(a, a_arc, a_length, samples)
    costs = [np.linalg.norm(on_a - _at(b, b_arc, b_length, samples + shift), axis=1).mean() for shift in samples]
    shift = float(samples[int(np.argmin(costs))])
    gap = float(min(costs))
    # the second loop in the first's frame: its vertices' shares measured from the point lined up with a's start
    shifted = (b_params - shift) % 1.0
    order = np.argsort(shifted, kind="stable")
    second, shifted = second[order], shifted[order]
    edge = float(np.mean([a_length / len(a), b_length / len(b)]))
    n_rings = int(np.clip(round(gap / max(edge, 1e-300)), 1, _MAX_TUBE_RINGS))
    rings, ring_params, points = [first], [a_params], []
    index = first_new
    for r in range(1, n_rings):
        fraction = r / n_rings
        count = max(3, int(round((1 - fraction) * len(a) + fraction * len(b))))
        params = np.arange(count) / count
        blended = (1 - fraction) * _at(a, a_arc, a_length, params) + fraction * _at(b, b_arc, b_length, params + shift)
        points.append(blended)
        rings.append(np.arange(index, index + count))
        ring_params.append(params)
        index += count
    rings.append(second)
    ring_params.append(shifted)
    faces: list[tuple[int, int, int]] = []
    for r in range(len(rings) - 1):
        faces += _zip_rings(rings[r], ring_params[r], rings[r + 1], ring_params[r + 1])
    new_points = np.concatenate(points) if points else np.empty((0, 3))
    return new_points, np.asarray(faces, dtype=np.int64)
