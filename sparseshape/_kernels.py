"""Numba-compiled kernels of sparse coding and K-SVD; private: `sparseshape.sparse` and `sparseshape.similarity`
validate the inputs and call them.

Every compiled function that calls another lives in this one file, with the constants the kernels read: numba
compiles a global's value into the code and keys its cache on the source file, so a kernel cached from another
file would keep a stale copy of a helper or a constant changed here.
"""

from __future__ import annotations

import numpy as np
from numba import njit, prange

# An atom whose component orthogonal to the span of the atoms already selected has squared norm
# <= DEPENDENCE_TOL * ||d_k||^2 is not selectable: adding it would make the least-squares system singular
# (two nearly identical atoms: det -> 0 -> NaN). Exact-arithmetic OMP never selects such an atom while the
# residual is non-zero (its correlation with the residual is zero), so the rule only acts on rounding noise.
DEPENDENCE_TOL = 1e-10

# K-SVD treats two atoms with |<a_i, a_j>| > DUPLICATE_COHERENCE as near-duplicates and replaces the later one
# (the "clear dictionary" step of Rubinstein's KSVD-Box; 0.99 is its default mu_thresh).
DUPLICATE_COHERENCE = 0.99

# Signals coded per block: the kernels work on (K, BLOCK) panels so that the loops over signals vectorise.
BLOCK = 128


# ----------------------------------------------------------------------------------------------------------
# Batch-OMP of one (d, BLOCK) panel of signals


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


# inline="always": numba inlines it in its own IR, so _update_select_gain_first (the T = 2 hot loop) compiles to
# the machine code it had with the loop written out (compared in the assembly: one load folded into a multiply).
# As a plain call, LLVM inlined it with other alias checks and score_many's best times were ~1% slower.
@njit(cache=True, error_model="numpy", inline="always")
def _select_updated(k, G, c, delta, zs, wrow, bi, best, bi2):  # pragma: no cover - compiled
    """Running argmax, as in _select, of atom k's updated |correlation| ``c[k] - zs wrow``, selectable when its
    updated ``delta[k] - wrow^2`` is above the tolerance and it is not the atom bi[b] just selected."""
    tk = DEPENDENCE_TOL * G[k, k]
    ck = c[k]
    dk = delta[k]
    for b in range(BLOCK):
        wk = wrow[b]
        cv = ck[b] - zs[b] * wk
        dv = dk[b] - wk * wk if bi[b] != k else -1.0
        v = abs(cv) if dv > tk else -1.0
        take = v > best[b]
        best[b] = v if take else best[b]
        bi2[b] = k if take else bi2[b]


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
        _projections(s, G, w, bi, invl, k, wrow)
        _select_updated(k, G, c, delta, zs, wrow, bi, best, bi2)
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
        gk = G[k]  # G is symmetric: row k is column k, contiguous
        for b in range(BLOCK):
            wrow[b] = gk[bi[b]] * invl[b]
        _select_updated(k, G, c, delta, zs, wrow, bi, best, bi2)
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


# ----------------------------------------------------------------------------------------------------------
# sparse coding and scoring, parallel over tasks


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


@njit(parallel=True, nogil=True, cache=True, error_model="numpy")
def _weighted_score_kernel(D64, FT, norms2, weights, T, n_tasks):  # pragma: no cover - compiled
    """Weighted greedy-OMP error sums per dictionary, (S,): ``sum_b weights[blk, b] * err[blk, b]``.

    The coarse stage of `sparseshape.cascade`: the same Batch-OMP pass per block as ``_score_kernel`` (whole
    dictionaries per task, each Gram matrix computed in its task), each lane's error weighted. Padded lanes
    carry weight 0. The sums run over the blocks in order, so the bytes do not depend on the thread count.
    """
    S, d, K = D64.shape
    n_blocks = FT.shape[0]
    totals = np.zeros(S)
    n_tasks = min(S, n_tasks)
    for task in prange(n_tasks):
        ws = _workspace(K, T)
        err = ws[6]
        lo, hi = _task_range(task, n_tasks, S)
        for s in range(lo, hi):
            Gs = _gram(D64[s])
            acc = 0.0
            for blk in range(n_blocks):
                _omp_block(D64[s], Gs, FT[blk], norms2[blk], T, ws, False)
                wb = weights[blk]
                for b in range(BLOCK):
                    acc += wb[b] * err[b]
            totals[s] = acc
    return totals


@njit(cache=True, error_model="numpy")
def _farthest_rows(X, budget, first):  # pragma: no cover - compiled
    """Greedy farthest-point sampling of the rows of ``X`` (n, d) in Euclidean distance, from row ``first``.

    Returns ``taken`` (m,) int64 in the order taken, m <= ``budget`` (fewer when every row coincides with a taken
    one), and ``owner`` (n,) int64: for each row, the position in ``taken`` of its nearest taken row (the earliest
    taken among exact ties). Each next row is the one farthest from those taken, the lowest index among ties.
    O(m n d).
    """
    n, d = X.shape
    taken = np.empty(min(budget, n), dtype=np.int64)
    owner = np.zeros(n, dtype=np.int64)
    nearest2 = np.empty(n)
    taken[0] = first
    for i in range(n):
        acc = 0.0
        for t in range(d):
            diff = X[i, t] - X[first, t]
            acc += diff * diff
        nearest2[i] = acc
    m = 1
    while m < taken.shape[0]:
        far = 0
        for i in range(1, n):
            if nearest2[i] > nearest2[far]:
                far = i
        if not nearest2[far] > 0.0:
            break
        taken[m] = far
        for i in range(n):
            acc = 0.0
            for t in range(d):
                diff = X[i, t] - X[far, t]
                acc += diff * diff
            if acc < nearest2[i]:
                nearest2[i] = acc
                owner[i] = m
        m += 1
    return taken[:m], owner


# ----------------------------------------------------------------------------------------------------------
# K-SVD


# The task and block loops repeat _omp_codes_kernel's; only the work per signal differs (dense codes there; here
# support, coefficients and residual). Sharing the loops would mean passing that work in as a compiled function
# along with each caller's own arrays: more machinery than the dozen lines it saves.
@njit(parallel=True, cache=True, error_model="numpy")
def _ksvd_code_kernel(D, G, X, FT, norms2, T, support, coef, R, keep_better, n_tasks):  # pragma: no cover - compiled
    """Sparse-coding stage: OMP for every signal. With ``keep_better`` a signal keeps its previous code if that
    one is better; without, every signal takes its greedy OMP code (the codes :func:`omp` returns)."""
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
                # greedy: the previous code counts as infinitely bad, so both tests below pass (err and e_new
                # are finite) and the rest of the loop is the same code in both modes
                e_old = np.inf
                if keep_better:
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
def _ksvd_update_kernel(D, support, coef, R, users, slots, E, x, duplicates):  # pragma: no cover - compiled
    """Dictionary-update stage: exact rank-1 SVD update of each atom over its users, in atom order.

    ``users``, ``slots`` (n T,), ``E`` (d, n T) and ``x`` (n T,) are work buffers, allocated once per fit
    (a fresh 1.6 MB ``E`` per iteration costs page faults worth a tenth of the update).
    Returns a (K,) bool mask of atoms to replace: unused ones, and with ``duplicates`` also the later atom of
    each near-duplicate pair.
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
    for j in range(K if duplicates else 0):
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
