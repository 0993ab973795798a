"""Uncertainty of the mesh: coverage, calibration, the whole mesh's NLL and the paper's
sparsification metrics on MANO's 778 vertices, as on the joints.

Convention:
    Vertices are scored relative to the wrist joint, as the joints are (``alignment="root"``):
    ``residual_m (N, 778, 3)`` is ``(v_pred - wrist_pred) - (v_gt - wrist_gt)`` (m). The
    predicted Gaussian over the wrist-relative vertices is given by its per-vertex 3x3 blocks
    ``vertex_cov_m2 (N, 778, 3, 3)`` and, where the head keeps it, by its low-rank factor
    ``factor_m (N, 2334, R)`` (vertex-major ``x, y, z`` rows) beside an isotropic noise
    ``noise_m2 (N,)``: ``Sigma = F F^T + s^2 I`` (:meth:`~handuq.uncertainty.heads.
    mano_tangent.ManoTangentGaussian.vertex_gaussian`). Everything runs in float64.
"""

from __future__ import annotations

import numpy as np

from handuq.evaluation.calibration import (
    COVERAGE_LEVELS,
    LOG_2PI,
    calibration_error,
    coverage,
    joint_mahalanobis_sq,
)
from handuq.evaluation.pose import M_TO_MM
from handuq.evaluation.uncertainty import pearson_within_joint, uncertainty_metrics
from handuq.topology import JOINT_DIM, NUM_VERTICES, ROOT_JOINT

__all__ = ["mesh_nll", "vertex_blocks", "vertex_metrics", "vertex_residual_m"]


def vertex_residual_m(
    gt_vertices_m: np.ndarray,
    gt_joints_m: np.ndarray,
    pred_vertices_m: np.ndarray,
    pred_joints_m: np.ndarray,
) -> np.ndarray:
    """``(N, 778, 3)``: wrist-relative prediction minus wrist-relative truth (m)."""
    pred = (
        np.asarray(pred_vertices_m, np.float64)
        - np.asarray(pred_joints_m, np.float64)[:, ROOT_JOINT : ROOT_JOINT + 1]
    )
    gt = (
        np.asarray(gt_vertices_m, np.float64)
        - np.asarray(gt_joints_m, np.float64)[:, ROOT_JOINT : ROOT_JOINT + 1]
    )
    return pred - gt


def vertex_blocks(factor_m: np.ndarray, noise_m2: np.ndarray) -> np.ndarray:
    """The ``(N, V, 3, 3)`` diagonal blocks of ``F F^T + s^2 I`` for ``factor_m (N, 3 V, R)``
    and ``noise_m2 (N,)``."""
    factor = np.asarray(factor_m, np.float64)
    n, rows, rank = factor.shape
    per_vertex = factor.reshape(n, rows // JOINT_DIM, JOINT_DIM, rank)
    blocks = per_vertex @ np.swapaxes(per_vertex, -1, -2)
    return blocks + np.asarray(noise_m2, np.float64)[:, None, None, None] * np.eye(JOINT_DIM)


def mesh_nll(residual_m: np.ndarray, factor_m: np.ndarray, noise_m2: np.ndarray) -> np.ndarray:
    """``(N,)`` nats: ``-log N(r; 0, F F^T + s^2 I)`` of the whole mesh's ``residual_m (N, V,
    3)``, by Woodbury: with ``C = I + F^T F / s^2 = L L^T``, ``r^T Sigma^-1 r = (||r||^2 -
    ||L^-1 F^T r||^2 / s^2) / s^2`` and ``log det Sigma = 3 V log s^2 + 2 sum log diag L``."""
    r = np.asarray(residual_m, np.float64).reshape(len(residual_m), -1)
    factor = np.asarray(factor_m, np.float64)
    noise = np.asarray(noise_m2, np.float64)
    d, rank = r.shape[1], factor.shape[-1]
    capacitance = np.eye(rank) + np.swapaxes(factor, -1, -2) @ factor / noise[:, None, None]
    chol = np.linalg.cholesky(capacitance)
    projected = np.linalg.solve(chol, (np.swapaxes(factor, -1, -2) @ r[..., None]))[..., 0]
    maha = ((r * r).sum(-1) - (projected * projected).sum(-1) / noise) / noise
    log_det = d * np.log(noise) + 2.0 * np.log(np.diagonal(chol, axis1=-2, axis2=-1)).sum(-1)
    return 0.5 * (maha + log_det + d * LOG_2PI)


def vertex_metrics(
    residual_m: np.ndarray,
    vertex_cov_m2: np.ndarray,
    factor_m: np.ndarray | None = None,
    noise_m2: np.ndarray | None = None,
    levels: tuple[float, ...] = COVERAGE_LEVELS,
    seed: int = 0,
) -> dict[str, object]:
    """The ``vertices`` block of ``metrics.json``: ``mpvpe_mm`` (wrist-relative), per-vertex
    ellipsoid ``coverage`` at ``levels`` and its ``calibration_error``, the paper's ``ausc``,
    ``ause``, ``pearson``, ``spearman`` and ``pearson_within_vertex`` on the 778 vertices
    (error against the trace of each block, all vertices pooled), and with the factor,
    ``nll_mesh`` (mean over hands, nats, :func:`mesh_nll`)."""
    residual = np.asarray(residual_m, np.float64)
    if residual.ndim != 3 or residual.shape[1:] != (NUM_VERTICES, JOINT_DIM):
        raise ValueError(f"residual_m: expected (N, {NUM_VERTICES}, 3), got {residual.shape}")
    blocks = np.asarray(vertex_cov_m2, np.float64)
    m2 = joint_mahalanobis_sq(residual, blocks)
    observed = coverage(m2, levels, joints=tuple(range(NUM_VERTICES)))
    error_mm = np.linalg.norm(residual, axis=-1) * M_TO_MM
    trace = np.trace(blocks, axis1=-2, axis2=-1)
    sorting = uncertainty_metrics(error_mm, trace, seed)["metrics"]
    block: dict[str, object] = {
        "mpvpe_mm": float(error_mm.mean()),
        "coverage": {f"{level:g}": value for level, value in observed.items()},
        "calibration_error": calibration_error(observed),
        "ausc": sorting["ausc"],
        "ause": sorting["ause"],
        "pearson": sorting["pearson"],
        "spearman": sorting["spearman"],
        "pearson_within_vertex": pearson_within_joint(
            error_mm, trace, columns=tuple(range(NUM_VERTICES))
        ),
    }
    if factor_m is not None and noise_m2 is not None:
        block["nll_mesh"] = float(mesh_nll(residual, factor_m, noise_m2).mean())
    return block
