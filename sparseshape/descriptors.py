"""Heat kernel signatures: plain HKS at given times, the paper's I-HKS with adaptive times (§3.3), the
scale-invariant HKS and the wave kernel signature (options of `Params.signature`)."""

from __future__ import annotations

from functools import cache
from importlib import resources

import numpy as np

from sparseshape.errors import SpectrumError

LN10 = float(np.log(10.0))
SIGNATURES = ("ihks", "sihks", "sihks+ihks", "sihks+ihks/10", "wks")
# "sihks+ihks/10": the 20-value pair projected on a fixed orthonormal 10-d basis shipped with the package (written
# by `python -m bench.pair_basis --write`): the pair's information at the old width, so the old scoring cost.
PAIR_BASIS_FILE = "pair_basis.npz"


def hks(eigenvalues: np.ndarray, eigenvectors: np.ndarray, times: np.ndarray) -> np.ndarray:
    """Heat kernel signature ``h(x, t) = sum_k exp(-lambda_k t) phi_k(x)^2`` (paper eq. 2; Sun et al. 2009).

    Parameters
    ----------
    eigenvalues : ndarray of shape (k,)
    eigenvectors : ndarray of shape (n_vertices, k)
        M-orthonormal columns matched to `eigenvalues`.
    times : ndarray of shape (n_times,)
        Positive diffusion times.

    Returns
    -------
    ndarray of shape (n_vertices, n_times)
    """
    eigenvalues = np.asarray(eigenvalues, dtype=np.float64)
    eigenvectors = np.asarray(eigenvectors, dtype=np.float64)
    times = np.asarray(times, dtype=np.float64)
    if eigenvectors.ndim != 2 or eigenvectors.shape[1] != eigenvalues.shape[0]:
        raise ValueError(
            f"eigenvectors must have shape (n, {eigenvalues.shape[0]}), got {eigenvectors.shape}"
        )
    if times.ndim != 1 or not np.all(times > 0):
        raise ValueError(f"times must be a 1-d array of positive values, got {times!r}")
    return (eigenvectors * eigenvectors) @ np.exp(-np.outer(eigenvalues, times))


def ihks_times(eigenvalues: np.ndarray, n_times: int = 10, window: float = 0.1) -> np.ndarray:
    """The I-HKS diffusion times of paper eq. 5.

    ``t_min = 4 ln 10 / lambda_max`` and ``t_max = 4 ln 10 / lambda_1``, with ``lambda_1`` the first non-zero and
    ``lambda_max`` the largest of the given eigenvalues. (The paper prints the two swapped; Sun et al. and the
    paper's own intent, "small time is more appropriate", fix the order: see docs/method.md.) Then ``n_times``
    log-spaced times from ``t_start = t_min`` to ``t_end = t_min + window * (t_max - t_min)``, ``window = 1/10``.

    Parameters
    ----------
    eigenvalues : ndarray of shape (k,)
        Ascending, starting with the zero eigenvalue of a connected mesh.
    n_times : int
    window : float
        Fraction of ``[t_min, t_max]`` the times span (the paper: 0.1).

    Returns
    -------
    ndarray of shape (n_times,)
    """
    eigenvalues = np.asarray(eigenvalues, dtype=np.float64)
    if n_times < 2:
        raise ValueError(f"n_times must be >= 2, got {n_times}")
    if not 0 < window <= 1:
        raise ValueError(f"window must be in (0, 1], got {window}")
    positive = eigenvalues[eigenvalues > 1e-12 * max(float(eigenvalues.max(initial=0.0)), 1e-300)]
    if positive.size < 2:
        raise SpectrumError(
            f"need at least two non-zero eigenvalues for adaptive times, got {positive.size} of {eigenvalues.size}"
        )
    lambda_first, lambda_max = float(positive.min()), float(positive.max())
    t_min = 4.0 * LN10 / lambda_max
    t_max = 4.0 * LN10 / lambda_first
    t_end = t_min + window * (t_max - t_min)
    return np.logspace(np.log10(t_min), np.log10(t_end), n_times)


def ihks(eigenvalues: np.ndarray, eigenvectors: np.ndarray, n_times: int = 10, window: float = 0.1) -> np.ndarray:
    """I-HKS descriptors of every vertex: HKS at `ihks_times`, each row scaled to unit L2 norm (paper eq. 3).

    Boundary exclusion is the caller's job (see `sparseshape.pipeline`), so that the rows stay aligned with the
    mesh's vertices.

    Returns
    -------
    ndarray of shape (n_vertices, n_times), float64
    """
    signature = hks(eigenvalues, eigenvectors, ihks_times(eigenvalues, n_times, window))
    return unit_rows(signature)


# The scale-invariant HKS grid (`sihks`): quarter-octave steps from 6 octaves below t_min over 24 octaves, wide
# enough that log h is flat at both ends for any shape of 100 eigenpairs (t_max / t_min = lambda_max / lambda_1 is
# far below 2^18), so that a shift of the whole curve moves the signal inside the window, not out of it.
SIHKS_STEPS_PER_OCTAVE = 4
SIHKS_OCTAVES_BELOW = 6
SIHKS_OCTAVES = 24
# Fourier bins of the slope (one sample fewer than the grid), the constant term included.
SIHKS_BINS = SIHKS_OCTAVES * SIHKS_STEPS_PER_OCTAVE // 2 + 1


def sihks_times(eigenvalues: np.ndarray) -> np.ndarray:
    """The log-spaced diffusion times of `sihks`: a fixed count, anchored at the I-HKS ``t_min`` of the spectrum."""
    t_min = ihks_times(eigenvalues, 2, 1.0)[0]
    steps = np.arange(SIHKS_OCTAVES * SIHKS_STEPS_PER_OCTAVE + 1) / SIHKS_STEPS_PER_OCTAVE - SIHKS_OCTAVES_BELOW
    return t_min * np.exp2(steps)


def sihks(eigenvalues: np.ndarray, eigenvectors: np.ndarray, n_times: int = 10) -> np.ndarray:
    """Scale-invariant HKS (Kokkinos & Bronstein, CVPR 2010): the HKS at log-spaced times, its log differentiated
    along log-time, and the magnitudes of that curve's discrete Fourier transform, unit-normalised per row.

    A change of scale, or of the area a partial shape keeps, multiplies the times at which the same heat
    diffusion happens: a shift along log-time, which the Fourier magnitudes ignore. So the descriptor of a part
    of a shape does not depend on how the part's own spectrum places its times, unlike `ihks`, whose times come
    from the part's ``lambda_1`` (which a cut limb moves most). The log removes the ``1 / area`` amplitude,
    the derivative the constant. Frequencies 1 .. n_times are kept; the constant term (the log ratio of ``h`` at
    the two ends of the window, which depends on the truncated spectrum's ``h(x, 0)``) is left out.

    Returns
    -------
    ndarray of shape (n_vertices, n_times), float64
    """
    if n_times > SIHKS_BINS - 1:
        raise ValueError(f"n_times must be at most {SIHKS_BINS - 1} for sihks, got {n_times}")
    signature = hks(eigenvalues, eigenvectors, sihks_times(eigenvalues))
    log_signature = np.log(np.maximum(signature, np.finfo(np.float64).tiny))
    slope = np.diff(log_signature, axis=1)
    magnitudes = np.abs(np.fft.rfft(slope, axis=1))
    return unit_rows(magnitudes[:, 1 : n_times + 1])


# Aubry et al.'s band width: 7 steps of a 100-energy grid over the log-eigenvalue range (their M = 100).
WKS_SIGMA_STEPS = 7.0
WKS_GRID = 100


def wks(eigenvalues: np.ndarray, eigenvectors: np.ndarray, n_energies: int = 10) -> np.ndarray:
    """Wave kernel signature (Aubry, Schlickewei & Cremers, ICCV 2011 workshops): at each log-energy ``e`` the
    share of the quantum particle's probability at ``x``, ``sum_k phi_k(x)^2 g_e(lambda_k) / sum_k g_e(lambda_k)``
    with ``g_e(lambda) = exp(-(e - log lambda)^2 / (2 sigma^2))``, a band-pass filter over the spectrum where the
    HKS is a low-pass one, unit-normalised per row.

    The energies follow Aubry et al.: ``e`` from ``log lambda_1 + 2 sigma`` to ``log lambda_max - 2 sigma``
    (``lambda_1`` the first non-zero eigenvalue; the constant eigenvector carries no information), ``sigma`` 7
    steps of a 100-energy grid over that range, and ``n_energies`` of them evenly spaced. Like the I-HKS times
    the grid comes from the shape's own spectrum, so a uniform scaling changes nothing after the normalisation.

    Returns
    -------
    ndarray of shape (n_vertices, n_energies), float64
    """
    eigenvalues = np.asarray(eigenvalues, dtype=np.float64)
    eigenvectors = np.asarray(eigenvectors, dtype=np.float64)
    positive = eigenvalues > eigenvalues[-1] * 1e-10
    if positive.sum() < 2:
        raise SpectrumError("the wave kernel signature needs at least two non-zero eigenvalues")
    log_values = np.log(eigenvalues[positive])
    span = float(log_values[-1] - log_values[0])
    sigma = WKS_SIGMA_STEPS * span / WKS_GRID
    energies = np.linspace(log_values[0] + 2 * sigma, log_values[-1] - 2 * sigma, n_energies)
    filters = np.exp(-((energies[None, :] - log_values[:, None]) ** 2) / (2 * sigma**2))  # (k, n_energies)
    squares = eigenvectors[:, positive] ** 2
    return unit_rows((squares @ filters) / filters.sum(axis=0))


@cache
def pair_basis() -> np.ndarray:
    """The shipped basis ``(20, 10)`` of "sihks+ihks/10" (package data ``sparseshape/data/pair_basis.npz``):
    orthonormal columns, the leading right singular vectors of pair descriptors of procedural shapes."""
    with resources.files("sparseshape").joinpath("data", PAIR_BASIS_FILE).open("rb") as handle, np.load(handle) as data:
        basis = np.asarray(data["basis"], dtype=np.float64)
    basis.setflags(write=False)
    return basis


def unit_rows(values: np.ndarray) -> np.ndarray:
    """Scale each row to unit L2 norm; all-zero rows stay zero."""
    norms = np.linalg.norm(values, axis=1, keepdims=True)
    return np.divide(values, norms, out=np.zeros_like(values), where=norms > 0)
