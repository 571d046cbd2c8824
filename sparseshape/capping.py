"""Closing the holes of a partial mesh before its spectrum is computed (a lever beyond the paper, issue 8).

A cut changes the Laplace-Beltrami spectrum of the whole shape, and so every HKS value, not only those near the cut.
Capping each boundary loop with a smooth surface makes the shape closed again, so the spectrum of a partial shape
is closer to that of its complete version. The cap's own vertices never contribute descriptors.

Two fairings of the cap (``FAIRINGS``): ``"membrane"`` relaxes the rings towards a flat, minimal-area disc;
``"biharmonic"`` solves for the cap that minimises a discrete thin-plate energy with the loop *and the ring of
surface next to it* fixed (the fairing step of Liepa, "Filling holes in meshes", SGP 2003), so the cap continues
the surface's slope across the loop: a dome where a sphere lost a patch, a rounded tip where a limb was cut. Its
area and intrinsic distances are then closer to the missing part's than a flat disc's.
"""

from __future__ import annotations

import warnings
from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp
from scipy.sparse.linalg import MatrixRankWarning, spsolve

from sparseshape.mesh import boundary_edges, grow_mask

FAIRINGS = ("membrane", "biharmonic")
CAP_RINGS = ("uniform", "adaptive")


@dataclass(frozen=True, eq=False)
class CappedMesh:
    """A mesh with its holes closed.

    Attributes
    ----------
    vertices : ndarray of shape (n_vertices + n_cap_vertices, 3)
        The original vertices first, in their original order, then the caps' vertices.
    faces : ndarray of shape (n_faces + n_cap_faces, 3)
        The original faces first, then the caps' faces.
    n_original_vertices : int
    loops : list of ndarray
        Each boundary loop's vertex indices, in order.
    """

    vertices: np.ndarray
    faces: np.ndarray
    n_original_vertices: int
    loops: list[np.ndarray]

    @property
    def cap_vertices(self) -> np.ndarray:
        """Bool ndarray of shape (n_vertices,): True for vertices the caps added."""
        mask = np.zeros(len(self.vertices), dtype=bool)
        mask[self.n_original_vertices :] = True
        return mask


def boundary_loops(faces: np.ndarray) -> list[np.ndarray]:
    """The closed loops formed by the boundary edges, each as an ordered array of vertex indices.

    Robust to several holes, to boundary vertices shared by two loops (a "pinch": the walk is split into simple
    loops at repeated vertices), and to inconsistent face orientation (the walk is over undirected edges). Open
    chains that do not close (possible only on broken input) are dropped.
    """
    edges = boundary_edges(np.asarray(faces))
    if len(edges) == 0:
        return []
    neighbours: dict[int, list[int]] = {}
    for a, b in edges.tolist():
        neighbours.setdefault(a, []).append(b)
        neighbours.setdefault(b, []).append(a)
    unused = {(min(a, b), max(a, b)) for a, b in edges.tolist()}
    loops: list[np.ndarray] = []
    for a, b in edges.tolist():
        if (a, b) not in unused:
            continue
        walk = _walk(a, b, neighbours, unused)
        if walk is not None:
            loops.extend(_split_at_repeats(walk))
    return [loop for loop in loops if len(loop) >= 3]


def _walk(start: int, nxt: int, neighbours: dict[int, list[int]], unused: set[tuple[int, int]]) -> list[int] | None:
    unused.discard((min(start, nxt), max(start, nxt)))
    walk = [start]
    current = nxt
    while current != start:
        walk.append(current)
        candidates = [v for v in neighbours[current] if (min(current, v), max(current, v)) in unused]
        if not candidates:
            return None  # an open chain: the boundary does not close here
        # Prefer returning to the start, so a pinch vertex does not swallow a neighbouring loop.
        following = start if start in candidates else candidates[0]
        unused.discard((min(current, following), max(current, following)))
        current = following
    return walk


def _split_at_repeats(walk: list[int]) -> list[np.ndarray]:
    loops: list[np.ndarray] = []
    stack: list[int] = []
    position: dict[int, int] = {}
    for vertex in walk:
        if vertex in position:
            start = position[vertex]
            loops.append(np.array(stack[start:], dtype=np.int64))
            for removed in stack[start + 1 :]:
                position.pop(removed, None)
            del stack[start + 1 :]
        else:
            position[vertex] = len(stack)
            stack.append(vertex)
    loops.append(np.array(stack, dtype=np.int64))
    return loops


def cap_holes(
    vertices: np.ndarray,
    faces: np.ndarray,
    smoothing_iterations: int = 30,
    fairing: str = "membrane",
    rings: str = "uniform",
) -> CappedMesh:
    """Close every boundary loop with a smooth cap of concentric rings.

    Each loop gets rings of new vertices spaced about one boundary edge length apart, shrinking towards the loop's
    centroid, joined by triangle strips and a final fan. Triangle loops get one triangle. Cap faces are oriented
    consistently with the face next to each boundary edge. Then the inner vertices are placed by the fairing:

    - ``"membrane"``: umbrella (Laplacian) smoothing with the loop fixed, ``smoothing_iterations`` sweeps, which
      approximates a minimal, membrane-like surface rather than the flat cone of a single fan;
    - ``"biharmonic"``: the exact solution of ``L^2 x = 0`` at the inner vertices (``L`` the scale-dependent
      umbrella operator of the capped mesh, `_fair_biharmonic`), with every other vertex fixed. ``L^2`` at an
      inner vertex reaches two edges out, so the loop and the surface ring next to it are its boundary condition:
      the cap meets the surface without a crease (C1, Liepa 2003). Should the solve fail (a singular system on
      degenerate input), the caps get the membrane instead, so a query is never lost to its fairing.

    Parameters
    ----------
    vertices : ndarray of shape (n_vertices, 3)
    faces : ndarray of shape (n_faces, 3)
    smoothing_iterations : int
        Umbrella-smoothing sweeps over the cap's inner vertices for ``"membrane"`` (0: keep the straight rings).
    fairing : {"membrane", "biharmonic"}
    rings : {"uniform", "adaptive"}
        ``"uniform"``: every ring has the loop's vertex count (thin triangles towards the centre); ``"adaptive"``:
        each ring's count shrinks with its circumference (`_ring_cap`), about half the cap's vertices.

    Returns
    -------
    CappedMesh
    """
    if fairing not in FAIRINGS:
        raise ValueError(f"fairing must be one of {FAIRINGS}, not {fairing!r}")
    if rings not in CAP_RINGS:
        raise ValueError(f"rings must be one of {CAP_RINGS}, not {rings!r}")
    vertices = np.asarray(vertices, dtype=np.float64)
    faces = np.asarray(faces, dtype=np.int64)
    loops = boundary_loops(faces)
    directed = _directed_boundary(faces)
    new_vertices: list[np.ndarray] = [vertices]
    new_faces: list[np.ndarray] = [faces]
    next_index = len(vertices)
    cap_blocks: list[tuple[np.ndarray, np.ndarray]] = []
    for loop in loops:
        loop = _orient(loop, directed)
        ring_vertices, cap_faces, inner = _ring_cap(vertices, loop, next_index, rings)
        new_vertices.append(ring_vertices)
        new_faces.append(cap_faces)
        cap_blocks.append((inner, cap_faces))
        next_index += len(ring_vertices)
    all_vertices = np.concatenate(new_vertices)
    all_faces = np.concatenate(new_faces)
    if fairing == "membrane" or not _fair_biharmonic(all_vertices, all_faces, first_inner=len(vertices)):
        for inner, cap_faces in cap_blocks:
            _smooth(all_vertices, cap_faces, inner, smoothing_iterations)
    return CappedMesh(vertices=all_vertices, faces=all_faces, n_original_vertices=len(vertices), loops=loops)


def _directed_boundary(faces: np.ndarray) -> set[tuple[int, int]]:
    half_edges = np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]]).astype(np.int64)
    if len(half_edges) == 0:
        return set()
    n = int(half_edges.max()) + 1
    boundary = boundary_edges(faces)
    undirected = np.sort(half_edges, axis=1)
    on_boundary = np.isin(undirected[:, 0] * n + undirected[:, 1], boundary[:, 0] * n + boundary[:, 1])
    return set(map(tuple, half_edges[on_boundary].tolist()))


def _orient(loop: np.ndarray, directed: set[tuple[int, int]]) -> np.ndarray:
    """Order the loop along its faces' half-edges; cap faces then use each edge reversed, continuing the orientation."""
    forward = sum((int(a), int(b)) in directed for a, b in zip(loop, np.roll(loop, -1), strict=True))
    return loop if forward >= len(loop) / 2 else loop[::-1].copy()


def _ring_cap(
    vertices: np.ndarray, loop: np.ndarray, first_new: int, rings: str = "uniform"
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Concentric rings from the loop to its centroid, about one boundary edge apart (at most 30), then a fan.

    Ring r of n lies at fraction ``1 - r/n`` of the way from the centroid to the loop. ``"uniform"``: every ring
    is the loop scaled, with the loop's vertex count; ``"adaptive"``: ring r has about ``m (1 - r/n)`` vertices
    (at least 3), the loop resampled evenly by arc length and then scaled, so triangles stay near the boundary
    edges' size instead of thinning to slivers at the centre, and the cap has about half the vertices. Rings are
    zipped to the next by arc-length parameter (`_zip_rings`)."""
    m = len(loop)
    if m == 3:
        return np.empty((0, 3)), loop[None, :].copy(), np.empty(0, dtype=np.int64)
    points = vertices[loop]
    centroid = points.mean(axis=0)
    steps = np.linalg.norm(np.roll(points, -1, axis=0) - points, axis=1)
    radius = float(np.linalg.norm(points - centroid, axis=1).mean())
    n_rings = int(np.clip(round(radius / max(float(steps.mean()), 1e-300)), 1, 30))
    arc = np.concatenate([[0.0], np.cumsum(steps)])
    perimeter = max(float(arc[-1]), 1e-300)
    loop_params = arc[:-1] / perimeter
    closed = np.vstack([points, points[:1]])
    ring_indices, ring_params, ring_points = [loop], [loop_params], []
    index = first_new
    for r in range(1, n_rings):
        fraction = 1.0 - r / n_rings
        if rings == "adaptive":
            count = max(3, int(round(m * fraction)))
            params = np.arange(count) / count
            on_loop = np.column_stack([np.interp(params * perimeter, arc, closed[:, axis]) for axis in range(3)])
        else:
            count, params, on_loop = m, loop_params, points
        ring_points.append(centroid + fraction * (on_loop - centroid))
        ring_indices.append(np.arange(index, index + count))
        ring_params.append(params)
        index += count
    centre_index = index
    ring_points.append(centroid[None, :])
    cap_faces: list[tuple[int, int, int]] = []
    for r in range(len(ring_indices) - 1):
        cap_faces += _zip_rings(ring_indices[r], ring_params[r], ring_indices[r + 1], ring_params[r + 1])
    last = ring_indices[-1]
    for i in range(len(last)):
        cap_faces.append((last[(i + 1) % len(last)], last[i], centre_index))
    new_points = np.concatenate(ring_points)
    inner_vertices = np.arange(first_new, first_new + len(new_points))
    return new_points, np.asarray(cap_faces, dtype=np.int64), inner_vertices


def _zip_rings(
    outer: np.ndarray, outer_params: np.ndarray, inner: np.ndarray, inner_params: np.ndarray
) -> list[tuple[int, int, int]]:
    """Triangulate the strip between two closed rings by walking both in parameter order (each parameter in
    [0, 1), both starting at 0), faces oriented as the surface's: ``len(outer) + len(inner)`` triangles. Two
    rings with the same parameters give the quad strip split on the same diagonal each time."""
    n_outer, n_inner = len(outer), len(inner)
    next_outer = np.append(outer_params[1:], 1.0)
    next_inner = np.append(inner_params[1:], 1.0)
    faces, i, k = [], 0, 0
    while i < n_outer or k < n_inner:
        if k == n_inner or (i < n_outer and next_outer[i] <= next_inner[k]):
            faces.append((int(outer[(i + 1) % n_outer]), int(outer[i]), int(inner[k % n_inner])))
            i += 1
        else:
            faces.append((int(outer[i % n_outer]), int(inner[k]), int(inner[(k + 1) % n_inner])))
            k += 1
    return faces


def _smooth(vertices: np.ndarray, cap_faces: np.ndarray, inner: np.ndarray, iterations: int) -> None:
    if iterations <= 0 or inner.size == 0:
        return
    edges = np.concatenate([cap_faces[:, [0, 1]], cap_faces[:, [1, 2]], cap_faces[:, [2, 0]]])
    edges = np.unique(np.sort(edges, axis=1), axis=0)
    local = {int(v): k for k, v in enumerate(inner)}
    sums_index = np.array([local.get(int(a), -1) for a in edges[:, 0]])
    other_index = np.array([local.get(int(b), -1) for b in edges[:, 1]])
    degree = np.zeros(len(inner))
    np.add.at(degree, sums_index[sums_index >= 0], 1)
    np.add.at(degree, other_index[other_index >= 0], 1)
    for _ in range(iterations):
        sums = np.zeros((len(inner), 3))
        np.add.at(sums, sums_index[sums_index >= 0], vertices[edges[sums_index >= 0, 1]])
        np.add.at(sums, other_index[other_index >= 0], vertices[edges[other_index >= 0, 0]])
        vertices[inner] = sums / np.maximum(degree, 1)[:, None]


def _fair_biharmonic(vertices: np.ndarray, faces: np.ndarray, first_inner: int, passes: int = 2) -> bool:
    """Move the vertices from ``first_inner`` on (every cap's inner vertices) to the solution of ``L^2 x = 0``.

    ``L`` is the scale-dependent umbrella operator (Desbrun et al. 1999, the one Liepa 2003 fairs with):
    ``L x_i = 2 / E_i * sum_j (x_j - x_i) / |e_ij|``, ``E_i`` the summed length of the edges at ``i``. Unlike the
    plain umbrella it is a true second difference where edges differ in length: a cap's rings are spaced by its
    radius over its ring count, which on a large loop is many boundary edges, and the plain operator would
    amplify the surface's slope across the loop by that ratio (a balloon). The edge lengths come from the
    current positions, so ``passes`` solves refine them. Only rows of inner vertices are solved, so the original
    surface stays where it is and is the boundary condition (the loop and the ring beyond it); each cap's inner
    vertices reach its loop, so the system is non-singular. (``L^3``, which would continue the curvature too,
    overshoots: on a sphere that lost a small cap its cap bulged 18 % past the sphere, and it ballooned on an open
    face mask's outline.)

    Returns False, with ``vertices`` as they were, when a solve gives non-finite positions (singular system).
    """
    n = len(vertices)
    if first_inner >= n:
        return True
    start = vertices[first_inner:].copy()
    # L^2 at an inner vertex reads the rows of L at it and at its neighbours: keep the edges at those vertices
    inner = np.zeros(n, dtype=bool)
    inner[first_inner:] = True
    active = grow_mask(faces, inner, rings=1)
    edges = np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]])
    edges = np.unique(np.sort(edges[active[edges].any(axis=1)], axis=1), axis=0)
    for _ in range(passes):
        lengths = np.maximum(np.linalg.norm(vertices[edges[:, 0]] - vertices[edges[:, 1]], axis=1), 1e-300)
        inverse = sp.coo_matrix((1.0 / lengths, (edges[:, 0], edges[:, 1])), shape=(n, n))
        inverse = (inverse + inverse.T).tocsr()
        summed = np.bincount(edges.ravel(), weights=np.repeat(lengths, 2), minlength=n)
        degree = sp.diags(np.asarray(inverse.sum(axis=1)).ravel())
        operator = (sp.diags(2.0 / np.maximum(summed, 1e-300)) @ (inverse - degree)).tocsr()
        rows = (operator[first_inner:] @ operator).tocsc()
        unknown, known = rows[:, first_inner:], rows[:, :first_inner]
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", MatrixRankWarning)  # answered below: non-finite positions
            solution = np.asarray(spsolve(unknown.tocsc(), -(known @ vertices[:first_inner]))).reshape(-1, 3)
        if not np.isfinite(solution).all():
            vertices[first_inner:] = start
            return False
        vertices[first_inner:] = solution
    return True
