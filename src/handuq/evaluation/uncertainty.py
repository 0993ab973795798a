"""The paper's uncertainty protocol: sparsification curves, AUSC, AUSE, Pearson and Spearman.

Beyond the paper, :func:`pearson_within_joint` takes the per-joint levels out of Pearson's
rho: pooled over joints, a model whose uncertainty depends only on the joint (fingertips
more uncertain than knuckles, as their errors are larger) already scores a high rho.

Convention:
    ``error_mm (N, 21)`` is the per-joint Euclidean error in millimetres after the chosen
    alignment (:func:`joint_errors_mm`); ``uncertainty (N, 21)`` is one non-negative number per
    joint in any unit (the trace of the joint's 3x3 covariance block, for a Gaussian). Joints
    are pooled joint-major, as the release does: all samples' joint 0, then joint 1, ...; a
    stable sort keeps that order among equal uncertainties.
"""

from __future__ import annotations

import numpy as np
from scipy import stats
from scipy.integrate import simpson

from handuq.evaluation.align import align
from handuq.evaluation.pose import M_TO_MM, point_errors
from handuq.topology import NUM_JOINTS, ROOT_JOINT

__all__ = [
    "CORRELATION_JOINTS",
    "SPARSIFICATION_PERCENT",
    "area_under",
    "joint_errors_mm",
    "keep_counts",
    "pearson",
    "pearson_within_joint",
    "pool",
    "random_curve",
    "sparsification_curve",
    "spearman",
    "uncertainty_metrics",
]

SPARSIFICATION_PERCENT = np.arange(2, 101, 2, dtype=np.float64)  # x = 2, 4, ..., 100
# Pearson's rho leaves out the wrist: its root-aligned error is zero by construction.
CORRELATION_JOINTS = tuple(j for j in range(NUM_JOINTS) if j != ROOT_JOINT)


def joint_errors_mm(gt_joints_m: np.ndarray, pred_joints_m: np.ndarray, alignment: str = "root"):
    """Per-joint error ``(N, 21)``, mm, after ``alignment`` (``root``, ``none``, ``procrustes``)."""
    gt, pred = align(gt_joints_m, pred_joints_m, alignment)
    return point_errors(gt, pred) * M_TO_MM


def pool(values: np.ndarray, joints: tuple[int, ...] | None = None) -> np.ndarray:
    """``values (N, J)`` flattened joint-major (``values[:, joints].T.ravel()``)."""
    values = np.asarray(values, dtype=np.float64)
    if joints is not None:
        values = values[:, list(joints)]
    return values.T.ravel()


def keep_counts(n: int) -> np.ndarray:
    """How many pooled joints each sparsification step keeps: ``int(n * (x / 100))``.

    Evaluated in double precision exactly as written (the release's rule; it is not always the
    exact floor, e.g. ``n = 83160, x = 70`` gives 58211).
    """
    return np.array([int(n * (x / 100)) for x in range(2, 101, 2)], dtype=np.int64)


def _curve_from_order(sorted_error: np.ndarray) -> np.ndarray:
    keep = keep_counts(len(sorted_error))
    partial = np.concatenate([[0.0], np.cumsum(sorted_error)])
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(keep > 0, partial[keep] / np.maximum(keep, 1), np.nan)


def sparsification_curve(error: np.ndarray, uncertainty: np.ndarray) -> np.ndarray:
    """Mean error of the ``k`` least uncertain of the pooled ``error (M,)``, for each step:
    ``(50,)``. NaN where ``k = 0`` (fewer than 50 values). The oracle is
    ``sparsification_curve(error, error)``."""
    error = np.asarray(error, dtype=np.float64)
    order = np.argsort(np.asarray(uncertainty, dtype=np.float64), kind="stable")
    return _curve_from_order(error[order])


def random_curve(error: np.ndarray, seed: int = 0) -> np.ndarray:
    """Sparsification curve for a uniformly random order (``numpy.random.default_rng(seed)``)."""
    error = np.asarray(error, dtype=np.float64)
    return _curve_from_order(error[np.random.default_rng(seed).permutation(len(error))])


def area_under(curve: np.ndarray) -> float:
    """Simpson's rule over x = 2..100 (percent), ``scipy.integrate.simpson`` (SciPy >= 1.11:
    the odd last interval closed with Cartwright's correction). Units: curve unit x percent."""
    return float(simpson(np.asarray(curve, dtype=np.float64), x=SPARSIFICATION_PERCENT))


def pearson(error: np.ndarray, uncertainty: np.ndarray) -> float:
    """Pearson's rho between pooled ``error (N, 21)`` and ``uncertainty (N, 21)``, joints 1-20
    (NaN when either is constant)."""
    x, y = pool(error, CORRELATION_JOINTS), pool(uncertainty, CORRELATION_JOINTS)
    if np.ptp(x) == 0 or np.ptp(y) == 0:
        return float("nan")  # undefined for a constant input
    return float(stats.pearsonr(x, y).statistic)


def pearson_within_joint(
    error: np.ndarray, uncertainty: np.ndarray, columns: tuple[int, ...] = CORRELATION_JOINTS
) -> float:
    """Mean over joints 1-20 (``columns``) of Pearson's rho across the samples of ``error (N,
    21)`` and ``uncertainty (N, 21)`` at that joint (ours). Joints where either input is
    constant are left out; NaN when every joint is (a per-joint constant uncertainty, for
    one)."""
    e = np.asarray(error, dtype=np.float64)[:, list(columns)]
    u = np.asarray(uncertainty, dtype=np.float64)[:, list(columns)]
    defined = (np.ptp(e, axis=0) > 0) & (np.ptp(u, axis=0) > 0)
    if not defined.any():
        return float("nan")
    e, u = e[:, defined] - e[:, defined].mean(0), u[:, defined] - u[:, defined].mean(0)
    rho = (e * u).sum(0) / np.sqrt((e * e).sum(0) * (u * u).sum(0))
    return float(rho.mean())


def spearman(error: np.ndarray, uncertainty: np.ndarray) -> float:
    """Spearman's rho (Pearson's on average ranks) over the same pooled joints 1-20."""
    x, y = pool(error, CORRELATION_JOINTS), pool(uncertainty, CORRELATION_JOINTS)
    if np.ptp(x) == 0 or np.ptp(y) == 0:
        return float("nan")  # undefined for a constant input
    return float(stats.spearmanr(x, y).statistic)


def uncertainty_metrics(
    error_mm: np.ndarray, uncertainty: np.ndarray, seed: int = 0
) -> dict[str, object]:
    """``ausc``, ``ause``, ``pearson``, ``spearman``, ``pearson_within_joint`` and the curves
    (``sparsification``, ``oracle``, ``random`` over ``percent``) for ``error_mm (N, 21)``,
    ``uncertainty (N, 21)``.

    All 21 joints are pooled for the curves; AUSE is Simpson's rule on ``curve - oracle``.
    """
    e, u = pool(error_mm), pool(uncertainty)
    curve = sparsification_curve(e, u)
    oracle = sparsification_curve(e, e)
    metrics = {
        "ausc": area_under(curve),
        "ause": area_under(curve - oracle),
        "pearson": pearson(error_mm, uncertainty),
        "spearman": spearman(error_mm, uncertainty),
        "pearson_within_joint": pearson_within_joint(error_mm, uncertainty),
    }
    curves = {
        "percent": SPARSIFICATION_PERCENT,
        "sparsification": curve,
        "oracle": oracle,
        "random": random_curve(e, seed),
    }
    return {"metrics": metrics, "curves": curves}
