"""From eq. 9 distances to a ranking: per-dictionary calibration against hubs, and a trimmed mean for partial queries.

None of this is in the paper, which ranks by the raw mean reconstruction error. All of it is measured by
``sparseshape evaluate`` (`sparseshape.evaluation`, docs/evaluation.md, issue 13), and all of it is off in
`Ranking()`.

Calibration. Some dictionaries reconstruct almost any descriptor well (a *hub*: on watertight07 one hand was the
nearest neighbour of 29 shapes). Scoring every dictionary once against a calibration sample of descriptor sets gives
its distance distribution to shapes it does not describe, and ranking by the distance relative to that
distribution takes the hub's advantage away:

- ``znorm``: ``(d - mean_j) / std_j`` (Z-norm, from speaker verification);
- ``csls``: ``d - r_j`` with ``r_j`` the mean of dictionary j's ``csls_k`` smallest sample distances (the
  cross-domain similarity local scaling of Conneau et al. 2018, written for distances; the query's own term is
  the same for every candidate and drops out of its ranking).

Trimming. A partial query's descriptors near its cut or holes are the least like any complete shape's, whatever
the band excluded around the boundary. ``trim < 1`` averages only that share of a query's descriptors, the ones
the candidate's dictionary reconstructs best: a partial match, "the query is a part of this shape".

Diffusion. A library whose classes are clusters lets a query reach the shapes near its nearest ones: its
ranking re-ranked by a walk over the library's neighbour graph (`diffused`, `library_graph`), a transductive
lever of the retrieval literature. The `robust` preset walks complete queries (docs/method.md §8): the service
stores each shape's `neighbour_links` (`app.services.links`) and the evaluation builds the same graph. The
mutual proximity of a complete query's distances (`mutual_proximity`), which needs each candidate's column of the
library's own ranking, and the smoothing of a partial query's scores over the graph (`smoothed`) are evaluation
options only (docs/evaluation.md, "Stop 37").

Each applies to queries with a boundary (partial) or without (complete) as `Ranking.scope` / by definition says;
which descriptors or distances a caller passes decides nothing else.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, replace

import numpy as np
from scipy import sparse

CALIBRATIONS = ("none", "znorm", "csls")
SCOPES = ("complete", "all")
SAMPLES = ("library", "procedural")
FUSION_SCALES = ("std", "robust", "rank")


@dataclass(frozen=True)
class Ranking:
    """How distances become a ranking. The defaults are the paper's: raw eq. 9, the plain mean.

    Attributes
    ----------
    calibration : {"none", "znorm", "csls"}
        Per-dictionary calibration (module docstring).
    scope : {"complete", "all"}
        Which queries are calibrated or fused: only those without a boundary (complete shapes), or every query.
    fusion : float in [0, 1]
        Weight of a global descriptor's distances (HKS bag-of-features) in a fusion with ours, each row
        standardised over the candidates first (`fuse`); 0: ours alone.
    dna_fusion : float in [0, 1 - fusion]
        Weight of Shape-DNA distances (`sparseshape.bof.shape_dna_distances`) in the same fusion.
    covariance_fusion : float in [0, 1 - fusion - dna_fusion]
        Weight of the log-Euclidean distance between the covariances of the two shapes' own descriptors
        (`sparseshape.covariance`) in the same fusion, ours weighing ``1 - fusion - dna_fusion -
        covariance_fusion - distribution_fusion``.
    distribution_fusion : float in [0, 1 - fusion - dna_fusion - covariance_fusion]
        Weight of the L1 distance between the two shapes' shape distributions (`sparseshape.distribution`, the
        one extrinsic global descriptor) in the same fusion.
    partial_covariance_fusion : float in [0, 1]
        With ``scope="complete"``: a query *with* a boundary is fused too, with the covariance row alone at this
        weight, its distance to each candidate that to the nearer of the candidate's own covariance and its
        partial version's (`sparseshape.covariance.partial_distances`); 0: partial queries by eq. 9 alone.
    partial_distribution_fusion : float in [0, 1 - partial_covariance_fusion]
        With ``scope="complete"``: a query with a boundary is fused with the shape-distribution distance too, at this
        weight, to the nearer of the candidate's own shape distribution and its partial version's
        (`sparseshape.distribution.partial_distribution_distances`).
    partial_bof_fusion : float in [0, 1 - partial_covariance_fusion - partial_distribution_fusion]
        With ``scope="complete"``: a query with a boundary is fused with the L1 distance between HKS
        bag-of-features histograms too, at this weight: the histogram of the query's capped surface
        (`ShapeDescription.capped_features`) to the nearer of the candidate's own and its partial version's
        (`sparseshape.bof.partial_l1_distances`).
    partial_dna_fusion : float in [0, 1 - the three partial weights above]
        The same for Shape-DNA (`sparseshape.bof.partial_shape_dna_distances`).
    fusion_scale : {"std", "robust", "rank"}
        How each row is put on a common scale before the fusion (`standardised`): minus its mean over its
        standard deviation; minus its median over its scaled median absolute deviation; or how many candidates
        are closer, over their number less one (in [0, 1]).
    trim : float in (0, 1]
        Share of a query's descriptors averaged for a query with a boundary: those reconstructed best.
    csls_k : int
        Neighbours in the ``csls`` mean.
    sample : {"library", "procedural"}
        What the calibration statistics come from: library shapes (an evaluation leaves the query's source out),
        or the fixed procedural shapes of `sparseshape.calibration` (a function of the dictionary alone).
    sample_shapes : int
        With ``sample="library"``: at most this many library shapes, those first in the order of their content
        hash (an order no arrival order changes, `sparseshape.calibration.library_sample`); 0: every one.
    expansion : int
        Query expansion (`expanded`): the ranking of every query is blended with the library's own rankings
        from its ``expansion`` nearest candidates; 0: off.
    expansion_weight : float in [0, 1)
        The library rankings' share of the blend.
    mutual_proximity : bool
        Rank a complete query by the empirical mutual proximity of its fused distances (`mutual_proximity`):
        against the query's own distances and each candidate's as the library's complete queries see it.
    diffusion : int
        Diffusion over the library's neighbour graph (`diffused`) for queries without a boundary: each library
        shape linked to its ``diffusion`` nearest, the query's mass spread from its ``diffusion`` nearest; 0: off.
    diffusion_partial : bool
        Diffuse queries with a boundary too.
    diffusion_alpha : float in [0, 1)
        How much of the mass moves on at each step (the rest returns to the query's nearest).
    diffusion_blend : float in [0, 1]
        The share of the query's own ranking in the result; the diffused ranking has the rest.
    partial_smoothing : float in [0, 1)
        For queries with a boundary: each candidate's score blended with the mean score of its neighbours in the
        library's graph (`smoothed`, links as for ``diffusion``, 5 when that is 0); 0: off.
    symmetric : bool
        Rank a complete query (no boundary) by the mean of both directions of eq. 9: the query's descriptors
        under the candidate's dictionary and the candidate's descriptors under the query's (`symmetrised`). A hub
        dictionary explains the query well, but the query's dictionary explains the hub's varied descriptors
        badly. Never for a query with a boundary: a partial query's dictionary lacks what it is missing.
    """

    calibration: str = "none"
    scope: str = "complete"
    trim: float = 1.0
    csls_k: int = 10
    fusion: float = 0.0
    symmetric: bool = False
    dna_fusion: float = 0.0
    sample: str = "library"
    sample_shapes: int = 0
    expansion: int = 0
    expansion_weight: float = 0.5
    fusion_scale: str = "std"
    covariance_fusion: float = 0.0
    partial_covariance_fusion: float = 0.0
    partial_distribution_fusion: float = 0.0
    partial_bof_fusion: float = 0.0
    partial_dna_fusion: float = 0.0
    distribution_fusion: float = 0.0
    mutual_proximity: bool = False
    diffusion: int = 0
    diffusion_partial: bool = False
    diffusion_alpha: float = 0.5
    diffusion_blend: float = 0.5
    partial_smoothing: float = 0.0
    diffusion_normalisation: str = "walk"

    def __post_init__(self) -> None:
        if self.fusion_scale not in FUSION_SCALES:
            raise ValueError(f"fusion_scale must be one of {FUSION_SCALES}; got {self.fusion_scale!r}")
        if self.calibration not in CALIBRATIONS:
            raise ValueError(f"calibration must be one of {CALIBRATIONS}; got {self.calibration!r}")
        if self.sample not in SAMPLES:
            raise ValueError(f"sample must be one of {SAMPLES}; got {self.sample!r}")
        if self.scope not in SCOPES:
            raise ValueError(f"scope must be one of {SCOPES}; got {self.scope!r}")
        if not 0 < self.trim <= 1:
            raise ValueError(f"trim must be in (0, 1]; got {self.trim}")
        if not 0 <= self.fusion <= 1:
            raise ValueError(f"fusion must be in [0, 1]; got {self.fusion}")
        if not 0 <= self.dna_fusion <= 1 - self.fusion:
            raise ValueError(f"dna_fusion must be in [0, 1 - fusion]; got {self.dna_fusion}")
        if not 0 <= self.covariance_fusion <= 1 - self.fusion - self.dna_fusion + 1e-12:
            raise ValueError(
                f"covariance_fusion must be in [0, 1 - fusion - dna_fusion]; got {self.covariance_fusion}"
            )
        if not 0 <= self.distribution_fusion <= 1 - self.fusion - self.dna_fusion - self.covariance_fusion + 1e-12:
            raise ValueError(
                "distribution_fusion must be in [0, 1 - fusion - dna_fusion - covariance_fusion]; got "
                f"{self.distribution_fusion}"
            )
        if not 0 <= self.partial_covariance_fusion <= 1:
            raise ValueError(f"partial_covariance_fusion must be in [0, 1]; got {self.partial_covariance_fusion}")
        if not 0 <= self.partial_distribution_fusion <= 1 - self.partial_covariance_fusion + 1e-12:
            raise ValueError(
                "partial_distribution_fusion must be in [0, 1 - partial_covariance_fusion]; got "
                f"{self.partial_distribution_fusion}"
            )
        partial_weights = (self.partial_covariance_fusion, self.partial_distribution_fusion, self.partial_bof_fusion,
                           self.partial_dna_fusion)
        if min(partial_weights) < 0 or sum(partial_weights) > 1 + 1e-12:
            raise ValueError("partial_bof_fusion and partial_dna_fusion must be >= 0 and the four partial weights "
                             f"sum to at most 1; got {partial_weights}")
        if sum(partial_weights) > 0 and self.scope == "all":
            raise ValueError("the partial fusion weights are for scope 'complete' (scope 'all' fuses partial queries "
                             "as complete ones)")
        if self.sample_shapes < 0:
            raise ValueError(f"sample_shapes must be >= 0 (0: every library shape); got {self.sample_shapes}")
        if self.csls_k < 1:
            raise ValueError(f"csls_k must be >= 1; got {self.csls_k}")
        if self.expansion < 0:
            raise ValueError(f"expansion must be >= 0 (0: off); got {self.expansion}")
        if not 0 <= self.expansion_weight < 1:
            raise ValueError(f"expansion_weight must be in [0, 1); got {self.expansion_weight}")
        if self.diffusion < 0:
            raise ValueError(f"diffusion must be >= 0 (0: off); got {self.diffusion}")
        if not 0 <= self.diffusion_alpha < 1:
            raise ValueError(f"diffusion_alpha must be in [0, 1); got {self.diffusion_alpha}")
        if not 0 <= self.diffusion_blend <= 1:
            raise ValueError(f"diffusion_blend must be in [0, 1]; got {self.diffusion_blend}")
        if self.diffusion_normalisation not in ("walk", "symmetric"):
            raise ValueError("diffusion_normalisation must be 'walk' or 'symmetric'; got "
                             f"{self.diffusion_normalisation!r}")
        if not 0 <= self.partial_smoothing < 1:
            raise ValueError(f"partial_smoothing must be in [0, 1); got {self.partial_smoothing}")

    def calibrates(self, has_boundary: bool) -> bool:
        """Whether a query with (or without) a boundary is ranked by calibrated distances."""
        return self.calibration != "none" and (self.scope == "all" or not has_boundary)

    def fuses(self, has_boundary: bool) -> bool:
        """Whether a query with (or without) a boundary is ranked by a fusion with the global descriptor."""
        fused = self.fusion > 0 or self.dna_fusion > 0 or self.covariance_fusion > 0 or self.distribution_fusion > 0
        partial = (self.partial_covariance_fusion, self.partial_distribution_fusion, self.partial_bof_fusion,
                   self.partial_dna_fusion)
        if has_boundary and max(partial) > 0:
            return True
        return fused and (self.scope == "all" or not has_boundary)

    def trims(self, has_boundary: bool) -> bool:
        return has_boundary and self.trim < 1


def symmetrised(forward: np.ndarray) -> np.ndarray:
    """``(D + D.T) / 2`` of a square matrix of eq. 9 distances, ``D[i, j]`` the error of shape i's descriptors
    under shape j's dictionary: each pair's distance in both directions, averaged."""
    D = np.asarray(forward, dtype=np.float64)
    if D.ndim != 2 or D.shape[0] != D.shape[1]:
        raise ValueError(f"a square matrix of distances is needed; got shape {D.shape}")
    return (D + D.T) / 2


def trimmed_mean(errors: np.ndarray, trim: float) -> float:
    """Mean of the ``ceil(trim * n)`` smallest of ``errors`` (at least one); ``trim = 1`` is the plain mean."""
    errors = np.asarray(errors, dtype=np.float64)
    keep = max(1, math.ceil(trim * errors.size))
    if keep >= errors.size:
        return float(errors.mean())
    return float(np.partition(errors, keep - 1)[:keep].mean())


def calibration_stats(
    sample_distances: np.ndarray, calibration: str, csls_k: int = 10
) -> tuple[np.ndarray, np.ndarray]:
    """Each dictionary's ``(shift, scale)`` from its distances to a calibration sample.

    Parameters
    ----------
    sample_distances : ndarray of shape (n_samples, n_dictionaries)
        Eq. 9 distance of each sample descriptor set to each dictionary; NaN where a pair must not count (a
        dictionary's own shape in the sample, a left-out query source). Each column needs two finite values.
    calibration : {"znorm", "csls"}
    csls_k : int

    Returns
    -------
    shift, scale : ndarrays of shape (n_dictionaries,)
        Rank by ``(d - shift) / scale`` (`calibrate`).
    """
    C = np.asarray(sample_distances, dtype=np.float64)
    counts = np.sum(np.isfinite(C), axis=0)
    if C.ndim != 2 or np.any(counts < 2):
        raise ValueError("every dictionary needs at least two finite calibration distances")
    if calibration == "znorm":
        shift = np.nanmean(C, axis=0)
        scale = np.nanstd(C, axis=0)
        # a degenerate sample (all distances equal) leaves the distance uncalibrated rather than infinite
        floor = 1e-12 * np.maximum(np.abs(shift), 1e-300)
        return shift, np.where(scale > floor, scale, 1.0)
    if calibration == "csls":
        ordered = np.sort(np.where(np.isfinite(C), C, np.inf), axis=0)  # NaN last, as +inf
        k = np.minimum(csls_k, counts)
        nearest = np.where(np.arange(C.shape[0])[:, None] < k[None, :], ordered, 0.0)
        return nearest.sum(axis=0) / k, np.ones(C.shape[1])
    raise ValueError(f"calibration must be 'znorm' or 'csls' here; got {calibration!r}")


def calibrate(distances: np.ndarray, shift: np.ndarray, scale: np.ndarray) -> np.ndarray:
    """``(distances - shift) / scale``, per dictionary (the last axis)."""
    return (np.asarray(distances, dtype=np.float64) - shift) / scale


def standardised(distances: np.ndarray, exclude: int | None = None, scale: str = "std") -> np.ndarray:
    """A query's distances on a scale shared across descriptors, from the candidates' finite values (``exclude``,
    a position, left out of the statistics and transformed as the others): minus their mean over their standard
    deviation (``"std"``); minus their median over 1.4826 times their median absolute deviation (``"robust"``,
    which a few far candidates do not compress); or the number of candidates closer, over their number
    less one (``"rank"``, in [0, 1])."""
    values = np.asarray(distances, dtype=np.float64)
    mask = np.isfinite(values)
    if exclude is not None:
        mask[exclude] = False
    if not mask.any():
        return values.copy()
    reference = values[mask]
    if scale == "rank":
        return np.searchsorted(np.sort(reference), values, side="left") / max(len(reference) - 1, 1)
    if scale == "robust":
        centre = np.median(reference)
        spread = 1.4826 * np.median(np.abs(reference - centre))
    else:
        centre = reference.mean()
        spread = reference.std() if len(reference) > 1 else 0.0
    return (values - centre) / (spread if spread > 0 else 1.0)


def fuse(
    ours: np.ndarray,
    other: np.ndarray,
    weight: float,
    exclude: int | None = None,
    also: Sequence[tuple[np.ndarray, float]] = (),
    scale: str = "std",
) -> np.ndarray:
    """``(1 - weight) * standardised(ours) + weight * standardised(other)``: a late fusion of two distances whose
    scales have nothing in common. Each ``(distances, weight)`` of ``also`` joins it the same way, its weight
    taken from ours; ``scale`` is `standardised`'s (`Ranking.fusion_scale`)."""
    fused = weight * standardised(other, exclude, scale)
    for distances, extra in also:
        fused += extra * standardised(distances, exclude, scale)
        weight += extra
    return (1 - weight) * standardised(ours, exclude, scale) + fused


def expanded(
    distances: np.ndarray, library: np.ndarray, k: int, weight: float, exclude: int | None = None
) -> np.ndarray:
    """A query's distances blended with the library's own from its ``k`` nearest candidates (average query
    expansion, written for distances): ``(1 - weight) * z + weight * mean_t z_t``, with ``z`` the query's
    distances standardised over the candidates and ``z_t`` candidate t's row of ``library`` standardised the
    same way, t counted as its own nearest. Shapes close to several of the query's best candidates move up:
    a look-alike of another class that outscores the right shapes alone is outvoted by their neighbours.

    Parameters
    ----------
    distances : ndarray of shape (n,)
        The query's distance to every candidate.
    library : ndarray of shape (n, n)
        ``library[t, j]``: how candidate t (as a complete query) ranks candidate j; the diagonal is ignored.
    exclude : int, optional
        A candidate the query must never be ranked against (its own source): not a neighbour, not counted in
        any standardisation, its value returned as it was.
    """
    z = standardised(distances, exclude)
    candidates = np.flatnonzero(np.isfinite(z))
    if exclude is not None:
        candidates = candidates[candidates != exclude]
    if k == 0 or weight == 0 or candidates.size < 2:
        return z
    nearest = candidates[np.argsort(z[candidates], kind="stable")[: min(k, candidates.size)]]
    votes = np.zeros_like(z)
    for t in nearest:
        row = np.array(library[t], dtype=np.float64)
        row[t] = np.nan
        if exclude is not None:
            row[exclude] = np.nan
        zt = standardised(row)
        zt[t] = np.nanmin(zt)  # a candidate is its own nearest neighbour
        votes += np.where(np.isfinite(zt), zt, 0.0)
    blended = (1 - weight) * z + weight * votes / nearest.size
    if exclude is not None:
        blended[exclude] = distances[exclude]
    return blended


def mutual_proximity(distances: np.ndarray, library: np.ndarray, exclude: int | None = None) -> np.ndarray:
    """Empirical mutual proximity (Schnitzer et al. 2012; Feldbauer & Flexer 2019), lower is nearer: ``1 -
    P(the query's other candidates are farther than d_j) * P(the library's shapes are farther from j than
    d_j)``, the second share over column j of ``library`` (``library[t, j]``: shape t's distance to j as a
    complete query), its diagonal, non-finite entries and the ``exclude`` row (the query's source) left out. A
    hub, near to everything, is near to the query by its column's standards only when it is very near: the
    hub's advantage goes. ``exclude`` and candidates without a finite distance keep theirs."""
    distances = np.asarray(distances, dtype=np.float64)
    library = np.asarray(library, dtype=np.float64)
    n = distances.shape[0]
    usable = np.isfinite(distances)
    if exclude is not None:
        usable[exclude] = False
    out = distances.copy()
    values = np.sort(distances[usable])
    if values.size < 2:
        return out
    farther = values.size - np.searchsorted(values, distances[usable], side="right")
    own = farther / (values.size - 1)
    seen = np.isfinite(library)
    seen[np.arange(n), np.arange(n)] = False
    if exclude is not None:
        seen[exclude] = False
    columns = library[:, usable]
    counted = seen[:, usable]
    beyond = ((columns > distances[usable][None, :]) & counted).sum(axis=0)
    total = counted.sum(axis=0)
    theirs = np.divide(beyond, total, out=np.zeros(beyond.shape), where=total > 0)
    out[usable] = 1.0 - own * theirs
    return out


def neighbour_affinities(distances: np.ndarray, k: int, exclude: np.ndarray | None = None) -> np.ndarray:
    """Gaussian affinities of a row's ``k`` nearest candidates, zero elsewhere: ``exp(-((d - d_1) / (d_k -
    d_1))^2)``, with ``d_1`` and ``d_k`` the nearest and the k-th nearest distance, so any affine rescaling of
    the row gives the same affinities. ``exclude``: a boolean mask of candidates that are never neighbours."""
    usable = np.isfinite(distances)
    if exclude is not None:
        usable &= ~exclude
    candidates = np.flatnonzero(usable)
    affinities = np.zeros(distances.shape, dtype=np.float64)
    if candidates.size == 0 or k == 0:
        return affinities
    nearest = candidates[np.argsort(distances[candidates], kind="stable")[:k]]
    offsets = distances[nearest] - distances[nearest[0]]
    width = offsets[-1] if offsets[-1] > 0 else 1.0
    affinities[nearest] = np.exp(-((offsets / width) ** 2))
    return affinities


def neighbour_links(library: np.ndarray, k: int) -> tuple[np.ndarray, np.ndarray]:
    """Each library shape's ``k`` nearest others and their `neighbour_affinities`: what a service would store per
    shape (row t of ``library``, t as a complete query, itself never a neighbour). Returns ``(neighbours,
    affinities)``, both ``(n, k)``; ``-1`` and ``0`` where a row has fewer than ``k`` finite candidates."""
    n = len(library)
    neighbours = np.full((n, k), -1, dtype=np.int64)
    affinities = np.zeros((n, k), dtype=np.float64)
    itself = np.zeros(n, dtype=bool)
    for t in range(n):
        itself[t] = True
        linked, weights = strongest_links(np.asarray(library[t], dtype=np.float64), k, itself)
        itself[t] = False
        neighbours[t, : linked.size] = linked
        affinities[t, : linked.size] = weights
    return neighbours, affinities


def strongest_links(distances: np.ndarray, k: int, exclude: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """A row's `neighbour_affinities` as a list: the positions of its (up to) ``k`` nearest candidates, strongest
    first, and their affinities; what one shape's links are (`neighbour_links`, `app.services.links`)."""
    row = neighbour_affinities(distances, k, exclude)
    linked = np.flatnonzero(row)
    linked = linked[np.argsort(-row[linked], kind="stable")]
    return linked, row[linked]


def links_graph(neighbours: np.ndarray, affinities: np.ndarray) -> sparse.csr_matrix:
    """The symmetric neighbour graph of `neighbour_links`' lists: each link averaged with its reverse (0 where
    there is none), each shape linked to itself with weight 1. Sparse: ``n * (2k + 1)`` entries at most."""
    n = len(neighbours)
    rows = np.repeat(np.arange(n), neighbours.shape[1])
    cols = neighbours.ravel()
    keep = cols >= 0
    links = sparse.csr_matrix((affinities.ravel()[keep], (rows[keep], cols[keep])), shape=(n, n))
    return ((links + links.T) / 2 + sparse.identity(n, format="csr")).tocsr()


def affinity_levels(affinities: np.ndarray) -> np.ndarray:
    """Affinities in [0, 1] as uint8 255ths, as the service's index holds them (`app.store.index`: 5 bytes a shape);
    ``levels / 255`` is what a graph is built from."""
    return np.round(np.clip(np.asarray(affinities, dtype=np.float64), 0.0, 1.0) * 255).astype(np.uint8)


def library_graph(library: np.ndarray, k: int) -> sparse.csr_matrix:
    """`links_graph` of the library's own `neighbour_links`, the affinities rounded as the service holds them
    (`affinity_levels`)."""
    neighbours, affinities = neighbour_links(library, k)
    return links_graph(neighbours, affinity_levels(affinities) / 255)


def diffused(
    distances: np.ndarray,
    graph: np.ndarray | sparse.spmatrix,
    k: int,
    alpha: float = 0.5,
    blend: float = 0.5,
    exclude: int | None = None,
    steps: int = 30,
    unlinked: np.ndarray | None = None,
    normalisation: str = "walk",
) -> np.ndarray:
    """A query's ranking re-ranked by diffusion over the library's neighbour graph (`library_graph`, dense or
    sparse; ``exclude`` and the candidates without a finite distance are taken out of it): the
    query's mass starts on its ``k`` nearest candidates (`neighbour_affinities`) and moves along the graph's
    edges, a share ``1 - alpha`` sent back to the start at every step (a personalised PageRank, as the
    diffusion processes of the retrieval literature: Zhou et al. 2004, Donoser & Bischof 2013). A shape close
    to the query's neighbours gathers mass though the query itself ranks it lower: the library's classes are
    walked as clusters. The result, lower is nearer, is ``(1 - blend)`` times the rank by mass (ties, shapes
    the walk never reached, by distance) plus ``blend`` times the rank by distance; ``exclude`` (the query's
    source) and candidates without a finite distance keep theirs (+inf ranks after every other). ``unlinked``: a
    boolean mask of candidates whose own links are not known yet (a service's shape stored since its last
    relink): the walk cannot rank them fairly, so each is ranked by its rank by distance alone. ``normalisation``:
    ``"walk"``, the graph's rows normalised (a random walk); ``"symmetric"``, ``D^-1/2 W D^-1/2`` (Zhou et al.
    2004's own form)."""
    distances = np.asarray(distances, dtype=np.float64)
    n = distances.shape[0]
    usable = np.isfinite(distances)
    if exclude is not None:
        usable[exclude] = False
    out = np.full(n, np.inf)
    candidates = np.flatnonzero(usable)
    if candidates.size == 0:
        return out
    start = neighbour_affinities(np.where(usable, distances, np.inf), k)
    if not start.any():
        return distances
    start /= start.sum()
    keep = sparse.diags(usable.astype(np.float64))
    walk = keep @ sparse.csr_matrix(graph) @ keep  # the source and unscored candidates are not in the walk
    degree = np.asarray(walk.sum(axis=1)).ravel()
    if normalisation == "symmetric":  # Zhou et al.'s D^-1/2 W D^-1/2: a hub's many links weigh less
        root = np.divide(1.0, np.sqrt(degree), out=np.zeros_like(degree), where=degree > 0)
        walk_t = (sparse.diags(root) @ walk @ sparse.diags(root)).tocsr()
    else:
        inverse = np.divide(1.0, degree, out=np.zeros_like(degree), where=degree > 0)
        walk_t = (sparse.diags(inverse) @ walk).T.tocsr()  # row-stochastic, transposed: mass moves along rows
    mass = start.copy()
    for _ in range(steps):
        mass = alpha * (walk_t @ mass) + (1 - alpha) * start
    by_distance = np.argsort(distances[candidates], kind="stable")
    distance_rank = np.empty(candidates.size)
    distance_rank[by_distance] = np.arange(candidates.size)
    mass_rank = np.empty(candidates.size)
    mass_rank[np.lexsort((distance_rank, -mass[candidates]))] = np.arange(candidates.size)
    out[candidates] = (1 - blend) * mass_rank + blend * distance_rank
    if unlinked is not None:
        alone = unlinked[candidates]
        out[candidates[alone]] = distance_rank[alone]
    if exclude is not None:
        out[exclude] = distances[exclude]
    return out


def smoothed(
    scores: np.ndarray, graph: np.ndarray | sparse.spmatrix, weight: float, exclude: int | None = None
) -> np.ndarray:
    """``(1 - weight) * s + weight * (W s)``: each candidate's score blended with the affinity-weighted mean of its
    own and its graph neighbours' scores (``W``: ``graph`` over the candidates with a finite score, ``exclude``
    left out, rows normalised). A candidate whose classmates are near the query too moves up, a look-alike whose
    neighbours are far moves down; one without neighbours keeps its score. ``exclude`` and non-finite scores are
    returned as they were. The scores should share a scale across candidates (fused ones do)."""
    scores = np.asarray(scores, dtype=np.float64)
    usable = np.isfinite(scores)
    if exclude is not None:
        usable[exclude] = False
    out = scores.copy()
    if weight == 0 or not usable.any():
        return out
    keep = sparse.diags(usable.astype(np.float64))
    walk = keep @ sparse.csr_matrix(graph) @ keep
    degree = np.asarray(walk.sum(axis=1)).ravel()
    values = np.where(usable, scores, 0.0)
    mean = np.divide(walk @ values, degree, out=values.copy(), where=degree > 0)
    out[usable] = (1 - weight) * scores[usable] + weight * mean[usable]
    return out


# The ranking of each preset of `sparseshape.pipeline.PRESETS` (keyed by `Params.preset`). "robust" fuses complete
# queries with the HKS bag-of-features, Shape-DNA (`sparseshape.bof`) and the covariance of the shape's own
# descriptors (`sparseshape.covariance`), a quarter each: issue 13 item 7, docs/method.md "Complete queries: fused
# with global descriptors" (the covariance since stop 32: pooled complete FT +0.017 [+0.011, +0.024]); partial
# queries with the covariance alone, a quarter, to the nearer of a candidate's own and its partial version's
# (stop 32: pooled partial Top-3 +0.8 [+0.1, +1.6], Top-1 +1.9, on seed 0; see docs/evaluation.md). Complete
# queries are then walked over the library's neighbour links (diffusion=5, stop 37: pooled complete FT +0.035
# [+0.026, +0.043] and +0.037 on a second draw of the versions; docs/method.md §8).
# robust's rows are put on a common scale by median and MAD (docs/method.md §7, docs/evaluation.md "How the fused
# rows are scaled"): complete FT +0.004 to +0.005 pooled on three draws of the library's versions
PRESET_RANKINGS: dict[str, Ranking] = {
    "paper": Ranking(),
    "robust": Ranking(fusion=1 / 5, dna_fusion=1 / 5, covariance_fusion=1 / 5, distribution_fusion=1 / 5,
                      partial_covariance_fusion=1 / 4, partial_distribution_fusion=1 / 4, partial_bof_fusion=1 / 8,
                      fusion_scale="robust", diffusion=5),
}


def without(ranking: Ranking, shape_dna: bool = False, covariance: bool = False, distribution: bool = False) -> Ranking:
    """``ranking`` for candidates stored before Shape-DNA, the covariance or the shape distribution was (``True``: leave
    it out): what is left keeps its proportions (from a fifth each, without the shape distribution a quarter each, which
    is the fusion the `robust` preset ranked by before it; without the covariance too a third each, as before that)."""
    dropped = ((ranking.dna_fusion if shape_dna else 0.0) + (ranking.covariance_fusion if covariance else 0.0)
               + (ranking.distribution_fusion if distribution else 0.0))
    if dropped == 0:
        return ranking
    rest = 1 - dropped
    return replace(
        ranking,
        fusion=ranking.fusion / rest,
        dna_fusion=0.0 if shape_dna else ranking.dna_fusion / rest,
        covariance_fusion=0.0 if covariance else ranking.covariance_fusion / rest,
        distribution_fusion=0.0 if distribution else ranking.distribution_fusion / rest,
    )
