"""The compiled atom-replacement filter of K-SVD picks exactly what the straightforward sorted scan picks."""

import numpy as np
import pytest

from sparseshape import sparse
from sparseshape.sparse import DUPLICATE_COHERENCE


def reference_replace(D, replace, X, norms2, support, coef, R, rng):
    """The plain version: sort by residual, rescan the candidates against every placed atom for each atom."""
    residual2 = np.einsum("ij,ij->i", R, R)
    order = np.argsort(-residual2, kind="stable")
    order = order[residual2[order] > 1e-10 * norms2[order]]
    candidates = X[order] / np.sqrt(norms2[order])[:, None]
    available = np.ones(len(order), dtype=bool)
    placed = ~replace
    n_changed = 0
    for k in np.flatnonzero(replace):
        users = (support == k) & (coef != 0.0)
        ok = available.copy()
        if placed.any() and ok.any():
            ok &= np.abs(candidates @ D[:, placed]).max(axis=1) <= DUPLICATE_COHERENCE
        if ok.any():
            pick = int(np.argmax(ok))
            available[pick] = False
            new_atom = candidates[pick]
        elif users.any():
            new_atom = sparse._random_unit_vectors(rng, 1, D.shape[0])[0]
        else:
            placed[k] = True
            continue
        rows, slots = np.nonzero(users)
        R[rows] += coef[rows, slots][:, None] * D[:, k][None, :]
        coef[rows, slots] = 0.0
        support[rows, slots] = -1
        D[:, k] = new_atom
        placed[k] = True
        n_changed += 1
    return n_changed


def case(seed, n=400, d=10, K=12, T=2, spread=1.0):
    rng = np.random.default_rng(seed)
    base = np.abs(rng.standard_normal(d))
    X = base + spread * np.abs(rng.standard_normal((n, d)))  # a narrow cone when spread is small
    zero = rng.integers(n, size=5)
    X[zero] = 0.0  # zero signals keep the zero code and residual: never candidates
    norms2 = np.einsum("ij,ij->i", X, X)
    D = rng.standard_normal((d, K))
    D[:, 3] = D[:, 1] + 1e-3 * rng.standard_normal(d)  # a near-duplicate pair
    D /= np.linalg.norm(D, axis=0)
    support = rng.integers(-1, K, size=(n, T))
    coef = rng.standard_normal((n, T)) * (support >= 0)
    R = 0.1 * rng.standard_normal((n, d))
    R[rng.random(n) < 0.2] = 0.0  # well-represented signals
    R[zero] = 0.0
    replace = rng.random(K) < 0.4
    replace[3] = True
    return D, replace, X, norms2, support, coef, R


@pytest.mark.parametrize("seed", range(12))
@pytest.mark.parametrize("spread", [1.0, 0.02, 0.0])
def test_replacement_matches_the_reference_scan(seed, spread):
    fast = case(seed, spread=spread)
    slow = tuple(a.copy() for a in fast)
    n_fast = sparse._replace_atoms(*fast, np.random.default_rng(seed))
    n_slow = reference_replace(*slow, np.random.default_rng(seed))
    assert n_fast == n_slow
    for a, b in zip(fast, slow, strict=True):
        np.testing.assert_allclose(a, b, rtol=0, atol=1e-12)
