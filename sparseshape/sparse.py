"""Sparse coding (batched greedy OMP on the Gram matrix) and K-SVD dictionary learning."""

from __future__ import annotations

from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass, field

import numba
import numpy as np
from numba import njit, prange

__all__ = ["KSVDResult", "omp", "omp_errors", "ksvd"]

# An atom whose component orthogonal to the span of the atoms already selected has squared norm
# <= DEPENDENCE_TOL * ||d_k||^2 is not selectable: adding it would make the least-squares system singular
# (two nearly identical atoms: det -> 0 -> NaN). Exact-arithmetic OMP never selects such an atom while the
# residual is non-zero (its correlation with the residual is zero), so the rule only acts on rounding noise.
DEPENDENCE_TOL = 1e-10

# K-SVD treats two atoms with |<a_i, a_j>| > DUPLICATE_COHERENCE as near-duplicates and replaces the later one
# (the "clear dictionary" step of Rubinstein's KSVD-Box; 0.99 is its default mu_thresh).
DUPLICATE_COHERENCE = 0.99

# K-SVD stops when the relative improvement of the mean training error is below ``tol`` for this many
# consecutive iterations (iterations that replaced an atom reset the count).
PATIENCE = 3

# Kernel calls coding fewer signals (or signal-dictionary pairs) than this run on the calling thread alone:
# waking the other threads costs ~0.1 ms on an idle machine, but a whole scheduler slice (5-20 ms measured)
# when another process holds a core, the normal case on a small machine shared by the service's processes.
# Above it (about 50 ms of work) the threads pay off either way.
SERIAL_BELOW = 2_000_000

# Signals coded per block: the kernels work on (K, BLOCK) panels so that the loops over signals vectorise.
BLOCK = 128


@dataclass(frozen=True)
class KSVDResult:
    """Result of :func:`ksvd`.

    Attributes
    ----------
    dictionary : ndarray of shape (d, K), float64
        Learned dictionary with unit-norm columns (atoms).
    errors : ndarray of shape (n_iter,), float64
        Mean squared training error ``mean_j ||f_j - D g_j||^2`` after each iteration.
    n_iter : int
        Number of iterations run.
    converged : bool
        True when the stopping rule on the relative improvement fired before ``max_iter``.
    replaced : ndarray of shape (n_iter,), int64
        Number of atoms replaced (unused or near-duplicate) in each iteration; the error can rise only in
        iterations where this is non-zero.
    """

    dictionary: np.ndarray
    errors: np.ndarray
    n_iter: int
    converged: bool
    replaced: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype=np.int64))


# ----------------------------------------------------------------------------------------------------------
# validation


def _as_real_2d(name: str, array: object) -> np.ndarray:
    arr = np.asarray(array)
    if arr.ndim != 2:
        raise ValueError(f"`{name}` should be a 2-d array, shape is {arr.shape}")
    if not (np.issubdtype(arr.dtype, np.floating) or np.issubdtype(arr.dtype, np.integer)):
        raise ValueError(f"`{name}` should be a real numeric array, dtype is {arr.dtype}")
    if arr.size and not np.isfinite(arr).all():
        raise ValueError(f"`{name}` contains NaN or infinite values")
    return arr


def _validate_dictionary(dictionary: object) -> np.ndarray:
    D = _as_real_2d("dictionary", dictionary)
    if D.shape[0] < 1 or D.shape[1] < 1:
        raise ValueError(f"`dictionary` should have shape (d, K) with d, K >= 1, shape is {D.shape}")
    return np.ascontiguousarray(D, dtype=np.float64)


def _validate_signals(signals: object, d: int, name: str = "signals") -> np.ndarray:
    X = _as_real_2d(name, signals)
    if X.shape[1] != d:
        raise ValueError(f"`{name}` should have shape (n, {d}) to match the dictionary, shape is {X.shape}")
    return X


def _validate_sparsity(sparsity: object, n_atoms: int) -> int:
    if isinstance(sparsity, bool) or not isinstance(sparsity, int | np.integer):
        raise ValueError(f"`sparsity` should be an int, got {sparsity!r}")
    if not 1 <= int(sparsity) <= n_atoms:
        raise ValueError(f"`sparsity` should be in [1, {n_atoms}] (the number of atoms), got {sparsity}")
    return int(sparsity)


@contextmanager
def _parallelism(codings: int) -> Iterator[int]:
    """Threads for one kernel call (numba's thread-local setting, restored after); yields the task count.

    Results never depend on it. Calls that code fewer than ``SERIAL_BELOW`` signals (or signal-dictionary
    pairs) run on the calling thread; larger ones use the configured threads with tasks handed out one at a
    time, so that a thread delayed by another process holds back one task, not half of the work.
    """
    previous = numba.get_num_threads()
    threads = previous if codings >= SERIAL_BELOW else 1
    numba.set_num_threads(threads)
    try:
        with numba.parallel_chunksize(1):
            yield 8 * threads if threads > 1 else 1
    finally:
        numba.set_num_threads(previous)


def _prepare_signals(X: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Signals as zero-padded (n_blocks, d, BLOCK) float64 panels (the kernels' layout) and squared norms
    (n_blocks, BLOCK)."""
    n, d = X.shape
    n_blocks = -(-n // BLOCK)
    padded = np.zeros((n_blocks * BLOCK, d))
    padded[:n] = X
    panels = np.ascontiguousarray(padded.reshape(n_blocks, BLOCK, d).transpose(0, 2, 1))
    return panels, np.einsum("ptb,ptb->pb", panels, panels)


# ----------------------------------------------------------------------------------------------------------
# kernels


@njit(cache=True, error_model="numpy")
def _gram(D):  # pragma: no cover - compiled
    """Gram matrix D^T D of a (d, K) dictionary, bit-symmetric; float64 whatever D's dtype."""
    d, K = D.shape
    G = np.empty((K, K))
    for i in range(K):
        for j in range(i, K):
            s = 0.0
            for t in range(d):
                s += np.float64(D[t, i]) * np.float64(D[t, j])
            G[i, j] = s
            G[j, i] = s
    return G


@njit(cache=True, error_model="numpy")
def _workspace(K, T):  # pragma: no cover - compiled
    c = np.empty((K, BLOCK))
    delta = np.empty((K, BLOCK))
    w = np.empty((max(T - 1, 1), K, BLOCK))
    sel = np.empty((T, BLOCK), dtype=np.int64)
    z = np.empty((T, BLOCK))
    Rm = np.empty((T, T, BLOCK))
    err = np.empty(BLOCK)
    best = np.empty(BLOCK)
    bi = np.empty(BLOCK, dtype=np.int64)
    invl = np.empty(BLOCK)
    aux = np.empty(BLOCK)
    wrow = np.empty(BLOCK)
    bi2 = np.empty(BLOCK, dtype=np.int64)
    return c, delta, w, sel, z, Rm, err, best, bi, invl, aux, wrow, bi2


# The loops over the BLOCK lanes below are kept to one or two stored arrays each: with more, LLVM gives up
# proving the arrays do not overlap and does not vectorise them.


@njit(cache=True, error_model="numpy")
def _correlations(D, F, c):  # pragma: no cover - compiled
    """c[k, b] = <d_k, f_b>, summed in the order t = 0, 1, ..., d - 1.

    Two atoms and four coordinates per pass over the lanes: fewer loads and stores per multiply-add.
    """
    d, K = D.shape
    d4 = d - d % 4
    K2 = K - K % 2
    for k in range(0, K2, 2):
        c0 = c[k]
        c1 = c[k + 1]
        for b in range(BLOCK):
            c0[b] = 0.0
        for b in range(BLOCK):
            c1[b] = 0.0
        for t in range(0, d4, 4):
            a0, a1, a2, a3 = D[t, k], D[t + 1, k], D[t + 2, k], D[t + 3, k]
            e0, e1, e2, e3 = D[t, k + 1], D[t + 1, k + 1], D[t + 2, k + 1], D[t + 3, k + 1]
            f0, f1, f2, f3 = F[t], F[t + 1], F[t + 2], F[t + 3]
            for b in range(BLOCK):
                x0, x1, x2, x3 = f0[b], f1[b], f2[b], f3[b]
                c0[b] = c0[b] + a0 * x0 + a1 * x1 + a2 * x2 + a3 * x3
                c1[b] = c1[b] + e0 * x0 + e1 * x1 + e2 * x2 + e3 * x3
        for t in range(d4, d):
            a, e = D[t, k], D[t, k + 1]
            ft = F[t]
            for b in range(BLOCK):
                c0[b] += a * ft[b]
                c1[b] += e * ft[b]
    for k in range(K2, K):
        ck = c[k]
        for b in range(BLOCK):
            ck[b] = 0.0
        for t in range(d):
            a = D[t, k]
            ft = F[t]
            for b in range(BLOCK):
                ck[b] += a * ft[b]


@njit(cache=True, error_model="numpy")
def _select(G, c, delta, best, bi):  # pragma: no cover - compiled
    """bi[b] = argmax_k |c[k, b]| over selectable atoms (lowest index among exact ties), -1 if none."""
    K = c.shape[0]
    for b in range(BLOCK):
        best[b] = -1.0
        bi[b] = -1
    for k in range(K):
        tk = DEPENDENCE_TOL * G[k, k]
        ck = c[k]
        dk = delta[k]
        for b in range(BLOCK):
            v = abs(ck[b]) if dk[b] > tk else -1.0
            take = v > best[b]
            best[b] = v if take else best[b]
            bi[b] = k if take else bi[b]


@njit(cache=True, error_model="numpy")
def _subtract_gain(err, best, delta, bi):  # pragma: no cover - compiled
    """Errors-only last step: err -= c_j^2 / delta_j for the selected atom j = bi[b] (|c_j| = best[b])."""
    for b in range(BLOCK):
        j = max(bi[b], 0)
        err[b] -= best[b] * best[b] / delta[j, b] if bi[b] >= 0 else 0.0


@njit(cache=True, error_model="numpy")
def _take_step(s, c, delta, w, sel, z, Rm, err, bi, invl, aux):  # pragma: no cover - compiled
    """Add atom bi[b] to lane b's support; a lane with none selectable takes a no-op step (z=0, R_ss=1)."""
    sel[s, :] = bi
    for b in range(BLOCK):
        bi[b] = max(bi[b], 0)
    zs = z[s]
    Ls = Rm[s, s]
    for b in range(BLOCK):
        aux[b] = delta[bi[b], b]
    for b in range(BLOCK):
        Ls[b] = np.sqrt(aux[b]) if sel[s, b] >= 0 else 1.0
    for b in range(BLOCK):
        invl[b] = 1.0 / Ls[b] if sel[s, b] >= 0 else 0.0
    for b in range(BLOCK):
        zs[b] = c[bi[b], b] * invl[b]
    for b in range(BLOCK):
        err[b] -= zs[b] * zs[b]
    for r in range(s):
        Rr = Rm[r, s]
        for b in range(BLOCK):
            Rr[b] = w[r, bi[b], b] * (1.0 if sel[s, b] >= 0 else 0.0)


@njit(cache=True, error_model="numpy")
def _projections(s, G, w, bi, invl, k, out):  # pragma: no cover - compiled
    """out[b] = <d_k, q_s>: atom k on the s-th orthonormalised selected atom of lane b."""
    gk = G[k]  # G is symmetric: row k is column k, contiguous
    for b in range(BLOCK):
        out[b] = gk[bi[b]]
    for r in range(s):
        wr = w[r]
        for b in range(BLOCK):
            out[b] -= wr[bi[b], b] * wr[k, b]
    for b in range(BLOCK):
        out[b] *= invl[b]


@njit(cache=True, error_model="numpy")
def _update(s, G, c, delta, w, z, bi, invl):  # pragma: no cover - compiled
    """Correlations with the new residual and squared norms of the atoms' parts orthogonal to the support."""
    K = c.shape[0]
    zs = z[s]
    for k in range(K):
        ck = c[k]
        dk = delta[k]
        wsk = w[s, k]
        _projections(s, G, w, bi, invl, k, wsk)
        for b in range(BLOCK):
            ck[b] -= zs[b] * wsk[b]
        for b in range(BLOCK):
            # the selected atom leaves the candidates exactly (its delta would be ~0 by rounding)
            dk[b] = dk[b] - wsk[b] * wsk[b] if bi[b] != k else -1.0


@njit(cache=True, error_model="numpy")
def _update_select_gain(s, G, c, delta, w, z, bi, invl, best, bi2, wrow, err):  # pragma: no cover - compiled
    """_update fused with the errors-only last step: select on the updated values without storing them."""
    if s == 0:
        _update_select_gain_first(G, c, delta, z, bi, invl, best, bi2, wrow, err)
        return
    K = c.shape[0]
    zs = z[s]
    for b in range(BLOCK):
        best[b] = -1.0
        bi2[b] = -1
    for k in range(K):
        tk = DEPENDENCE_TOL * G[k, k]
        ck = c[k]
        dk = delta[k]
        _projections(s, G, w, bi, invl, k, wrow)
        for b in range(BLOCK):
            cv = ck[b] - zs[b] * wrow[b]
            dv = dk[b] - wrow[b] * wrow[b] if bi[b] != k else -1.0
            v = abs(cv) if dv > tk else -1.0
            take = v > best[b]
            best[b] = v if take else best[b]
            bi2[b] = k if take else bi2[b]
    # the gain of the winner, its projection recomputed exactly as in _projections
    for b in range(BLOCK):
        if bi2[b] >= 0:
            j, k = bi[b], bi2[b]
            wk = G[j, k]
            for r in range(s):
                wk -= w[r, j, b] * w[r, k, b]
            wk *= invl[b]
            err[b] -= best[b] * best[b] / (delta[k, b] - wk * wk)


@njit(cache=True, error_model="numpy")
def _update_select_gain_first(G, c, delta, z, bi, invl, best, bi2, wrow, err):  # pragma: no cover - compiled
    """_update_select_gain after the first step (T = 2, the paper's setting): the hot loop of score_many."""
    K = c.shape[0]
    zs = z[0]
    for b in range(BLOCK):
        best[b] = -1.0
        bi2[b] = -1
    for k in range(K):
        tk = DEPENDENCE_TOL * G[k, k]
        ck = c[k]
        dk = delta[k]
        gk = G[k]  # G is symmetric: row k is column k, contiguous
        for b in range(BLOCK):
            wrow[b] = gk[bi[b]] * invl[b]
        for b in range(BLOCK):
            wk = wrow[b]
            cv = ck[b] - zs[b] * wk
            dv = dk[b] - wk * wk if bi[b] != k else -1.0
            v = abs(cv) if dv > tk else -1.0
            take = v > best[b]
            best[b] = v if take else best[b]
            bi2[b] = k if take else bi2[b]
    for b in range(BLOCK):
        k = max(bi2[b], 0)
        wk = G[bi[b], k] * invl[b]
        dv = delta[k, b] - wk * wk
        err[b] -= best[b] * best[b] / dv if bi2[b] >= 0 else 0.0


@njit(cache=True, error_model="numpy")
def _record_last_step(s, G, c, delta, w, sel, z, Rm, bi, bi2, invl):  # pragma: no cover - compiled
    """Codes for the last step after _update_select_gain chose atom bi2[b]: recompute its projection,
    correlation and delta (exactly as there) and record them as _take_step would."""
    p = s - 1  # the step whose update was fused
    for b in range(BLOCK):
        k = bi2[b]
        sel[s, b] = k
        if k < 0:
            z[s, b] = 0.0
            Rm[s, s, b] = 1.0
            for r in range(s):
                Rm[r, s, b] = 0.0
            continue
        j = bi[b]
        wk = G[j, k]
        for r in range(p):
            wk -= w[r, j, b] * w[r, k, b]
        wk *= invl[b]
        L = np.sqrt(delta[k, b] - wk * wk)
        z[s, b] = (c[k, b] - z[p, b] * wk) / L
        Rm[s, s, b] = L
        for r in range(p):
            Rm[r, s, b] = w[r, k, b]
        Rm[p, s, b] = wk


@njit(cache=True, error_model="numpy")
def _omp_block(D, G, F, norms2, T, ws, want_codes):  # pragma: no cover - compiled
    """Batch-OMP (Cholesky form) of one (d, BLOCK) panel ``F`` of signals, squared norms ``norms2 (BLOCK,)``.

    Always writes ``err[b] = ||f||^2 - ||P_I f||^2`` (clipped at 0). With ``want_codes`` also, for lane b:
    ``sel[s, b]`` the atom chosen at step s (-1: none selectable), ``z[s, b]`` the residual's coordinate on
    the s-th orthonormalised atom and ``Rm[:, :, b]`` the upper-triangular factor with D_I = Q R.
    Correlations are updated as c <- c - z_s w_s with w_s[k] = <d_k, q_s>, and
    delta[k] = ||d_k||^2 - sum_s w_s[k]^2 is the squared norm of d_k's part orthogonal to the support.
    """
    c, delta, w, sel, z, Rm, err, best, bi, invl, aux, wrow, bi2 = ws
    K = D.shape[1]
    _correlations(D, F, c)
    for k in range(K):
        gkk = G[k, k]
        dk = delta[k]
        for b in range(BLOCK):
            dk[b] = gkk
    err[:] = norms2
    for s in range(T):
        if s == T - 1 and not want_codes:
            _select(G, c, delta, best, bi)
            _subtract_gain(err, best, delta, bi)
            break
        _select(G, c, delta, best, bi)
        _take_step(s, c, delta, w, sel, z, Rm, err, bi, invl, aux)
        if s == T - 1:
            break
        if s == T - 2:
            _update_select_gain(s, G, c, delta, w, z, bi, invl, best, bi2, wrow, err)
            if want_codes:
                _record_last_step(s + 1, G, c, delta, w, sel, z, Rm, bi, bi2, invl)
            break
        _update(s, G, c, delta, w, z, bi, invl)
    for b in range(BLOCK):
        err[b] = max(err[b], 0.0)


@njit(cache=True, error_model="numpy")
def _back_substitute(ws, T, b, coef):  # pragma: no cover - compiled
    """Coefficients on the selected atoms of lane b: solve R g = z."""
    z = ws[4]
    Rm = ws[5]
    for s in range(T - 1, -1, -1):
        acc = z[s, b]
        for s2 in range(s + 1, T):
            acc -= Rm[s, s2, b] * coef[s2]
        coef[s] = acc / Rm[s, s, b]


@njit(cache=True, error_model="numpy")
def _task_range(task, n_tasks, n_items):  # pragma: no cover - compiled
    return (task * n_items) // n_tasks, ((task + 1) * n_items) // n_tasks


@njit(parallel=True, nogil=True, cache=True, error_model="numpy")
def _omp_codes_kernel(D, G, FT, norms2, T, codes, errors, n_tasks):  # pragma: no cover - compiled
    d, K = D.shape
    n_blocks = FT.shape[0]
    n = codes.shape[0]
    n_tasks = min(n_blocks, n_tasks)
    for task in prange(n_tasks):
        ws = _workspace(K, T)
        coef = np.empty(T)
        lo, hi = _task_range(task, n_tasks, n_blocks)
        for blk in range(lo, hi):
            start = blk * BLOCK
            nb = min(BLOCK, n - start)
            _omp_block(D, G, FT[blk], norms2[blk], T, ws, True)
            sel = ws[3]
            err = ws[6]
            for b in range(nb):
                _back_substitute(ws, T, b, coef)
                for s in range(T):
                    if sel[s, b] >= 0:
                        codes[start + b, sel[s, b]] = coef[s]
                errors[start + b] = err[b]


@njit(parallel=True, nogil=True, cache=True, error_model="numpy")
def _exact_errors_kernel(D, G, X, T, errors, n_tasks):  # pragma: no cover - compiled
    """Best support of size <= T (T in {1, 2}) by enumeration; ``errors`` holds greedy's on entry."""
    d, K = D.shape
    n = X.shape[0]
    n_tasks = min(n, n_tasks)
    for task in prange(n_tasks):
        a = np.empty(K)
        lo, hi = _task_range(task, n_tasks, n)
        for i in range(lo, hi):
            for k in range(K):
                acc = 0.0
                for t in range(d):
                    acc += D[t, k] * X[i, t]
                a[k] = acc
            norm2 = 0.0
            for t in range(d):
                norm2 += X[i, t] * X[i, t]
            best_gain = 0.0
            for p in range(K):
                gpp = G[p, p]
                if gpp <= 0.0:
                    continue
                gain1 = a[p] * a[p] / gpp
                best_gain = max(best_gain, gain1)
                if T < 2:
                    continue
                for q in range(p + 1, K):
                    # Cholesky of the 2x2 system; a (numerically) dependent pair is skipped, its singles count
                    dq = G[q, q] - G[p, q] * G[p, q] / gpp
                    if dq <= DEPENDENCE_TOL * G[q, q]:
                        continue
                    cq = a[q] - G[p, q] * a[p] / gpp
                    best_gain = max(best_gain, gain1 + cq * cq / dq)
            errors[i] = min(errors[i], max(norm2 - best_gain, 0.0))


@njit(parallel=True, cache=True, error_model="numpy")
def _grams(dictionaries, n_tasks):  # pragma: no cover - compiled
    """Gram matrices (S, K, K) of float64 dictionaries (S, d, K), each computed once."""
    S, d, K = dictionaries.shape
    G = np.empty((S, K, K))
    n_tasks = min(S, n_tasks)
    for task in prange(n_tasks):
        lo, hi = _task_range(task, n_tasks, S)
        for s in range(lo, hi):
            G[s] = _gram(dictionaries[s])
    return G


@njit(parallel=True, nogil=True, cache=True, error_model="numpy")
def _score_kernel(D64, G, FT, norms2, n, T, errors, n_tasks):  # pragma: no cover - compiled
    """Greedy-OMP error sums per dictionary, (S,): one pass, no (S, K, n).

    Each sum runs over the descriptor blocks in order, each block's over its lanes in order, whichever thread
    computed what: the bytes do not depend on the thread count. With S >= n_tasks a task takes whole
    dictionaries (extra memory O(S)); with fewer dictionaries than tasks it takes (dictionary, block) items and
    the per-block sums are added up afterwards (O(S n / BLOCK), small since S is).

    With S = 1 and ``errors`` of shape (n,), the per-signal errors are written there too. ``D64`` may be float32
    (each entry is widened exactly to float64 where it is used, so the result is the same bytes as for a
    float64 copy). ``G`` of shape (0, K, K) means: compute each dictionary's Gram matrix in the task that needs
    it, rather than an (S, K, K) array up front (1.1 KB per shape).

    Used by ``similarity`` as well. The kernels that call ``_omp_block`` live in this file because numba's
    cache is invalidated per source file: a kernel cached from another file would keep a stale copy.
    """
    S, d, K = D64.shape
    n_blocks = FT.shape[0]
    whole = S >= n_tasks
    n_items = S if whole else S * n_blocks
    blocks_per_item = n_blocks if whole else 1
    totals = np.zeros(S)
    partial = np.empty((0 if whole else S, n_blocks))
    per_signal = errors.shape[0] == n and S == 1
    own_grams = G.shape[0] == 0
    n_tasks = min(n_items, n_tasks)
    for task in prange(n_tasks):
        ws = _workspace(K, T)
        err = ws[6]
        lo, hi = _task_range(task, n_tasks, n_items)
        Gs = np.empty((K, K))
        current = -1
        for item in range(lo, hi):
            s = item if whole else item // n_blocks
            first = 0 if whole else item - s * n_blocks
            if own_grams:
                if s != current:  # a task's items run through the dictionaries in order: one Gram each
                    Gs = _gram(D64[s])
                    current = s
            else:
                Gs = G[s]
            for blk in range(first, first + blocks_per_item):
                start = blk * BLOCK
                nb = min(BLOCK, n - start)
                _omp_block(D64[s], Gs, FT[blk], norms2[blk], T, ws, False)
                acc = 0.0
                for b in range(nb):
                    acc += err[b]
                if whole:
                    totals[s] += acc
                else:
                    partial[s, blk] = acc
                if per_signal:
                    for b in range(nb):
                        errors[start + b] = err[b]
    for s in range(partial.shape[0]):
        for blk in range(n_blocks):
            totals[s] += partial[s, blk]
    return totals


# ----------------------------------------------------------------------------------------------------------
# public sparse coding


def omp(dictionary: np.ndarray, signals: np.ndarray, sparsity: int) -> np.ndarray:
    """Sparse codes by batched greedy orthogonal matching pursuit.

    Parameters
    ----------
    dictionary : ndarray of shape (d, K)
        Atoms as columns. Columns are assumed to have unit norm (greedy selection compares raw correlations).
    signals : ndarray of shape (n, d)
        One signal per row.
    sparsity : int
        Number of greedy steps T, ``1 <= T <= K``.

    Returns
    -------
    codes : ndarray of shape (n, K), float64
        At most T non-zeros per row; ``signals ~= codes @ dictionary.T``.

    Notes
    -----
    Batch-OMP [1]_: correlations ``D^T f`` and the Gram matrix ``D^T D`` are computed once, and each step
    updates a Cholesky (QR) factor of the selected atoms, so the residual is never formed. At each step the
    atom with the largest ``|<r, d_k>|`` is selected (lowest index among exact ties) among atoms that are not
    numerically dependent on the ones already selected (see ``DEPENDENCE_TOL``); if none is selectable the
    remaining steps are no-ops. A zero signal gets the zero code.

    References
    ----------
    .. [1] R. Rubinstein, M. Zibulevsky, M. Elad, "Efficient implementation of the K-SVD algorithm using batch
       orthogonal matching pursuit", Technion CS-2008-08, 2008.
    """
    D = _validate_dictionary(dictionary)
    X = _validate_signals(signals, D.shape[0])
    T = _validate_sparsity(sparsity, D.shape[1])
    FT, norms2 = _prepare_signals(X)
    codes = np.zeros((X.shape[0], D.shape[1]))
    errors = np.empty(X.shape[0])
    if X.shape[0]:
        with _parallelism(X.shape[0]) as n_tasks:
            _omp_codes_kernel(D, _gram(D), FT, norms2, T, codes, errors, n_tasks)
    return codes


def omp_errors(dictionary: np.ndarray, signals: np.ndarray, sparsity: int, exact: bool = False) -> np.ndarray:
    """Squared residual norms ``||f - D g||^2`` of the sparse codes of ``signals``.

    Parameters
    ----------
    dictionary : ndarray of shape (d, K)
        Atoms as columns, assumed unit-norm.
    signals : ndarray of shape (n, d)
    sparsity : int
        At most T atoms per signal, ``1 <= T <= K``.
    exact : bool, default False
        False: the greedy OMP code of :func:`omp`. True (T <= 2 only): the best support of size <= T found by
        enumerating all atoms (T = 1) or all pairs (T = 2); never above the greedy error.

    Returns
    -------
    errors : ndarray of shape (n,), float64
        Non-negative. Computed as ``||f||^2 - ||P_I f||^2`` from the Cholesky factors (absolute accuracy
        about ``1e-16 * ||f||^2``).

    Raises
    ------
    ValueError
        Bad shapes or dtypes, non-finite values, sparsity out of range, or ``exact=True`` with T > 2.

    Notes
    -----
    Greedy mode is Batch-OMP (Rubinstein, Zibulevsky, Elad 2008), as in :func:`omp`.
    """
    D = _validate_dictionary(dictionary)
    X = _validate_signals(signals, D.shape[0])
    T = _validate_sparsity(sparsity, D.shape[1])
    if exact and T > 2:
        raise ValueError(f"`exact=True` supports sparsity <= 2 only, got sparsity={T}")
    FT, norms2 = _prepare_signals(X)
    errors = np.empty(X.shape[0])
    if X.shape[0]:
        G = _gram(D)
        with _parallelism(X.shape[0]) as n_tasks:
            _score_kernel(D[None], G[None], FT, norms2, X.shape[0], T, errors, n_tasks)
        if exact:
            X64 = np.ascontiguousarray(X, dtype=np.float64)
            with _parallelism(X.shape[0] * D.shape[1]) as n_tasks:
                _exact_errors_kernel(D, G, X64, T, errors, n_tasks)
    return errors


# ----------------------------------------------------------------------------------------------------------
# K-SVD


@njit(parallel=True, cache=True, error_model="numpy")
def _ksvd_code_kernel(D, G, X, FT, norms2, T, support, coef, R, n_tasks):  # pragma: no cover - compiled
    """Sparse-coding stage: OMP for every signal; a signal keeps its previous code if that one is better."""
    d, K = D.shape
    n_blocks = FT.shape[0]
    n = X.shape[0]
    n_tasks = min(n_blocks, n_tasks)
    for task in prange(n_tasks):
        ws = _workspace(K, T)
        g = np.empty(T)
        r = np.empty(d)
        lo, hi = _task_range(task, n_tasks, n_blocks)
        for blk in range(lo, hi):
            start = blk * BLOCK
            nb = min(BLOCK, n - start)
            _omp_block(D, G, FT[blk], norms2[blk], T, ws, True)
            sel = ws[3]
            err = ws[6]
            for b in range(nb):
                i = start + b
                e_old = 0.0
                for t in range(d):
                    e_old += R[i, t] * R[i, t]
                if not err[b] < e_old:  # the Cholesky estimate screens; the explicit residual decides
                    continue
                _back_substitute(ws, T, b, g)
                for t in range(d):
                    r[t] = X[i, t]
                for s in range(T):
                    k = sel[s, b]
                    if k >= 0:
                        for t in range(d):
                            r[t] -= g[s] * D[t, k]
                e_new = 0.0
                for t in range(d):
                    e_new += r[t] * r[t]
                if e_new < e_old:
                    for s in range(T):
                        support[i, s] = sel[s, b]
                        coef[i, s] = g[s] if sel[s, b] >= 0 else 0.0
                    for t in range(d):
                        R[i, t] = r[t]


@njit(cache=True, error_model="numpy", fastmath={"reassoc", "contract"})
def _row_gram(E, m):  # pragma: no cover - compiled
    """E[:, :m] E[:, :m]^T (d, d). Reassociation lets the long dot products vectorise; the order is fixed by
    the compiled code, so the result is still deterministic."""
    d = E.shape[0]
    M = np.empty((d, d))
    for a in range(d):
        Ea = E[a]
        for b in range(a, d):
            Eb = E[b]
            acc = 0.0
            for u in range(m):
                acc += Ea[u] * Eb[u]
            M[a, b] = acc
            M[b, a] = acc
    return M


@njit(cache=True, error_model="numpy")
def _ksvd_update_kernel(D, support, coef, R, users, slots, E, x):  # pragma: no cover - compiled
    """Dictionary-update stage: exact rank-1 SVD update of each atom over its users, in atom order.

    ``users``, ``slots`` (n T,), ``E`` (d, n T) and ``x`` (n T,) are work buffers, allocated once per fit
    (a fresh 1.6 MB ``E`` per iteration costs page faults worth a tenth of the update).
    Returns a (K,) bool mask of atoms to replace: unused ones, and the later atom of each near-duplicate pair.
    """
    n, T = support.shape
    d, K = D.shape
    offsets = np.zeros(K + 1, dtype=np.int64)
    for i in range(n):
        for s in range(T):
            k = support[i, s]
            if k >= 0 and coef[i, s] != 0.0:
                offsets[k + 1] += 1
    for k in range(K):
        offsets[k + 1] += offsets[k]
    fill = offsets[:K].copy()
    for i in range(n):
        for s in range(T):
            k = support[i, s]
            if k >= 0 and coef[i, s] != 0.0:
                users[fill[k]] = i
                slots[fill[k]] = s
                fill[k] += 1
    replace = np.zeros(K, dtype=np.bool_)
    old = np.empty(d)
    for k in range(K):
        lo, hi = offsets[k], offsets[k + 1]
        m = hi - lo
        if m == 0:
            replace[k] = True
            continue
        for t in range(d):
            old[t] = D[t, k]
        for u in range(m):
            i = users[lo + u]
            g = coef[i, slots[lo + u]]
            for t in range(d):
                E[t, u] = R[i, t] + g * old[t]
        # E_k = U S V^T: the new atom is the top left singular vector u, the new coefficients S V^T = E_k^T u
        _, vecs = np.linalg.eigh(_row_gram(E, m))
        atom = vecs[:, d - 1].copy()
        atom /= np.sqrt(np.sum(atom * atom))
        if np.sum(atom * old) < 0.0:
            atom = -atom
        for t in range(d):
            D[t, k] = atom[t]
        x[:m] = 0.0
        for t in range(d):
            at = atom[t]
            Et = E[t]
            for u in range(m):
                x[u] += Et[u] * at
        for u in range(m):
            i = users[lo + u]
            coef[i, slots[lo + u]] = x[u]
            for t in range(d):
                R[i, t] = E[t, u] - x[u] * atom[t]
    for j in range(K):
        if replace[j]:
            continue
        for i in range(j):
            if replace[i]:
                continue
            acc = 0.0
            for t in range(d):
                acc += D[t, i] * D[t, j]
            if abs(acc) > DUPLICATE_COHERENCE:
                replace[j] = True
                break
    return replace


@njit(cache=True, error_model="numpy", fastmath={"reassoc", "contract"})
def _mean_squared_rows(R):  # pragma: no cover - compiled
    """Mean squared row norm; reassociated (vectorised) in an order fixed by the compiled code."""
    flat = R.reshape(-1)
    acc = 0.0
    for i in range(flat.size):
        acc += flat[i] * flat[i]
    return acc / R.shape[0]


@njit(cache=True, error_model="numpy")
def _pick_distinct(Xn, order, atoms, n_taken):  # pragma: no cover - compiled
    """Append to ``atoms (K, d)`` the rows of ``Xn`` in ``order`` that are no near-duplicate of one taken."""
    K, d = atoms.shape
    for idx in order:
        if n_taken == K:
            break
        ok = True
        for m in range(n_taken):
            acc = 0.0
            for t in range(d):
                acc += atoms[m, t] * Xn[idx, t]
            if abs(acc) > DUPLICATE_COHERENCE:
                ok = False
                break
        if ok:
            atoms[n_taken, :] = Xn[idx, :]
            n_taken += 1
    return n_taken


@njit(cache=True, error_model="numpy")
def _replacement_candidates(FT, norms2, R, atoms):  # pragma: no cover - compiled
    """Signals that may replace an atom: squared residual above 1e-10 of their energy.

    ``FT``, ``norms2`` are the signals' panels (see ``_prepare_signals``), ``R`` (n, d) their residuals and
    ``atoms`` (P, d) the atoms placed so far, one per row. Returns the candidates' indices (ascending), squared
    residuals, and the largest |cosine| between each candidate and the ``atoms`` (0 when P = 0).
    This runs in most iterations of a long fit, so the cosines are taken a panel at a time, over the lanes.
    """
    n, d = R.shape
    P = atoms.shape[0]
    idx = np.empty(n, dtype=np.int64)
    score = np.empty(n)
    coherence = np.empty(n)
    best = np.empty(BLOCK)
    c = np.empty((P, BLOCK))
    atoms_by_column = np.ascontiguousarray(atoms.T)
    m = 0
    for blk in range(FT.shape[0]):
        _correlations(atoms_by_column, FT[blk], c)
        for b in range(BLOCK):
            best[b] = 0.0
        for p in range(P):
            cp = c[p]
            for b in range(BLOCK):
                best[b] = max(best[b], abs(cp[b]))
        start = blk * BLOCK
        nrm = norms2[blk]
        for b in range(min(BLOCK, n - start)):
            i = start + b
            r2 = 0.0
            for t in range(d):
                r2 += R[i, t] * R[i, t]
            if not r2 > 1e-10 * nrm[b]:
                continue
            idx[m] = i
            score[m] = r2
            coherence[m] = best[b] / np.sqrt(nrm[b])
            m += 1
    return idx[:m], score[:m], coherence[:m]


@njit(cache=True, error_model="numpy")
def _raise_coherence(X, norms2, idx, atom, coherence):  # pragma: no cover - compiled
    """coherence[j] = max(coherence[j], |cos(X[idx[j]], atom)|) for a newly placed unit ``atom``."""
    d = X.shape[1]
    for j in range(idx.size):
        i = idx[j]
        acc = 0.0
        for t in range(d):
            acc += X[i, t] * atom[t]
        coherence[j] = max(coherence[j], abs(acc) / np.sqrt(norms2[i]))


def _random_unit_vectors(rng: np.random.Generator, count: int, d: int) -> np.ndarray:
    V = rng.standard_normal((count, d))
    norms = np.linalg.norm(V, axis=1, keepdims=True)
    V[norms[:, 0] == 0.0] = 1.0  # probability zero; keeps the division safe
    return V / np.linalg.norm(V, axis=1, keepdims=True)


def _initial_dictionary(
    X: np.ndarray, norms2: np.ndarray, n_atoms: int, rng: np.random.Generator
) -> np.ndarray:
    """Distinct normalised training signals in random order; random unit vectors when too few are distinct."""
    nonzero = np.flatnonzero(norms2 > 0.0)
    Xn = X[nonzero] / np.sqrt(norms2[nonzero])[:, None]
    atoms = np.zeros((n_atoms, X.shape[1]))
    n_taken = _pick_distinct(Xn, rng.permutation(nonzero.size), atoms, 0) if nonzero.size else 0
    if n_taken < n_atoms:
        atoms[n_taken:] = _random_unit_vectors(rng, n_atoms - n_taken, X.shape[1])
    return np.ascontiguousarray(atoms.T)


def _replace_atoms(
    D: np.ndarray,
    replace: np.ndarray,
    X: np.ndarray,
    norms2: np.ndarray,
    support: np.ndarray,
    coef: np.ndarray,
    R: np.ndarray,
    rng: np.random.Generator,
    panels: tuple[np.ndarray, np.ndarray] | None = None,
) -> int:
    """Replace the flagged atoms by the worst-represented signals (normalised); returns how many changed.

    A candidate signal must be badly represented (squared residual above 1e-10 of its energy), not taken yet
    and not a near-duplicate of an atom kept or placed. When none is left, a near-duplicate atom gets a random
    unit vector from ``rng`` and an unused atom is left as it is. Signals using a replaced atom lose that
    coefficient, and their residual grows accordingly. ``panels`` are ``_prepare_signals(X)`` when the caller
    has them.
    """
    # This runs in every iteration that flags an atom (with the paper's fixed 1000 iterations often every one:
    # an unused atom that nothing can replace), so the candidate filter is one compiled O(n d K) pass; the
    # pick is an argmax over the mask (the lowest index among equal residuals, as a stable sort would give).
    FT, norms2_panels = panels if panels is not None else _prepare_signals(X)
    bad, score, coherence = _replacement_candidates(FT, norms2_panels, R, np.ascontiguousarray(D[:, ~replace].T))
    available = np.ones(bad.size, dtype=bool)
    used = coef != 0.0
    n_changed = 0
    for k in np.flatnonzero(replace):
        ok = available & (coherence <= DUPLICATE_COHERENCE)
        users = (support == k) & used
        if ok.any():
            pick = int(np.argmax(np.where(ok, score, -1.0)))
            available[pick] = False
            new_atom = X[bad[pick]] / np.sqrt(norms2[bad[pick]])
        elif users.any():
            new_atom = _random_unit_vectors(rng, 1, D.shape[0])[0]
        else:
            continue
        rows, slots = np.nonzero(users)
        R[rows] += coef[rows, slots][:, None] * D[:, k][None, :]
        coef[rows, slots] = 0.0
        support[rows, slots] = -1
        used[rows, slots] = False
        D[:, k] = new_atom
        n_changed += 1
        # coherence only grows and availability only shrinks: once no candidate is ok, none will be, and the
        # atoms placed after that need not enter the coherence
        if ok.any():
            _raise_coherence(X, norms2, bad, D[:, k].copy(), coherence)
    return n_changed


def _validate_ksvd_args(
    n_atoms: object, sparsity: object, max_iter: object, tol: object, seed: object
) -> None:
    for name, value in (("n_atoms", n_atoms), ("max_iter", max_iter)):
        if isinstance(value, bool) or not isinstance(value, int | np.integer) or value < 1:
            raise ValueError(f"`{name}` should be a positive int, got {value!r}")
    _validate_sparsity(sparsity, int(n_atoms))  # type: ignore[call-overload]
    if not isinstance(tol, int | float | np.floating) or not np.isfinite(tol) or tol < 0:
        raise ValueError(f"`tol` should be a finite number >= 0, got {tol!r}")
    if isinstance(seed, bool) or not isinstance(seed, int | np.integer):
        raise ValueError(f"`seed` should be an int, got {seed!r}")


def ksvd(
    signals: np.ndarray,
    n_atoms: int = 12,
    sparsity: int = 2,
    max_iter: int = 1000,
    tol: float = 1e-6,
    seed: int = 0,
) -> KSVDResult:
    """Learn a dictionary for T-sparse coding of ``signals`` with K-SVD.

    Parameters
    ----------
    signals : ndarray of shape (n, d)
        Training signals, one per row (I-HKS descriptors: unit-norm, d = 10).
    n_atoms : int, default 12
        Dictionary size K.
    sparsity : int, default 2
        Atoms per signal T, ``1 <= T <= K``.
    max_iter : int, default 1000
        Maximum number of iterations (the paper runs 1000).
    tol : float, default 1e-6
        Stop after iteration i when ``(e[i-1] - e[i]) / e[i-1] < tol`` (``e`` the mean training error; the
        ratio is taken as 0 when ``e[i-1] == 0``) has held for ``PATIENCE`` (3) consecutive iterations; an
        iteration that replaced an atom resets the count. ``tol=0`` runs exactly ``max_iter`` iterations (the
        paper's fixed 1000).
    seed : int, default 0
        Seed of ``np.random.default_rng``; the only source of randomness. Same seed, same bytes.

    Returns
    -------
    KSVDResult
        ``dictionary (d, K)`` with unit-norm columns, ``errors (n_iter,)``, ``n_iter``, ``converged``,
        ``replaced (n_iter,)``.

    Raises
    ------
    ValueError
        ``signals`` not a finite real (n, d) array with n, d >= 1, or an argument out of range; the message
        holds the bad value. Fewer (distinct) signals than atoms is not an error (see Notes).

    Notes
    -----
    K-SVD of Aharon, Elad and Bruckstein [1]_, each iteration:

    1. Sparse coding with Batch-OMP [2]_ (:func:`omp`). A signal keeps its previous code when that code has a
       smaller error under the current dictionary (both are feasible T-sparse codes; greedy OMP is not
       optimal), which makes the training error non-increasing.
    2. For each atom k in order, over the signals whose code uses it with a non-zero coefficient: the
       exact rank-1 SVD of the error matrix ``E_k`` (top eigenvector of the d x d matrix ``E_k E_k^T``)
       gives the new atom and the new coefficients; the sign keeps ``<new, old> >= 0``.
    3. Unused atoms, and the later atom of each pair with ``|<a_i, a_j>| > 0.99``, are replaced by the
       worst-represented signals (normalised), as in KSVD-Box [2]_. Only this step can raise the error.

    The initial atoms are distinct training signals (pairwise ``|cos| <= 0.99``) drawn in the order of
    ``rng.permutation``; when the signals have fewer distinct directions than K, the rest are random unit
    vectors from the same ``rng``. A replacement signal must be badly represented (squared residual above
    1e-10 of its energy) and no near-duplicate of an atom; when none is left an unused atom stays as it is and
    a near-duplicate one becomes a random unit vector. Zero signals keep the zero code. ``errors[i]`` is the
    mean of ``||f_j - D g_j||^2`` after iteration i.

    References
    ----------
    .. [1] M. Aharon, M. Elad, A. Bruckstein, "K-SVD: An algorithm for designing overcomplete dictionaries for
       sparse representation", IEEE Trans. Signal Processing 54(11), 2006.
    .. [2] R. Rubinstein, M. Zibulevsky, M. Elad, "Efficient implementation of the K-SVD algorithm using batch
       orthogonal matching pursuit", Technion CS-2008-08, 2008.
    """
    X = _as_real_2d("signals", signals)
    if X.shape[0] < 1 or X.shape[1] < 1:
        raise ValueError(f"`signals` should have shape (n, d) with n, d >= 1, shape is {X.shape}")
    _validate_ksvd_args(n_atoms, sparsity, max_iter, tol, seed)
    T = int(sparsity)
    X = np.ascontiguousarray(X, dtype=np.float64)
    FT, norms2 = _prepare_signals(X)
    rng = np.random.default_rng(int(seed))
    flat_norms2 = norms2.reshape(-1)[: X.shape[0]]
    D = _initial_dictionary(X, flat_norms2, int(n_atoms), rng)
    support = np.full((X.shape[0], T), -1, dtype=np.int64)
    coef = np.zeros((X.shape[0], T))
    R = X.copy()
    users = np.empty(X.shape[0] * T, dtype=np.int64)
    slots = np.empty(X.shape[0] * T, dtype=np.int64)
    E = np.empty((X.shape[1], X.shape[0] * T))  # E_k^T of the atom being updated, one column per user
    x = np.empty(X.shape[0] * T)
    errors = np.empty(int(max_iter))
    replaced = np.zeros(int(max_iter), dtype=np.int64)
    converged = False
    stall = 0
    it = 0
    with _parallelism(X.shape[0]) as n_tasks:
        for it in range(int(max_iter)):
            _ksvd_code_kernel(D, _gram(D), X, FT, norms2, T, support, coef, R, n_tasks)
            replace = _ksvd_update_kernel(D, support, coef, R, users, slots, E, x)
            if replace.any():
                replaced[it] = _replace_atoms(D, replace, X, flat_norms2, support, coef, R, rng, (FT, norms2))
            errors[it] = _mean_squared_rows(R)
            if it > 0:
                prev = errors[it - 1]
                rel = (prev - errors[it]) / prev if prev > 0.0 else 0.0
                stall = 0 if replaced[it] else (stall + 1 if rel < tol else 0)
                if tol > 0 and stall >= PATIENCE:
                    converged = True
                    break
    n_iter = it + 1
    return KSVDResult(
        dictionary=D,
        errors=errors[:n_iter].copy(),
        n_iter=n_iter,
        converged=converged,
        replaced=replaced[:n_iter].copy(),
    )
