"""Incomplete versions of a mesh: parts cut from geodesic tips, holes punched into the surface, or balls carved out of
the shape in space (strengths 1-3)."""

from __future__ import annotations

import warnings
from collections.abc import Iterator, Sequence
from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp
from scipy.sparse.csgraph import connected_components, dijkstra

from sparseshape.errors import InvalidMeshError
from sparseshape.mesh import Mesh, boundary_vertex_mask, clean_mesh, triangle_areas

STYLES = ("parts", "holes", "balls")
# The kinds of partial query the evaluation cuts (and `Params.augment` names), and the style that makes each.
PARTIAL_KINDS = {"cuts": "parts", "holes": "holes", "balls": "balls"}
DEFAULT_TARGETS = (0.10, 0.20, 0.30)
# Holes punched per query ("holes" style); every strength grows the same holes.
N_HOLES = 4

# Candidate tips per shape: geodesic extremities (hands, feet, head...), most extreme first.
N_TIPS = 12
# A cut is accepted when its missing rate is within this of the target; otherwise the next candidate is tried.
TOLERANCE = 0.01
# Hole centres are drawn from this many area-weighted random vertices per hole.
_CENTRE_CANDIDATES_PER_HOLE = 16

no_good_cut = (
    "no candidate cut landed within {tol:.0%} of the target missing rate {target:.1%}; "
    "kept the closest one ({rate:.1%})"
)


@dataclass(frozen=True, eq=False)
class IncompleteShape:
    """One incomplete version of a mesh.

    Attributes
    ----------
    vertices : ndarray of shape (n_kept_vertices, 3), float64
        The complete mesh's vertices that are left, in the order of `kept_vertices`.
    faces : ndarray of shape (n_kept_faces, 3), int64
        The faces that are left, indexing `vertices`: every remaining piece (one for ``"parts"``, possibly several
        for ``"holes"`` and ``"balls"``).
    missing_rate : float
        Paper eq. 10: ``(A_complete - A_incomplete) / A_complete``, from surface areas of every remaining piece.
    strength : int
        1, 2 or 3: the level, each cut from the level below.
    target : float
        The cumulative missing rate the cut aimed for.
    removed_faces : ndarray of shape (n_removed,), int64
        Indices into the complete mesh's faces that are absent from `faces`, sorted.
    kept_vertices : ndarray of shape (n_kept_vertices,), int64
        For each row of `vertices`, its index in the complete mesh.
    seeds : tuple of int
        The complete-mesh vertices the removed regions grew from (tips in cut order, or hole centres).
    style : str
        ``"parts"``, ``"holes"`` or ``"balls"``.
    n_pieces : int
        Connected pieces left (vertex-connected, as `sparseshape.mesh.clean_mesh` counts them).
    outside_largest : float
        Share of the incomplete shape's area that lies outside its largest piece (0 for one piece).
    """

    vertices: np.ndarray
    faces: np.ndarray
    missing_rate: float
    strength: int
    target: float
    removed_faces: np.ndarray
    kept_vertices: np.ndarray
    seeds: tuple[int, ...]
    style: str
    n_pieces: int
    outside_largest: float

    @property
    def area(self) -> float:
        return float(triangle_areas(self.vertices, self.faces).sum())

    def query_mesh(self, keep: str = "pieces") -> Mesh:
        """The shape as a cleaned mesh: every piece (``keep="pieces"``, what `describe_query` is given, which then
        decides by ``Params.min_piece_share`` and ``Params.bridge_share`` which pieces it describes), or the
        largest one (``"largest"``)."""
        return clean_mesh(self.vertices, self.faces, keep=keep)


def parse_kinds(spec: str) -> tuple[tuple[str, int], ...]:
    """``"cuts:2,holes:2"`` -> ``(("cuts", 2), ("holes", 2))``: kinds of `PARTIAL_KINDS` at strengths 1..3.

    Raises
    ------
    ValueError
        An item is not ``KIND:STRENGTH`` with a known kind and a strength of 1, 2 or 3.
    """
    parsed = []
    for item in spec.split(","):
        kind, _, strength = item.strip().partition(":")
        if kind not in PARTIAL_KINDS or strength not in ("1", "2", "3"):
            raise ValueError(f"each item is KIND:STRENGTH with KIND in {sorted(PARTIAL_KINDS)} and STRENGTH in "
                             f"1..3, comma-separated; got {item.strip()!r} in {spec!r}")
        parsed.append((kind, int(strength)))
    return tuple(parsed)


def make_incomplete(
    mesh: Mesh,
    strength: int,
    seed: int = 0,
    style: str = "parts",
    targets: Sequence[float] = DEFAULT_TARGETS,
    n_holes: int = N_HOLES,
) -> IncompleteShape:
    """Remove parts (or punch holes) from a mesh, each level from the level below, to cumulative missing rates.

    The levels of one seed are nested (as in the paper's Dataset 2, §5.1, Fig. 4): level k removes more from the
    level k-1 shape until ``targets[k-1]`` of the *complete* mesh's area is gone.

    ``"parts"``: level k cuts one more part, a geodesic ball grown from a geodesic extremity (limbs, heads,
    ...); after each cut only the largest connected piece is kept (the paper assumes a connected query, §6) and
    the area lost with the other pieces counts as missing.

    ``"holes"``: `n_holes` geodesic discs around seeded, spread-out centres on the surface, grown together (one
    radius, distances to the nearest centre) until the level's target is removed; level k grows the same holes
    further. Every remaining piece is kept: a hole that cuts a limb off leaves the limb in the query, as a
    scan with holes would (SHREC'17 "holes").

    ``"balls"``: the same centres, but each hole is a ball in space rather than a disc on the surface: a face goes
    once its farthest vertex is within one (Euclidean) radius of the nearest centre, the radius grown as for
    ``"holes"``. A ball cuts through whatever thin part it meets (a finger, an ear, a handle) and bites any
    surface near it in space (a ball at one knee takes from the other), so its queries have jagged, often
    pinched boundaries and more pieces: holes as another generator would punch them, on which nothing here was
    tuned.

    Parameters
    ----------
    mesh : Mesh
        The complete shape (one connected component).
    strength : int
        1, 2 or 3 (or up to ``len(targets)``).
    seed : int
        Chooses which extremities (or hole centres) are cut; same seed, same cut.
    style : {"parts", "holes", "balls"}
    targets : sequence of float
        Cumulative missing rates per level, increasing, each in (0, 0.9). The paper's Dataset 2 averages
        10.56 %, 19.41 % and 27.75 %; the default is 10 / 20 / 30 %.
    n_holes : int
        Holes per shape for ``"holes"`` (ignored for ``"parts"``).

    Returns
    -------
    IncompleteShape

    Raises
    ------
    ValueError
        Bad `strength`, `style`, `targets` or `n_holes`.
    InvalidMeshError
        The mesh is too small to cut.

    Notes
    -----
    Geodesic distances are approximated by Dijkstra on the edge graph (edge lengths as weights), which
    over-estimates true geodesics by a few percent on irregular meshes: enough to order faces by distance. A face
    is removed once its farthest vertex is inside the ball (or disc). Parts: the face-distance prefix that first
    reaches the target after keeping the largest piece is found by bisection (the kept area only shrinks as the
    ball grows); a candidate whose cut overshoots the target by more than ``TOLERANCE`` (a ball that cut off a big
    piece) is skipped for the next candidate, and if none fits the closest is kept with a ``RuntimeWarning``.
    Holes and balls: the removed area grows face by face, so the prefix closest to the target is exact to one face.
    """
    targets = _check_arguments(strength, style, targets, n_holes)
    *_, last = incomplete_levels(mesh, strength, seed=seed, style=style, targets=targets, n_holes=n_holes)
    return last


def make_incomplete_series(
    mesh: Mesh,
    seed: int = 0,
    style: str = "parts",
    targets: Sequence[float] = DEFAULT_TARGETS,
    n_holes: int = N_HOLES,
) -> list[IncompleteShape]:
    """All strengths 1..len(targets) of one seed: ``[make_incomplete(mesh, k, seed, ...) for k ...]``, in one pass."""
    return list(incomplete_levels(mesh, len(tuple(targets)), seed=seed, style=style, targets=targets, n_holes=n_holes))


def incomplete_levels(
    mesh: Mesh,
    levels: int,
    seed: int = 0,
    style: str = "parts",
    targets: Sequence[float] = DEFAULT_TARGETS,
    n_holes: int = N_HOLES,
) -> Iterator[IncompleteShape]:
    """Yield strengths 1..`levels` of one seed, each computed from the one before (see `make_incomplete`).

    A generator, so a caller can keep the levels that worked when a later one raises.
    """
    targets = _check_arguments(levels, style, targets, n_holes)
    vertices = np.asarray(mesh.vertices, dtype=np.float64)
    faces = np.asarray(mesh.faces, dtype=np.int64)
    if len(faces) < 20:
        raise InvalidMeshError(f"a mesh of {len(faces)} faces is too small to cut")
    rng = np.random.default_rng(seed)
    face_areas = triangle_areas(vertices, faces)
    total_area = float(face_areas.sum())
    graph = _edge_graph(vertices, faces)
    if style in ("holes", "balls"):
        # spaced for the largest target, so that every level of a seed grows the same holes
        centres = _hole_centres(graph, faces, face_areas, n_holes, targets[-1] * total_area, rng)
        order = _disc_order(graph, faces, centres) if style == "holes" else _ball_order(vertices, faces, centres)
        for level in range(levels):
            kept = _holes_prefix(face_areas, total_area, order, targets[level])
            yield _incomplete(vertices, faces, face_areas, kept, level + 1, targets[level], centres, style)
        return
    tips = _extremities(graph, N_TIPS)
    kept = np.ones(len(faces), dtype=bool)
    seeds: list[int] = []
    tip_order = rng.permutation(len(tips))
    for level in range(levels):
        candidates = _candidates(graph, faces, kept, tips, tip_order, seeds, rng)
        kept, chosen = _cut(graph, faces, face_areas, total_area, kept, candidates, targets[level])
        seeds.append(chosen)
        yield _incomplete(vertices, faces, face_areas, kept, level + 1, targets[level], tuple(seeds), style)


def _check_arguments(strength: object, style: str, targets: Sequence[float], n_holes: int) -> tuple[float, ...]:
    targets = tuple(float(t) for t in targets)
    if style not in STYLES:
        raise ValueError(f"style must be one of {STYLES}, got {style!r}")
    if not isinstance(strength, (int, np.integer)) or not 1 <= strength <= len(targets):
        raise ValueError(f"strength must be an integer in 1..{len(targets)}, got {strength!r}")
    if any(not 0.0 < t < 0.9 for t in targets) or any(b <= a for a, b in zip(targets, targets[1:], strict=False)):
        raise ValueError(f"targets must increase within (0, 0.9), got {targets}")
    if not isinstance(n_holes, (int, np.integer)) or n_holes < 1:
        raise ValueError(f"n_holes must be a positive integer, got {n_holes!r}")
    return targets


def _incomplete(
    vertices: np.ndarray,
    faces: np.ndarray,
    face_areas: np.ndarray,
    kept: np.ndarray,
    strength: int,
    target: float,
    seeds: tuple[int, ...],
    style: str,
) -> IncompleteShape:
    """The IncompleteShape of the complete mesh's faces where `kept` is True."""
    kept_faces = faces[kept]
    kept_vertices = np.unique(kept_faces)
    total = float(face_areas.sum())
    piece_areas = _piece_areas(faces, face_areas, kept)
    area = float(piece_areas.sum())
    return IncompleteShape(
        vertices=vertices[kept_vertices],
        faces=np.searchsorted(kept_vertices, kept_faces).astype(np.int64),
        missing_rate=float((total - area) / total),
        strength=int(strength),
        target=float(target),
        removed_faces=np.flatnonzero(~kept).astype(np.int64),
        kept_vertices=kept_vertices.astype(np.int64),
        seeds=tuple(int(s) for s in seeds),
        style=style,
        n_pieces=int(len(piece_areas)),
        outside_largest=float(1.0 - piece_areas.max() / area) if area > 0 else 0.0,
    )


# ----------------------------------------------------------------------------------------------------
# holes


def _hole_centres(
    graph: sp.csr_matrix,
    faces: np.ndarray,
    face_areas: np.ndarray,
    n_holes: int,
    largest_removed_area: float,
    rng: np.random.Generator,
) -> tuple[int, ...]:
    """`n_holes` vertices drawn by area (seeded), at least two hole radii apart where the surface allows.

    The radius is that of a flat disc holding one hole's share of the largest level's area; where no candidate is
    that far from the centres so far, the required distance shrinks until one is.
    """
    n = graph.shape[0]
    if n < n_holes:
        raise InvalidMeshError(f"a mesh of {n} vertices cannot hold {n_holes} holes")
    vertex_area = np.bincount(faces.ravel(), weights=np.repeat(face_areas / 3.0, 3), minlength=n)
    size = min(n, _CENTRE_CANDIDATES_PER_HOLE * n_holes)
    candidates = rng.choice(n, size=size, replace=False, p=vertex_area / vertex_area.sum())
    separation = 2.0 * np.sqrt(largest_removed_area / n_holes / np.pi)
    centres: list[int] = []
    nearest = np.full(n, np.inf)
    while len(centres) < n_holes:
        for vertex in candidates:
            if len(centres) < n_holes and nearest[vertex] >= separation:
                centres.append(int(vertex))
                nearest = np.minimum(nearest, dijkstra(graph, directed=False, indices=int(vertex)))
        separation *= 0.7
    return tuple(centres)


def _disc_order(graph: sp.csr_matrix, faces: np.ndarray, centres: tuple[int, ...]) -> np.ndarray:
    """Faces in the order the holes swallow them: by the distance of their farthest vertex to the nearest centre."""
    distance = dijkstra(graph, directed=False, indices=list(centres), min_only=True)
    return np.argsort(distance[faces].max(axis=1), kind="stable")


def _ball_order(vertices: np.ndarray, faces: np.ndarray, centres: tuple[int, ...]) -> np.ndarray:
    """Faces in the order balls around the centres swallow them: by the straight-line distance of their farthest
    vertex to the nearest centre."""
    distance = np.full(len(vertices), np.inf)
    for centre in centres:
        distance = np.minimum(distance, np.linalg.norm(vertices - vertices[centre], axis=1))
    return np.argsort(distance[faces].max(axis=1), kind="stable")


def _holes_prefix(face_areas: np.ndarray, total_area: float, order: np.ndarray, target: float) -> np.ndarray:
    """Kept-face mask after removing the prefix of `order` whose area is closest to ``target * total_area``."""
    removed_area = np.cumsum(face_areas[order])
    goal = target * total_area
    count = int(np.searchsorted(removed_area, goal)) + 1  # the first prefix that reaches the goal
    count = min(count, len(order) - 1)
    if count > 1 and abs(removed_area[count - 2] - goal) < abs(removed_area[count - 1] - goal):
        count -= 1
    kept = np.ones(len(order), dtype=bool)
    kept[order[:count]] = False
    return kept


# ----------------------------------------------------------------------------------------------------
# parts


def _edge_graph(vertices: np.ndarray, faces: np.ndarray) -> sp.csr_matrix:
    edges = np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]])
    edges = np.unique(np.sort(edges, axis=1), axis=0)
    lengths = np.linalg.norm(vertices[edges[:, 0]] - vertices[edges[:, 1]], axis=1)
    lengths = np.maximum(lengths, 1e-12)  # an explicit zero would read as "no edge"
    n = len(vertices)
    graph = sp.coo_matrix((lengths, (edges[:, 0], edges[:, 1])), shape=(n, n))
    return (graph + graph.T).tocsr()


def _restrict(graph: sp.csr_matrix, faces: np.ndarray, kept: np.ndarray) -> sp.csr_matrix:
    """The edge graph of the kept faces only (edges of removed faces that no kept face shares are dropped)."""
    kept_faces = faces[kept]
    edges = np.concatenate([kept_faces[:, [0, 1]], kept_faces[:, [1, 2]], kept_faces[:, [2, 0]]])
    n = graph.shape[0]
    mask = sp.coo_matrix((np.ones(len(edges)), (edges[:, 0], edges[:, 1])), shape=(n, n)).tocsr()
    mask = ((mask + mask.T) > 0).astype(np.float64)
    return graph.multiply(mask).tocsr()


def _extremities(graph: sp.csr_matrix, count: int) -> np.ndarray:
    """Geodesic extremities (tips of limbs, heads, tails), most extreme first.

    Average geodesic distance (AGD, approximated from farthest-point samples) is largest at the ends of
    protrusions; the tips are the local maxima of AGD over 3 edge rings that lie above the median AGD, picked
    greedily from the highest and kept at least 10 % of the diameter apart. Falls back to the farthest-point
    samples themselves when fewer than two such maxima exist (a sphere, a plate).
    """
    n = graph.shape[0]
    first = int(np.argmax(_finite(dijkstra(graph, directed=False, indices=0))))
    samples = [first]
    rows = [_finite(dijkstra(graph, directed=False, indices=first))]
    nearest = rows[0].copy()
    for _ in range(min(2 * count, n) - 1):
        nxt = int(np.argmax(nearest))
        if nearest[nxt] <= 0:
            break
        samples.append(nxt)
        rows.append(_finite(dijkstra(graph, directed=False, indices=nxt)))
        nearest = np.minimum(nearest, rows[-1])
    distances = np.vstack(rows)
    agd = distances.mean(axis=0)
    diameter = float(distances.max())
    neighbourhood = (graph > 0).astype(np.float64)
    reach = sp.identity(n, format="csr") + neighbourhood
    ring3 = (reach @ reach @ reach).tocsr()
    # the largest AGD within 3 rings of each vertex
    local_max = np.array([agd[ring3.indices[ring3.indptr[i] : ring3.indptr[i + 1]]].max() for i in range(n)])
    maxima = np.flatnonzero((agd >= local_max) & (agd >= np.median(agd)))
    maxima = maxima[np.argsort(-agd[maxima], kind="stable")]
    tips: list[int] = []
    separation = np.full(n, np.inf)
    for vertex in maxima:
        if len(tips) == count:
            break
        if separation[vertex] < 0.1 * diameter:
            continue
        tips.append(int(vertex))
        separation = np.minimum(separation, _finite(dijkstra(graph, directed=False, indices=vertex)))
    if len(tips) < 2:
        return np.asarray(samples[:count], dtype=np.int64)
    return np.asarray(tips, dtype=np.int64)


def _finite(distance: np.ndarray) -> np.ndarray:
    return np.where(np.isfinite(distance), distance, 0.0)


def _candidates(
    graph: sp.csr_matrix,
    faces: np.ndarray,
    kept: np.ndarray,
    tips: np.ndarray,
    order: np.ndarray,
    seeds: list[int],
    rng: np.random.Generator,
) -> list[int]:
    """Seed vertices to try for the next cut, best first."""
    current = _restrict(graph, faces, kept)
    present = np.zeros(graph.shape[0], dtype=bool)
    present[faces[kept].ravel()] = True
    boundary = boundary_vertex_mask(faces[kept], graph.shape[0])
    far_from_cut = np.full(graph.shape[0], np.inf)
    if boundary.any():
        far_from_cut = dijkstra(current, directed=False, indices=np.flatnonzero(boundary), min_only=True)
    pool = [int(t) for t in tips[order] if present[t] and int(t) not in seeds]
    if not pool:
        pool = [int(v) for v in rng.permutation(np.flatnonzero(present))[:N_TIPS]]
    # prefer seeds away from existing cuts, so a new level removes a new part instead of widening the old cut
    reach = np.array([far_from_cut[v] for v in pool])
    finite_reach = np.where(np.isfinite(reach), reach, np.inf)
    limit = 0.25 * np.max(np.where(np.isfinite(finite_reach), finite_reach, 0.0)) if boundary.any() else -1.0
    preferred = [v for v, r in zip(pool, finite_reach, strict=True) if r >= limit]
    others = [v for v, r in zip(pool, finite_reach, strict=True) if r < limit]
    return preferred + others


def _cut(
    graph: sp.csr_matrix,
    faces: np.ndarray,
    face_areas: np.ndarray,
    total_area: float,
    kept: np.ndarray,
    candidates: list[int],
    target: float,
) -> tuple[np.ndarray, int]:
    """Try candidates in order; return the first cut within TOLERANCE of `target` (else the closest)."""
    current = _restrict(graph, faces, kept)
    best: tuple[float, np.ndarray, int, float] | None = None
    for vertex in candidates:
        distance = dijkstra(current, directed=False, indices=vertex)
        face_distance = distance[faces].max(axis=1)
        face_distance[~kept] = -1.0  # already removed: always "inside"
        face_distance[~np.isfinite(face_distance)] = np.inf  # another piece: never reached
        order = np.argsort(face_distance, kind="stable")
        already = int((~kept).sum())
        result = _bisect_prefix(faces, face_areas, total_area, order, already, target)
        if result is None:
            continue
        rate, new_kept = result
        error = abs(rate - target)
        if best is None or error < best[0]:
            best = (error, new_kept, vertex, rate)
        if error <= TOLERANCE:
            break
    if best is None:
        raise InvalidMeshError(f"could not cut the mesh to a missing rate of {target:.1%}")
    if best[0] > TOLERANCE:
        warnings.warn(no_good_cut.format(tol=TOLERANCE, target=target, rate=best[3]), RuntimeWarning, stacklevel=3)
    return best[1], best[2]


def _bisect_prefix(
    faces: np.ndarray,
    face_areas: np.ndarray,
    total_area: float,
    order: np.ndarray,
    already: int,
    target: float,
) -> tuple[float, np.ndarray] | None:
    """Smallest number of removed faces (in `order`) whose largest remaining piece misses >= target."""

    def evaluate(n_removed: int) -> tuple[float, np.ndarray]:
        kept = np.ones(len(faces), dtype=bool)
        kept[order[:n_removed]] = False
        kept = _largest_piece(faces, face_areas, kept)
        return 1.0 - float(face_areas[kept].sum()) / total_area, kept

    low, high = already, len(faces) - 1
    rate_high, kept_high = evaluate(high)
    if rate_high < target:
        return None
    while high - low > 1:
        middle = (low + high) // 2
        rate, kept = evaluate(middle)
        if rate >= target:
            high, rate_high, kept_high = middle, rate, kept
        else:
            low = middle
    # the last face may overshoot more than stopping one short undershoots
    rate_low, kept_low = evaluate(low)
    if low > already and abs(rate_low - target) < abs(rate_high - target):
        return rate_low, kept_low
    return rate_high, kept_high


def _largest_piece(faces: np.ndarray, face_areas: np.ndarray, kept: np.ndarray) -> np.ndarray:
    """Keep only the faces of the largest (by area) vertex-connected piece of the kept faces."""
    index = np.flatnonzero(kept)
    if len(index) == 0:
        return kept
    face_labels, piece_area = _pieces(faces, face_areas, index)
    result = np.zeros_like(kept)
    result[index[face_labels == int(np.argmax(piece_area))]] = True
    return result


def _piece_areas(faces: np.ndarray, face_areas: np.ndarray, kept: np.ndarray) -> np.ndarray:
    """Area of each vertex-connected piece of the kept faces."""
    index = np.flatnonzero(kept)
    return _pieces(faces, face_areas, index)[1] if len(index) else np.zeros(0)


def _pieces(faces: np.ndarray, face_areas: np.ndarray, index: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The piece of each face in ``faces[index]`` and the area of each piece (pieces share vertices, not edges)."""
    sub = faces[index]
    n = int(faces.max()) + 1
    edges = np.concatenate([sub[:, [0, 1]], sub[:, [1, 2]]])
    adjacency = sp.coo_matrix((np.ones(len(edges), dtype=np.int8), (edges[:, 0], edges[:, 1])), shape=(n, n))
    _, labels = connected_components(adjacency, directed=False)
    # number the pieces that hold faces 0..k-1 (isolated vertices of removed faces are pieces of their own)
    used, face_labels = np.unique(labels[sub[:, 0]], return_inverse=True)
    return face_labels.reshape(-1), np.bincount(face_labels.reshape(-1), weights=face_areas[index], minlength=len(used))
