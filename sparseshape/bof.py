"""Global shape descriptors for complete queries: the HKS bag-of-features of the paper's §5.2 baseline, and
Shape-DNA (Reuter et al. 2006), both from one eigen solve.

A complete query (no boundary) is ranked by a late fusion of eq. 9 with these descriptors' distances
(`sparseshape.ranking.fuse`, docs/method.md "Complete queries: fused with global descriptors"). The definitions
are the evaluation's baselines' (`sparseshape.evaluation.baselines` imports them from here): HKS at `HKS_TIMES`
on the unit-area spectrum without the constant eigenpair, rows unit-normalised, the soft-assignment histogram of
Ovsjanikov et al. 2011, and the first `N_SHAPE_DNA` non-zero unit-area eigenvalues compared after Weyl
normalisation. The vocabulary is fixed, learned from procedural shapes generated here (`write_vocabulary`,
``python -m sparseshape.bof --write``), never from a library: a histogram means the same whatever was uploaded
before it, in any order.
"""

from __future__ import annotations

import argparse
from dataclasses import dataclass
from importlib import resources
from pathlib import Path
from typing import IO

import numpy as np
import trimesh
from scipy.cluster.vq import kmeans2

from sparseshape.descriptors import hks, unit_rows
from sparseshape.mesh import Mesh, clean_mesh
from sparseshape.pieces import split_pieces
from sparseshape.spectrum import eigenpairs, laplacian

# §5.2: "t = alpha^(i-1) t0 with t0 = 0.006, alpha = 2 and i = 1, ..., 6", 100 eigenpairs without lambda_0.
HKS_TIMES = 0.006 * 2.0 ** np.arange(6)
N_EIGENPAIRS = 100
N_WORDS = 64
N_SHAPE_DNA = 30
# the fewest vertices with a Shape-DNA: a mesh of n vertices has n - 1 non-zero eigenvalues, and the solver takes
# fewer eigenpairs than vertices
MIN_SHAPE_DNA_VERTICES = N_SHAPE_DNA + 2
VOCABULARY_FILE = "hks_vocabulary.npz"
VOCABULARY_SEED = 0


@dataclass(frozen=True, eq=False)
class Vocabulary:
    """k-means centres of HKS descriptors and the soft-assignment width.

    Attributes
    ----------
    words : ndarray of shape (n_words, len(HKS_TIMES)), float64
    sigma : float
        Width of the Gaussian soft assignment: the median distance from a word to its nearest other word.
    """

    words: np.ndarray
    sigma: float

    def __post_init__(self) -> None:
        if self.words.ndim != 2 or self.words.shape[1] != HKS_TIMES.size:
            raise ValueError(f"words must have shape (n_words, {HKS_TIMES.size}); got {self.words.shape}")
        if not (np.isfinite(self.sigma) and self.sigma > 0):
            raise ValueError(f"sigma must be positive and finite; got {self.sigma}")


def hks_signature(eigenvalues: np.ndarray, eigenvectors: np.ndarray, area: float) -> np.ndarray:
    """Unit-norm HKS rows at `HKS_TIMES` on the unit-area spectrum, the constant eigenpair dropped.

    Parameters
    ----------
    eigenvalues : ndarray of shape (k,)
        Ascending, the first the constant eigenpair's (lambda_0 = 0), of the mesh as it is (not unit area).
    eigenvectors : ndarray of shape (n_vertices, k)
        M-orthonormal, matched to `eigenvalues`.
    area : float
        The mesh's surface area (the mass matrix's trace): eigenvalues scale as 1/area, eigenvectors as
        1/sqrt(area), so the fixed times mean the same at any scale.

    Returns
    -------
    ndarray of shape (n_vertices, len(HKS_TIMES)), float64
    """
    values = np.asarray(eigenvalues, dtype=np.float64)
    vectors = np.asarray(eigenvectors, dtype=np.float64)
    if values.ndim != 1 or vectors.ndim != 2 or vectors.shape[1] != values.size or values.size < 2:
        raise ValueError(f"need k >= 2 eigenvalues (k,) and eigenvectors (n, k); got {values.shape}, {vectors.shape}")
    if not (np.isfinite(area) and area > 0):
        raise ValueError(f"area must be positive and finite; got {area}")
    return unit_rows(hks(values[1:] * area, vectors[:, 1:] * np.sqrt(area), HKS_TIMES))


@dataclass(frozen=True, eq=False)
class GlobalFeatures:
    """What a complete shape is fused with, from one eigen solve of its largest connected piece.

    Attributes
    ----------
    histogram : ndarray of shape (N_WORDS,), float32
        The HKS bag-of-features under the shipped vocabulary.
    shape_dna : ndarray of shape (N_SHAPE_DNA,), float32
        The first non-zero eigenvalues of the unit-area piece (`shape_dna`).
    """

    histogram: np.ndarray
    shape_dna: np.ndarray


def shape_dna(eigenvalues: np.ndarray, area: float) -> np.ndarray:
    """The first `N_SHAPE_DNA` non-zero eigenvalues on the unit-area mesh, float64: ``eigenvalues`` ascending, the
    constant eigenpair's first, of the mesh as it is (they scale as 1/area)."""
    values = np.asarray(eigenvalues, dtype=np.float64)
    if values.ndim != 1 or values.size < N_SHAPE_DNA + 1:
        raise ValueError(f"need at least {N_SHAPE_DNA + 1} eigenvalues; got shape {values.shape}")
    return values[1 : N_SHAPE_DNA + 1] * area


def shape_dna_distances(queries: np.ndarray, database: np.ndarray) -> np.ndarray:
    """Distances between Shape-DNA vectors, (n_queries, n_database): Euclidean after Weyl normalisation.

    Each unit-area eigenvalue ``lambda_i`` is divided by its Weyl-law asymptote ``4 pi i`` (on a unit-area
    surface ``lambda_i ~ 4 pi i``; Reuter et al. 2006), so every eigenvalue weighs about equally instead of
    the largest ones dominating the Euclidean distance.
    """
    queries = np.atleast_2d(np.asarray(queries, dtype=np.float64))
    database = np.atleast_2d(np.asarray(database, dtype=np.float64))
    if queries.shape[1] != database.shape[1]:
        raise ValueError(f"Shape-DNA lengths differ: {queries.shape[1]} and {database.shape[1]}")
    weyl = 4.0 * np.pi * np.arange(1, queries.shape[1] + 1)
    a, b = queries / weyl, database / weyl
    return np.linalg.norm(a[:, None, :] - b[None, :, :], axis=2)


def _largest_spectrum(mesh: Mesh, laplacian_kind: str) -> tuple[np.ndarray, np.ndarray, float]:
    largest = split_pieces(mesh)[0].mesh  # stored shapes keep the largest component; a query does the same here
    L, M = laplacian(largest.vertices, largest.faces, laplacian_kind)
    values, vectors = eigenpairs(L, M, k=N_EIGENPAIRS + 1)
    return values, vectors, float(M.diagonal().sum())


def global_hks(mesh: Mesh, laplacian_kind: str = "robust") -> np.ndarray:
    """`hks_signature` of every vertex of ``mesh``'s largest connected piece, from its own eigen solve of
    ``N_EIGENPAIRS + 1`` eigenpairs (as `sparseshape.evaluation.baselines.spectral_features`).

    This is a second solve next to `sparseshape.pipeline.describe`'s, which does not return its eigenpairs.
    """
    return hks_signature(*_largest_spectrum(mesh, laplacian_kind))


def global_descriptors(
    mesh: Mesh, laplacian_kind: str = "robust", vocabulary: Vocabulary | None = None
) -> GlobalFeatures:
    """The mesh's bag-of-features histogram and Shape-DNA, from one eigen solve of its largest piece (a second
    solve next to `sparseshape.pipeline.describe`'s, which gives them itself where it solved the same problem:
    `ShapeDescription.global_features`)."""
    return global_descriptors_of(*_largest_spectrum(mesh, laplacian_kind), vocabulary)


def global_descriptors_of(
    eigenvalues: np.ndarray, eigenvectors: np.ndarray, area: float, vocabulary: Vocabulary | None = None
) -> GlobalFeatures:
    """`global_descriptors` from a spectrum already solved: the first ``N_EIGENPAIRS + 1`` eigenpairs of the
    largest piece (the constant one first; fewer only for a piece of as few vertices) and its area."""
    histogram = bag_of_features(hks_signature(eigenvalues, eigenvectors, area), vocabulary or load_vocabulary())
    return GlobalFeatures(histogram.astype(np.float32), shape_dna(eigenvalues, area).astype(np.float32))


def global_features(mesh: Mesh, laplacian_kind: str = "robust", vocabulary: Vocabulary | None = None) -> np.ndarray:
    """The mesh's bag-of-features histogram under the shipped vocabulary, float32 of shape (n_words,)."""
    return global_descriptors(mesh, laplacian_kind, vocabulary).histogram


def bag_of_features(descriptors: np.ndarray, vocabulary: Vocabulary) -> np.ndarray:
    """L1-normalised soft-assignment histogram of a shape's descriptors (Ovsjanikov et al. 2011).

    Each descriptor votes for every word with weight ``exp(-|p - w|^2 / (2 sigma^2))``, its votes scaled to sum
    to 1; the histogram is the sum of votes over the number of descriptors.

    Parameters
    ----------
    descriptors : ndarray of shape (n, len(HKS_TIMES))

    Returns
    -------
    ndarray of shape (n_words,), float64
    """
    d = np.asarray(descriptors, dtype=np.float64)
    if d.ndim != 2 or d.shape[1] != vocabulary.words.shape[1] or d.shape[0] == 0:
        raise ValueError(f"descriptors must have shape (n > 0, {vocabulary.words.shape[1]}); got {d.shape}")
    squared = ((d[:, None, :] - vocabulary.words[None, :, :]) ** 2).sum(axis=2)
    logits = -squared / (2.0 * vocabulary.sigma**2)
    logits -= logits.max(axis=1, keepdims=True)
    votes = np.exp(logits)
    votes /= votes.sum(axis=1, keepdims=True)
    histogram = votes.sum(axis=0)
    return histogram / histogram.sum()


def l1_distances(query: np.ndarray, database: np.ndarray) -> np.ndarray:
    """L1 distance of one histogram (n_words,) to each row of ``database`` (n, n_words): shape (n,); NaN rows
    (shapes without a histogram) give NaN."""
    q = np.asarray(query, dtype=np.float64)
    db = np.atleast_2d(np.asarray(database, dtype=np.float64))
    if q.ndim != 1 or db.shape[1] != q.size:
        raise ValueError(f"query (n_words,) and database (n, n_words) differ: {q.shape} and {db.shape}")
    return np.abs(db - q[None, :]).sum(axis=1)


def partial_l1_distances(query: np.ndarray, own: np.ndarray, versions: np.ndarray) -> np.ndarray:
    """`l1_distances` of a *partial* query's histogram (of its capped surface, `ShapeDescription.capped_features`)
    to the nearer of each candidate's own histogram and its partial version's (``versions``: of the version its
    dictionary also learned from, `Params.augment`; a NaN row where it has none, which leaves its own)."""
    return _nearer(l1_distances(query, own), l1_distances(query, versions))


def partial_shape_dna_distances(query: np.ndarray, own: np.ndarray, versions: np.ndarray) -> np.ndarray:
    """`shape_dna_distances` of a partial query's Shape-DNA to the nearer of each candidate's own and its partial
    version's, as `partial_l1_distances`: shape (n,)."""
    return _nearer(shape_dna_distances(query, own)[0], shape_dna_distances(query, versions)[0])


def _nearer(own: np.ndarray, versions: np.ndarray) -> np.ndarray:
    return np.where(np.isnan(versions), own, np.fmin(own, versions))


def load_vocabulary(path: str | Path | None = None) -> Vocabulary:
    """The shipped vocabulary (package data ``sparseshape/data/hks_vocabulary.npz``), or the one at ``path``."""
    if path is None:
        with resources.files("sparseshape").joinpath("data", VOCABULARY_FILE).open("rb") as handle:
            return _vocabulary_from(handle)
    with open(path, "rb") as handle:
        return _vocabulary_from(handle)


def _vocabulary_from(handle: IO[bytes]) -> Vocabulary:
    with np.load(handle) as data:
        return Vocabulary(words=np.asarray(data["words"], dtype=np.float64), sigma=float(data["sigma"]))


# ---- the shipped vocabulary: k-means on HKS of procedural shapes ------------------------------------------------


def procedural_shapes(seed: int = VOCABULARY_SEED, subdivisions: int = 4) -> list[Mesh]:
    """The vocabulary's training shapes: 24 creatures with random limb plans, 8 ellipsoids, 8 tori; seeded."""
    rng = np.random.default_rng(seed)
    shapes = [_creature(rng, subdivisions) for _ in range(24)]
    for _ in range(8):
        sphere = trimesh.creation.icosphere(subdivisions=subdivisions)
        shapes.append(clean_mesh(np.asarray(sphere.vertices) * rng.uniform(0.4, 1.6, 3), np.asarray(sphere.faces)))
    for _ in range(8):
        torus = trimesh.creation.torus(1.0, rng.uniform(0.15, 0.6), major_sections=64, minor_sections=32)
        shapes.append(clean_mesh(np.asarray(torus.vertices), np.asarray(torus.faces)))
    return shapes


def _creature(rng: np.random.Generator, subdivisions: int) -> Mesh:
    """An icosphere pushed out into 2-6 limbs (smooth radial bumps), each bent at mid-length (as the test shapes
    of tests/core/shapes.py, with a random body plan)."""
    sphere = trimesh.creation.icosphere(subdivisions=subdivisions)
    unit = np.asarray(sphere.vertices, dtype=np.float64)
    points = unit.copy()
    for _ in range(int(rng.integers(2, 7))):
        direction = rng.normal(size=3)
        direction /= np.linalg.norm(direction)
        length, width = rng.uniform(0.5, 1.8), rng.uniform(0.15, 0.5)
        angle = np.arccos(np.clip(unit @ direction, -1.0, 1.0))
        inside = angle < width
        profile = np.sqrt(np.clip(np.cos(0.5 * np.pi * np.minimum(angle / width, 1.0)), 0.0, None)) * inside
        points = points + (length * profile)[:, None] * unit
        points = _bend(points, inside, direction, length, 0.6 * rng.uniform(-1, 1), rng)
    return clean_mesh(points, np.asarray(sphere.faces))


def _bend(
    points: np.ndarray, inside: np.ndarray, direction: np.ndarray, length: float, angle: float,
    rng: np.random.Generator,
) -> np.ndarray:
    """Rotate a limb's outer half about a joint axis perpendicular to it, fading in over the joint (Rodrigues)."""
    axis = np.cross(direction, rng.normal(size=3))
    axis /= np.linalg.norm(axis)
    joint = (1.0 + 0.45 * length) * direction
    weight = np.clip((points @ direction - 1.0 - 0.45 * length) / (0.25 * length) + 0.5, 0.0, 1.0) * inside
    v = points - joint
    cos, sin = np.cos(angle * weight)[:, None], np.sin(angle * weight)[:, None]
    rotated = v * cos + np.cross(axis, v) * sin + np.outer(v @ axis, axis) * (1 - cos)
    return joint + rotated


def learn_vocabulary(
    descriptors: list[np.ndarray], n_words: int = N_WORDS, per_shape: int = 1000, seed: int = VOCABULARY_SEED
) -> Vocabulary:
    """k-means vocabulary (``scipy.cluster.vq.kmeans2``, k-means++, seeded) on up to ``per_shape`` descriptors
    drawn from each shape, as `sparseshape.evaluation.baselines.learn_vocabulary`."""
    if not descriptors:
        raise ValueError("need at least one shape to learn a vocabulary")
    rng = np.random.default_rng(seed)
    sample = []
    for d in descriptors:
        d = np.asarray(d, dtype=np.float64)
        pick = rng.choice(len(d), size=min(per_shape, len(d)), replace=False)
        sample.append(d[np.sort(pick)])
    data = np.vstack(sample)
    if len(data) < n_words:
        raise ValueError(f"{len(data)} descriptors cannot make {n_words} words")
    words, _ = kmeans2(data, n_words, iter=50, minit="++", seed=rng)
    gaps = np.linalg.norm(words[:, None, :] - words[None, :, :], axis=2)
    np.fill_diagonal(gaps, np.inf)
    return Vocabulary(words=words, sigma=max(float(np.median(gaps.min(axis=1))), 1e-12))


def procedural_vocabulary(seed: int = VOCABULARY_SEED) -> Vocabulary:
    """The shipped vocabulary, computed: `learn_vocabulary` on `global_hks` of `procedural_shapes`."""
    return learn_vocabulary([global_hks(mesh) for mesh in procedural_shapes(seed)], seed=seed)


def write_vocabulary(path: str | Path) -> Vocabulary:
    vocabulary = procedural_vocabulary()
    np.savez(path, words=vocabulary.words, sigma=np.float64(vocabulary.sigma), times=HKS_TIMES)
    return vocabulary


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description="Regenerate the shipped HKS bag-of-features vocabulary.")
    parser.add_argument("--write", action="store_true", help=f"write sparseshape/data/{VOCABULARY_FILE}")
    args = parser.parse_args(argv)
    if not args.write:
        parser.error("nothing to do without --write")
    write_vocabulary(Path(__file__).resolve().parent / "data" / VOCABULARY_FILE)


if __name__ == "__main__":
    main()
