"""Calibration of predicted Gaussians: NLL, per-joint ellipsoid coverage, ML covariance scaling.

Convention:
    ``residual (N, 21, 3)`` is prediction minus ground truth in the error frame (see
    :func:`handuq.evaluation.align.align`), ``cov (N, 63, 63)`` a full joint-major covariance
    or ``joint_cov (N, 21, 3, 3)`` its per-joint blocks (block-diagonal model), in the squared
    unit of the residual. ``joints`` selects the joints evaluated (the Gaussian's marginal over
    them is used, which for a Gaussian is the sub-block of its covariance). Everything runs in
    float64.
"""

from __future__ import annotations

import numba
import numpy as np
from scipy import stats

from handuq.compiled import kernel
from handuq.topology import JOINT_DIM, NUM_JOINTS

__all__ = [
    "COVERAGE_LEVELS",
    "LOG_2PI",
    "apply_scale",
    "calibration_error",
    "coverage",
    "fit_joint_scales",
    "fit_scale",
    "gaussian_nll",
    "joint_blocks",
    "joint_mahalanobis_sq",
    "root_relative_covariance",
]

COVERAGE_LEVELS = (0.5, 0.68, 0.9, 0.95, 0.99)
LOG_2PI = float(np.log(2.0 * np.pi))


def _dims(joints: tuple[int, ...]) -> np.ndarray:
    return (np.asarray(joints)[:, None] * JOINT_DIM + np.arange(JOINT_DIM)).ravel()


def joint_blocks(cov: np.ndarray) -> np.ndarray:
    """The 3x3 diagonal blocks ``(N, 21, 3, 3)`` of a joint-major ``cov (N, 63, 63)``."""
    cov = np.asarray(cov, dtype=np.float64)
    n = cov.shape[0]
    split = cov.reshape(n, NUM_JOINTS, JOINT_DIM, NUM_JOINTS, JOINT_DIM)
    j = np.arange(NUM_JOINTS)
    return split[:, j, :, j, :].transpose(1, 0, 2, 3)


def root_relative_covariance(cov: np.ndarray) -> np.ndarray:
    """``A C A^T (N, 63, 63)`` for joint-major ``cov (N, 63, 63)``, ``A`` subtracting the wrist
    from every joint: entry by entry ``(C_ab - C_xb) - (C_ay - C_xy)`` with ``x``, ``y`` the
    wrist coordinates of ``a``'s and ``b``'s axes. The wrist's cross terms are exactly zero;
    its own block keeps ``C_00`` (so that it stays invertible; set it to zero for the exact
    ``A C A^T``)."""
    return _root_relative_cov(np.ascontiguousarray(cov, dtype=np.float64))


@kernel(parallel=True)
def _root_relative_cov(cov):
    """:func:`root_relative_covariance` in one pass per hand."""
    n, d, _ = cov.shape
    out = np.empty_like(cov)
    for s in numba.prange(n):
        c = cov[s]
        for a in range(d):
            x = a % JOINT_DIM
            for b in range(d):
                y = b % JOINT_DIM
                out[s, a, b] = (c[a, b] - c[x, b]) - (c[a, y] - c[x, y])
        for x in range(JOINT_DIM):
            for y in range(JOINT_DIM):
                out[s, x, y] = c[x, y]
    return out


def _select(joints: tuple[int, ...]) -> slice | np.ndarray:
    """The joint-major coordinates of ``joints``: a slice when they are consecutive (a view)."""
    dims = _dims(joints)
    if np.array_equal(dims, np.arange(dims[0], dims[-1] + 1)):
        return slice(int(dims[0]), int(dims[-1]) + 1)
    return dims


def _full_terms(residual: np.ndarray, cov: np.ndarray, joints: tuple[int, ...]):
    dims = _select(joints)
    r = np.asarray(residual, dtype=np.float64).reshape(len(residual), -1)[:, dims]
    c = np.asarray(cov, dtype=np.float64)
    c = c[:, dims, dims] if isinstance(dims, slice) else c[:, dims][:, :, dims]
    m2, logdet = _cholesky_terms(c, np.ascontiguousarray(r))
    failed = np.flatnonzero(np.isnan(logdet))
    if len(failed):
        raise np.linalg.LinAlgError(f"covariance of hand {failed[0]} is not positive definite")
    return m2, logdet, r.shape[1]


@kernel(parallel=True)
def _cholesky_terms(cov, residual):
    """``r^T C^-1 r`` and ``log det C`` per hand for ``cov (N, d, d)``, ``residual (N, d)``,
    through the Cholesky factor ``C = L L^T`` (``z = L^-1 r``, ``log det C = 2 sum log L_ii``),
    one hand at a time in a small buffer. ``log det`` is NaN where ``C`` is not positive
    definite. Dot products run in four partial sums (independent additions)."""
    n, d = residual.shape
    m2, logdet = np.empty(n), np.empty(n)
    for s in numba.prange(n):
        c, low, z = cov[s], np.zeros((d, d)), np.empty(d)
        total, log_diag = 0.0, 0.0
        for i in range(d):
            for j in range(i + 1):
                value = c[i, j] - _dot(low[i], low[j], j)
                if i > j:
                    low[i, j] = value / low[j, j]
                elif value > 0:
                    low[i, i] = np.sqrt(value)
                else:
                    log_diag = np.nan
                    break
            if np.isnan(log_diag):
                break
            z[i] = (residual[s, i] - _dot(low[i], z, i)) / low[i, i]
            total += z[i] * z[i]
            log_diag += np.log(low[i, i])
        m2[s], logdet[s] = total, 2.0 * log_diag
    return m2, logdet


@kernel(inline="always")
def _dot(a, b, k):
    """``sum(a[:k] * b[:k])`` in four interleaved partial sums (inlined: a call per dot
    product with array views costs three times the arithmetic)."""
    s0 = s1 = s2 = s3 = 0.0
    j = 0
    while j + 4 <= k:
        s0 += a[j] * b[j]
        s1 += a[j + 1] * b[j + 1]
        s2 += a[j + 2] * b[j + 2]
        s3 += a[j + 3] * b[j + 3]
        j += 4
    while j < k:
        s0 += a[j] * b[j]
        j += 1
    return (s0 + s1) + (s2 + s3)


def _block_terms(residual: np.ndarray, joint_cov: np.ndarray, joints: tuple[int, ...]):
    r = np.asarray(residual, dtype=np.float64)[:, list(joints)]
    c = np.asarray(joint_cov, dtype=np.float64)[:, list(joints)]
    chol = np.linalg.cholesky(c)
    z = np.linalg.solve(chol, r[..., None])[..., 0]
    logdet = 2.0 * np.log(np.diagonal(chol, axis1=-2, axis2=-1)).sum(axis=(-2, -1))
    return (z * z).sum(axis=(-2, -1)), logdet, len(joints) * JOINT_DIM


def _terms(residual, cov, joint_cov, joints):
    if (cov is None) == (joint_cov is None):
        raise ValueError("give exactly one of cov (N, 63, 63) and joint_cov (N, 21, 3, 3)")
    if cov is not None:
        return _full_terms(residual, cov, joints)
    return _block_terms(residual, joint_cov, joints)


def gaussian_nll(
    residual: np.ndarray,
    cov: np.ndarray | None = None,
    joint_cov: np.ndarray | None = None,
    joints: tuple[int, ...] = tuple(range(NUM_JOINTS)),
) -> np.ndarray:
    """Negative log-likelihood per hand, ``(N,)`` nats: ``0.5 (r^T C^-1 r + log det C +
    d log 2 pi)`` with ``d = 3 len(joints)``, from the full covariance or its blocks."""
    m2, logdet, d = _terms(residual, cov, joint_cov, joints)
    return 0.5 * (m2 + logdet + d * LOG_2PI)


def joint_mahalanobis_sq(residual: np.ndarray, joint_cov: np.ndarray) -> np.ndarray:
    """Per-joint squared Mahalanobis distance ``(N, 21)``: ``r_j^T C_jj^-1 r_j`` (3-D marginals)."""
    r = np.asarray(residual, dtype=np.float64)
    chol = np.linalg.cholesky(np.asarray(joint_cov, dtype=np.float64))
    z = np.linalg.solve(chol, r[..., None])[..., 0]
    return (z * z).sum(axis=-1)


def coverage(
    joint_m2: np.ndarray,
    levels: tuple[float, ...] = COVERAGE_LEVELS,
    joints: tuple[int, ...] = tuple(range(NUM_JOINTS)),
) -> dict[float, float]:
    """Observed coverage of each nominal level: the fraction of (hand, joint) pairs, over
    ``joints``, whose squared Mahalanobis distance is ``<= chi2(3).ppf(level)``."""
    m2 = np.asarray(joint_m2, dtype=np.float64)[:, list(joints)]
    return {level: float((m2 <= stats.chi2.ppf(level, JOINT_DIM)).mean()) for level in levels}


def calibration_error(observed: dict[float, float]) -> float:
    """Mean over levels of ``|observed - nominal|``."""
    return float(np.mean([abs(value - level) for level, value in observed.items()]))


def fit_scale(
    residual: np.ndarray,
    cov: np.ndarray | None = None,
    joint_cov: np.ndarray | None = None,
    joints: tuple[int, ...] = tuple(range(NUM_JOINTS)),
) -> float:
    """Maximum-likelihood ``c`` for the covariances ``c C``: ``c = mean(r^T C^-1 r) / d``.

    The NLL of ``c C`` is ``0.5 sum_i (d log c + m_i^2 / c) + const``, minimal at that ``c``.
    """
    m2, _, d = _terms(residual, cov, joint_cov, joints)
    return float(m2.mean() / d)


def fit_joint_scales(
    residual: np.ndarray, joint_cov: np.ndarray, joints: tuple[int, ...], fallback: float
) -> np.ndarray:
    """ML scale per joint ``(21,)`` for each joint's 3-D marginal: ``c_j = mean_i(m_ij^2) / 3``.

    Joints not in ``joints`` (e.g. the root-aligned wrist, whose residual is zero) get
    ``fallback``.
    """
    m2 = joint_mahalanobis_sq(residual, joint_cov)
    scales = np.full(NUM_JOINTS, float(fallback))
    scales[list(joints)] = m2[:, list(joints)].mean(axis=0) / JOINT_DIM
    return scales


def apply_scale(covariance: np.ndarray, scale: float | np.ndarray) -> np.ndarray:
    """Scale ``(N, 63, 63)`` or ``(N, 21, 3, 3)`` covariances by a scalar or per joint ``(21,)``.

    Per joint, a full covariance becomes ``D C D`` with ``D = diag(sqrt(c_j))`` repeated over
    each joint's 3 coordinates: joint ``j``'s block is multiplied by exactly ``c_j``.
    """
    covariance = np.asarray(covariance, dtype=np.float64)
    scale = np.asarray(scale, dtype=np.float64)
    if scale.ndim == 0:
        return covariance * scale
    if covariance.ndim == 4:
        return covariance * scale[None, :, None, None]
    root = np.repeat(np.sqrt(scale), JOINT_DIM)
    return covariance * root[None, :, None] * root[None, None, :]
