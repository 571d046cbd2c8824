"""Test helpers shared by the sparse-coding tests: I-HKS-like signals and a textbook OMP to compare against."""

import numpy as np


def positive_unit_rows(rng, n, d=10):
    """Signals shaped like I-HKS descriptors: positive entries, unit L2 norm."""
    X = np.abs(rng.standard_normal((n, d))) + 0.1
    return X / np.linalg.norm(X, axis=1, keepdims=True)


def reference_omp(D, X, T):
    """Textbook OMP, one signal at a time: argmax |D^T r| over unselected atoms, then least squares."""
    codes = np.zeros((X.shape[0], D.shape[1]))
    errors = np.zeros(X.shape[0])
    for i, f in enumerate(X):
        support: list[int] = []
        r = f.copy()
        for _ in range(T):
            c = np.abs(D.T @ r)
            c[support] = -np.inf
            support.append(int(np.argmax(c)))
            g, *_ = np.linalg.lstsq(D[:, support], f, rcond=None)
            r = f - D[:, support] @ g
        codes[i, support] = g
        errors[i] = r @ r
    return codes, errors
