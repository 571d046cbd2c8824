"""`python -m bench.core_sparse`: sparse-coding timings (K-SVD, distance, score_many) and scikit-learn's
`orthogonal_mp_gram` on the same signals.

`run_sparse_bench(descriptors)` is what `bench.core` calls; run as a module it uses synthetic unit-norm
positive 10-d signals of 10k and 15k rows. Timings are the best of a few runs after a compile-warming call.
"""

from __future__ import annotations

import argparse
import time

import numpy as np

from sparseshape.similarity import distance, score_many
from sparseshape.sparse import ksvd, omp

N_ATOMS = 12  # the paper's settings (section 5.1)
SPARSITY = 2
MAX_ITER = 1000
N_DICTIONARIES = 1200  # the SHREC 2015 database size


def synthetic_descriptors(n: int, d: int = 10, seed: int = 0) -> np.ndarray:
    """Unit-norm positive signals, shaped like I-HKS descriptors."""
    X = np.abs(np.random.default_rng(seed).standard_normal((n, d))) + 0.05
    return X / np.linalg.norm(X, axis=1, keepdims=True)


def best_of(repeats: int, function, *args, **kwargs):
    """(minimum seconds over `repeats` runs, last result)."""
    best, result = float("inf"), None
    for _ in range(repeats):
        started = time.perf_counter()
        result = function(*args, **kwargs)
        best = min(best, time.perf_counter() - started)
    return best, result


def _sklearn_distance(dictionary: np.ndarray, descriptors: np.ndarray, sparsity: int) -> float:
    """The same eq. (9) distance through scikit-learn: Gram, correlations, orthogonal_mp_gram, residuals."""
    from sklearn.linear_model import orthogonal_mp_gram

    gram = dictionary.T @ dictionary
    codes = orthogonal_mp_gram(gram, dictionary.T @ descriptors.T, n_nonzero_coefs=sparsity)
    residual = descriptors - (dictionary @ codes).T
    return float(np.einsum("ij,ij->", residual, residual) / len(descriptors))


def _sklearn_codes(dictionary: np.ndarray, descriptors: np.ndarray, sparsity: int) -> np.ndarray:
    from sklearn.linear_model import orthogonal_mp_gram

    gram = dictionary.T @ dictionary
    return orthogonal_mp_gram(gram, dictionary.T @ descriptors.T, n_nonzero_coefs=sparsity)


def run_sparse_bench(descriptors: np.ndarray, repeats: int = 3) -> list[dict]:
    """Timing rows ``{"stage", "seconds", "note"}`` for the sparse-coding stages on ``descriptors (n, d)``."""
    X = np.ascontiguousarray(descriptors, dtype=np.float64)
    n = len(X)
    rows: list[dict] = []

    ksvd(X[:200], N_ATOMS, SPARSITY, max_iter=3, seed=0)  # compile first
    seconds, learned = best_of(1, ksvd, X, N_ATOMS, SPARSITY, max_iter=MAX_ITER, tol=0.0, seed=0)
    rows.append({"stage": "k-svd 1000 iterations", "seconds": seconds,
                 "note": f"{n} signals, K={N_ATOMS}, T={SPARSITY}, tol=0, error {learned.errors[-1]:.3e}"})
    seconds, stopped = best_of(1, ksvd, X, N_ATOMS, SPARSITY, max_iter=MAX_ITER, tol=1e-6, seed=0)
    rows.append({"stage": "k-svd tol=1e-6", "seconds": seconds,
                 "note": f"stopped after {stopped.n_iter} iterations, error {stopped.errors[-1]:.3e}"})

    D = learned.dictionary
    distance(D, X[:10])
    ours, value = best_of(max(repeats, 20), distance, D, X)
    rows.append({"stage": "distance", "seconds": ours, "note": f"{n} descriptors, value {value:.6e}"})
    omp(D, X[:10], SPARSITY)
    ours_codes, _ = best_of(max(repeats, 10), omp, D, X, SPARSITY)
    rows.append({"stage": "omp codes", "seconds": ours_codes, "note": f"{n} signals"})

    rng = np.random.default_rng(1)
    dictionaries = rng.standard_normal((N_DICTIONARIES, X.shape[1], N_ATOMS))
    dictionaries /= np.linalg.norm(dictionaries, axis=1, keepdims=True)
    dictionaries = dictionaries.astype(np.float32)
    score_many(dictionaries[:2], X[:10], SPARSITY)
    seconds, _ = best_of(repeats, score_many, dictionaries, X, SPARSITY)
    rows.append({"stage": f"score_many {N_DICTIONARIES} dictionaries", "seconds": seconds,
                 "note": f"{n} descriptors, float32 storage"})

    try:
        import sklearn
    except ImportError as exc:
        rows.append({"stage": "sklearn orthogonal_mp_gram", "seconds": float("nan"), "note": str(exc)})
        return rows
    theirs, their_value = best_of(repeats, _sklearn_distance, D, X, SPARSITY)
    rows.append({"stage": "sklearn distance", "seconds": theirs,
                 "note": f"orthogonal_mp_gram {sklearn.__version__}: {theirs / ours:.0f}x ours, "
                         f"relative difference {abs(their_value - value) / value:.1e}"})
    theirs_codes, _ = best_of(repeats, _sklearn_codes, D, X, SPARSITY)
    rows.append({"stage": "sklearn omp codes", "seconds": theirs_codes,
                 "note": f"orthogonal_mp_gram: {theirs_codes / ours_codes:.0f}x ours"})
    return rows


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--repeats", type=int, default=3)
    args = parser.parse_args()
    print(f"{'signals':>8} {'stage':<32} {'seconds':>10}  note")
    for n in (10_000, 15_000):
        for row in run_sparse_bench(synthetic_descriptors(n), args.repeats):
            print(f"{n:>8} {row['stage']:<32} {row['seconds']:>10.4f}  {row['note']}")


if __name__ == "__main__":
    main()
