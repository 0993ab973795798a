"""``evaluate(...)``: every metric of ``metrics.json`` for one method, from arrays.

``metrics.json`` keys (where the inputs allow them): ``n_samples, mpjpe_mm, pa_mpjpe_mm,
pa_mpvpe_mm, auc_j, auc_v, f_at_5mm, f_at_15mm, ausc, ause, pearson, spearman, nll, coverage
(nominal level -> observed), calibration_error, correlation, ci``; HO3D adds
``sc_tr_mpjpe_mm``, and a requested recalibration adds ``recalibration``. Scalar uncertainties
give only the sorting metrics (``ausc`` to ``spearman``); NLL, coverage and the
cross-joint metrics of ``correlation`` (:mod:`handuq.evaluation.correlation`) need a
distribution.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from scipy import stats

from handuq.evaluation.align import ALIGNMENTS, align
from handuq.evaluation.bootstrap import bootstrap_counts, bootstrap_intervals
from handuq.evaluation.calibration import (
    COVERAGE_LEVELS,
    apply_scale,
    calibration_error,
    coverage,
    fit_joint_scales,
    fit_scale,
    gaussian_nll,
    joint_blocks,
    joint_mahalanobis_sq,
    root_relative_covariance,
)
from handuq.evaluation.correlation import block_diagonal, correlation_metrics
from handuq.evaluation.io import DATASETS, PredictedUncertainty, VertexUncertainty
from handuq.evaluation.pose import M_TO_MM, pose_metrics
from handuq.evaluation.uncertainty import (
    CORRELATION_JOINTS,
    joint_errors_mm,
    uncertainty_metrics,
)
from handuq.evaluation.vertices import vertex_metrics, vertex_residual_m
from handuq.topology import JOINT_DIM, NUM_JOINTS, OUT_DIM

__all__ = [
    "MethodResult",
    "VertexUncertainty",
    "as_uncertainty",
    "calibration_joints",
    "evaluate",
    "evaluate_method",
]

CALIBRATION_CURVE_LEVELS = np.linspace(0.01, 0.99, 99)


@dataclass
class MethodResult:
    """``metrics``: the ``metrics.json`` dict; ``curves``: arrays for the figures."""

    metrics: dict[str, object]
    curves: dict[str, np.ndarray] = field(default_factory=dict)


def as_uncertainty(values: PredictedUncertainty | np.ndarray) -> PredictedUncertainty:
    """Wrap an array by its shape: ``(N, 21)`` scalars, ``(N, 21, 3, 3)`` joint blocks, or
    ``(N, 63, 63)`` full covariances (m^2)."""
    if isinstance(values, PredictedUncertainty):
        return values
    values = np.asarray(values, dtype=np.float64)
    if values.ndim == 2 and values.shape[1] == NUM_JOINTS:
        return PredictedUncertainty(scalar=values)
    if values.shape[1:] == (NUM_JOINTS, JOINT_DIM, JOINT_DIM):
        return PredictedUncertainty(np.trace(values, axis1=-2, axis2=-1), joint_cov=values)
    if values.shape[1:] == (OUT_DIM, OUT_DIM):
        blocks = joint_blocks(values)
        return PredictedUncertainty(np.trace(blocks, axis1=-2, axis2=-1), blocks, values)
    raise ValueError(
        f"uncertainty must be (N, 21), (N, 21, 3, 3) or (N, 63, 63), got {values.shape}"
    )


def root_relative(u: PredictedUncertainty) -> PredictedUncertainty:
    """The covariance of root-relative residuals ``r_j - r_0`` implied by ``u``.

    With the full covariance: ``A C A^T`` with ``A`` subtracting joint 0 from every joint,
    i.e. ``C'_jk = C_jk - C_j0 - C_0k + C_00``. With joint blocks only, the cross terms are
    unknown and taken as zero: ``C'_jj = C_jj + C_00``. The wrist's own residual is zero by
    construction and is never scored (:func:`calibration_joints`); its block keeps ``C_00``
    so that every block stays invertible. The scalar uncertainty (the paper's trace of the
    predicted block) is kept as it is for the sorting metrics.
    """
    if u.cov is not None:
        rel = root_relative_covariance(u.cov)
        return PredictedUncertainty(u.scalar, joint_blocks(rel), rel)
    blocks = u.joint_cov + u.joint_cov[:, :1]
    blocks[:, 0] = u.joint_cov[:, 0]
    return PredictedUncertainty(u.scalar, blocks, None)


def calibration_joints(alignment: str) -> tuple[int, ...]:
    """Joints scored by NLL and coverage: 1-20 when root-aligned (the wrist's residual is then
    zero by construction), all 21 otherwise."""
    return CORRELATION_JOINTS if alignment == "root" else tuple(range(NUM_JOINTS))


def _level_key(level: float) -> str:
    return f"{level:g}"


def _subset(u: PredictedUncertainty, index: np.ndarray, scale=None) -> PredictedUncertainty:
    """Rows ``index`` of ``u``, covariances optionally scaled (scalar or per joint)."""
    joint_cov = u.joint_cov[index]
    cov = None if u.cov is None else u.cov[index]
    scalar = u.scalar[index]
    if scale is not None:
        joint_cov = apply_scale(joint_cov, scale)
        cov = None if cov is None else apply_scale(cov, scale)
        scalar = scalar * np.asarray(scale, dtype=np.float64)
    return PredictedUncertainty(scalar, joint_cov, cov)


def _calibration(residual_m: np.ndarray, u: PredictedUncertainty, joints, levels):
    """NLL per hand (nats, coordinates in mm), per-joint squared Mahalanobis distances (unit
    free), observed coverage. Computed in metres: a density in mm is the density in m divided
    by ``1000^d``, so the NLL gains ``d log 1000``."""
    if u.cov is not None:
        nll = gaussian_nll(residual_m, cov=u.cov, joints=joints)
    else:
        nll = gaussian_nll(residual_m, joint_cov=u.joint_cov, joints=joints)
    nll = nll + JOINT_DIM * len(joints) * np.log(M_TO_MM)
    m2 = joint_mahalanobis_sq(residual_m, u.joint_cov)
    observed = coverage(m2, levels, joints)
    return nll, m2, observed


def _sorting_and_calibration(error_mm, residual_m, u, joints, levels, seed):
    block = uncertainty_metrics(error_mm, u.scalar, seed)["metrics"]
    nll, _, observed = _calibration(residual_m, u, joints, levels)
    block.update(
        nll=float(nll.mean()),
        coverage={_level_key(k): v for k, v in observed.items()},
        calibration_error=calibration_error(observed),
    )
    return block


def _recalibration(error_mm, residual_m, u, joints, levels, fraction, seed):
    n = len(error_mm)
    order = np.random.default_rng(seed).permutation(n)
    n_cal = int(round(n * fraction))
    if not 0 < n_cal < n:
        raise ValueError(f"recalibration fraction {fraction} leaves an empty split of {n} hands")
    cal, test = np.sort(order[:n_cal]), np.sort(order[n_cal:])
    cal_cov = u.cov[cal] if u.cov is not None else None
    cal_blocks = None if cal_cov is not None else u.joint_cov[cal]
    scale = fit_scale(residual_m[cal], cov=cal_cov, joint_cov=cal_blocks, joints=joints)
    joint_scale = fit_joint_scales(residual_m[cal], u.joint_cov[cal], joints, scale)
    args = (error_mm[test], residual_m[test])
    return {
        "fraction": fraction,
        "seed": seed,
        "n_calibration": int(n_cal),
        "n_test": int(n - n_cal),
        "scale": scale,
        "joint_scales": joint_scale.tolist(),
        "before": _sorting_and_calibration(*args, _subset(u, test), joints, levels, seed),
        "after_global": _sorting_and_calibration(
            *args, _subset(u, test, scale), joints, levels, seed
        ),
        "after_per_joint": _sorting_and_calibration(
            *args, _subset(u, test, joint_scale), joints, levels, seed
        ),
    }


def evaluate_method(
    gt_joints_m: np.ndarray,
    gt_vertices_m: np.ndarray | None,
    pred_joints_m: np.ndarray,
    pred_vertices_m: np.ndarray | None,
    uncertainty: PredictedUncertainty | np.ndarray | None = None,
    *,
    dataset: str = "freihand",
    alignment: str = "root",
    bootstrap: int = 200,
    seed: int = 0,
    levels: tuple[float, ...] = COVERAGE_LEVELS,
    recalibrate_fraction: float | None = None,
    maps: dict[str, np.ndarray] | None = None,
    vertex_uncertainty: VertexUncertainty | None = None,
) -> MethodResult:
    """All metrics of one method (see the module docstring) and the curves for the figures.

    Inputs in metres, handuq's convention (OpenPose order, OpenCV frame): joints ``(N, 21, 3)``,
    vertices ``(N, 778, 3)`` (``None`` skips the mesh metrics), ``uncertainty`` scalars,
    joint blocks or full covariances (see :func:`as_uncertainty`). ``alignment`` is the
    per-joint error frame of the uncertainty metrics. ``bootstrap`` replicates (0: no ``ci``)
    and the random sparsification curve use ``seed``; so does the calibration/test split of
    ``recalibrate_fraction`` (the share of hands used to fit the covariance scale), and so do
    the bone-length samples of ``correlation``. ``maps``: the user's own linear maps
    ``{name: (Q, g, 63)}``, evaluated in ``correlation["derived"]`` beside the built-in ones
    (always in the root-relative frame, whatever ``alignment``). ``vertex_uncertainty``: the
    wrist-relative vertex Gaussian of a head that has one (default: ``uncertainty.vertices``
    of a file that holds one); it adds the ``vertices`` block
    (:func:`~handuq.evaluation.vertices.vertex_metrics`; needs the vertices).
    """
    if dataset not in DATASETS:
        raise ValueError(f"dataset must be one of {DATASETS}, got {dataset!r}")
    if alignment not in ALIGNMENTS:
        raise ValueError(f"alignment must be one of {ALIGNMENTS}, got {alignment!r}")
    pose = pose_metrics(
        gt_joints_m, pred_joints_m, gt_vertices_m, pred_vertices_m, dataset == "ho3d"
    )
    metrics: dict[str, object] = {"n_samples": int(len(gt_joints_m)), **pose["metrics"]}
    curves: dict[str, np.ndarray] = dict(pose["curves"])
    if uncertainty is None:
        return MethodResult(metrics, curves)
    u = as_uncertainty(uncertainty)
    if vertex_uncertainty is None:
        vertex_uncertainty = u.vertices
    error_mm = joint_errors_mm(gt_joints_m, pred_joints_m, alignment)
    sorting = uncertainty_metrics(error_mm, u.scalar, seed)
    metrics.update(sorting["metrics"])
    curves.update(sorting["curves"], error_mm=error_mm, uncertainty=u.scalar)
    counts = bootstrap_counts(len(error_mm), bootstrap, seed) if bootstrap > 0 else None
    nll = covered = None
    if u.has_distribution:
        full = u.cov is not None
        metrics["correlation"] = correlation_metrics(
            gt_joints_m, pred_joints_m, u.cov if full else block_diagonal(u.joint_cov),
            cross_covariance=full, maps=maps, levels=levels, counts=counts, seed=seed,
        )  # fmt: skip
        joints = calibration_joints(alignment)
        gt, pred = align(gt_joints_m, pred_joints_m, alignment)
        residual_m = pred - gt
        if alignment == "root":
            u = root_relative(u)
        nll, m2, observed = _calibration(residual_m, u, joints, levels)
        metrics.update(
            nll=float(nll.mean()),
            coverage={_level_key(k): v for k, v in observed.items()},
            calibration_error=calibration_error(observed),
        )
        thresholds = stats.chi2.ppf(CALIBRATION_CURVE_LEVELS, JOINT_DIM)
        pooled = m2[:, list(joints)].ravel()
        curves["calibration_nominal"] = CALIBRATION_CURVE_LEVELS
        curves["calibration_observed"] = (pooled[:, None] <= thresholds[None, :]).mean(axis=0)
        covered = {
            level: m2[:, list(joints)] <= stats.chi2.ppf(level, JOINT_DIM) for level in levels
        }
        if recalibrate_fraction is not None:
            metrics["recalibration"] = _recalibration(
                error_mm, residual_m, u, joints, levels, recalibrate_fraction, seed
            )
    if vertex_uncertainty is not None and gt_vertices_m is not None:
        residual = vertex_residual_m(gt_vertices_m, gt_joints_m, pred_vertices_m, pred_joints_m)
        metrics["vertices"] = vertex_metrics(
            residual, vertex_uncertainty.cov_m2, vertex_uncertainty.factor_m,
            vertex_uncertainty.noise_m2, levels, seed,
        )  # fmt: skip
    if counts is not None:
        ci = bootstrap_intervals(counts, error_mm, u.scalar, nll, covered)
        if "coverage" in ci:
            ci["coverage"] = {_level_key(k): v for k, v in ci["coverage"].items()}
        metrics["ci"] = ci
    return MethodResult(metrics, curves)


def evaluate(
    gt_joints_m: np.ndarray,
    gt_vertices_m: np.ndarray | None,
    pred_joints_m: np.ndarray,
    pred_vertices_m: np.ndarray | None,
    uncertainty: PredictedUncertainty | np.ndarray | None = None,
    **options: object,
) -> dict[str, object]:
    """The ``metrics.json`` dict of one method; ``options`` as :func:`evaluate_method`."""
    return evaluate_method(
        gt_joints_m, gt_vertices_m, pred_joints_m, pred_vertices_m, uncertainty, **options
    ).metrics
