"""Pose metrics by the FreiHAND protocol: MPJPE, PA-MPJPE/MPVPE, AUC of the PCK curve, F-scores.

Convention:
    Inputs are metres, ``joints (N, 21, 3)`` and ``vertices (N, 778, 3)``; errors are returned
    in the unit named by the function (``_m`` or ``_mm``). Points are "per-point then mean":
    a mean over points of each point's mean over samples, as the official ``EvalUtil`` does.
"""

from __future__ import annotations

import numba
import numpy as np

from handuq.compiled import kernel
from handuq.evaluation.align import procrustes_align, root_align, scale_translation_align
from handuq.evaluation.nearest import coverage_masks

__all__ = [
    "F_THRESHOLDS_M",
    "PCK_THRESHOLDS_M",
    "auc",
    "auc_from_pck",
    "f_scores",
    "mean_point_error",
    "pck_curves",
    "point_errors",
    "pose_metrics",
]

M_TO_MM = 1000.0
PCK_THRESHOLDS_M = np.linspace(0.0, 0.05, 100)  # 0 to 50 mm inclusive, as the official code
F_THRESHOLDS_M = (0.005, 0.015)


def point_errors(gt: np.ndarray, pred: np.ndarray) -> np.ndarray:
    """Euclidean distance per point, ``(..., P)`` for ``(..., P, 3)`` inputs (broadcast), in the
    inputs' unit: ``sqrt((dx*dx + dy*dy) + dz*dz)`` in float64."""
    gt, pred = np.broadcast_arrays(np.asarray(gt, np.float64), np.asarray(pred, np.float64))
    if pred.shape[-1:] != (3,):
        raise ValueError(f"points must be (..., 3), got {pred.shape}")
    flat = [np.ascontiguousarray(a).reshape(-1, 3) for a in (pred, gt)]
    return _distances(*flat).reshape(pred.shape[:-1])


@kernel(parallel=True)
def _distances(a, b):
    """Row-wise distance ``(M,)`` of ``a (M, 3)`` and ``b (M, 3)``, in one pass."""
    out = np.empty(a.shape[0])
    for i in numba.prange(a.shape[0]):
        dx, dy, dz = a[i, 0] - b[i, 0], a[i, 1] - b[i, 1], a[i, 2] - b[i, 2]
        out[i] = np.sqrt(dx * dx + dy * dy + dz * dz)
    return out


def mean_point_error(errors: np.ndarray) -> float:
    """Mean over points of the per-point mean over samples, ``errors (N, P)``."""
    return float(np.asarray(errors, dtype=np.float64).mean(axis=0).mean())


def pck_curves(errors: np.ndarray, thresholds: np.ndarray = PCK_THRESHOLDS_M) -> np.ndarray:
    """Fraction of samples with ``error <= threshold``, per point: ``(P, T)``.

    ``thresholds`` must be ascending. Counting goes through the index of the first threshold
    at or above each error, so every comparison is the exact ``<=`` of the protocol.
    """
    errors = np.asarray(errors, dtype=np.float64)
    n, p = errors.shape
    t = len(thresholds)
    first = np.searchsorted(thresholds, errors, side="left")  # error <= thr[j] iff j >= first
    bins = (np.arange(p)[None, :] * (t + 1) + first).ravel()
    counts = np.bincount(bins, minlength=p * (t + 1)).reshape(p, t + 1)
    return np.cumsum(counts, axis=1)[:, :t] / n


def auc_from_pck(curves: np.ndarray, thresholds: np.ndarray = PCK_THRESHOLDS_M) -> float:
    """Mean over points of the trapezoid area under each PCK curve ``(P, T)``, divided by the
    area under 1 over the same thresholds."""
    norm = np.trapezoid(np.ones_like(thresholds), thresholds)
    return float((np.trapezoid(curves, thresholds, axis=1) / norm).mean())


def auc(errors: np.ndarray, thresholds: np.ndarray = PCK_THRESHOLDS_M) -> float:
    """Area under each point's PCK curve (trapezoid rule, divided by the threshold range),
    averaged over points."""
    return auc_from_pck(pck_curves(errors, thresholds), thresholds)


def f_scores(
    gt_vertices: np.ndarray,
    pred_vertices: np.ndarray,
    thresholds: tuple[float, ...] = F_THRESHOLDS_M,
) -> np.ndarray:
    """F-score per sample and threshold, ``(N, T)``, for ``(N, V, 3)`` vertex sets.

    Precision: fraction of ground-truth vertices whose nearest predicted vertex is strictly
    closer than the threshold; recall: the same from the predicted side; ``F = 2PR / (P + R)``,
    0 when ``P + R = 0``. The decisions are exact (:func:`handuq.evaluation.nearest.coverage_masks`,
    the same float64 distances as a k-d tree's); ``thresholds`` positive, in any order.
    """
    given = np.asarray(thresholds, dtype=np.float64)
    order = np.argsort(given, kind="stable")
    precision_hit, recall_hit = coverage_masks(gt_vertices, pred_vertices, tuple(given[order]))
    recall, precision = recall_hit.mean(axis=2), precision_hit.mean(axis=2)  # (T, N)
    total = precision + recall
    safe = np.where(total > 0, total, 1.0)
    f = np.where(total > 0, 2.0 * precision * recall / safe, 0.0).T
    out = np.empty_like(f)
    out[:, order] = f
    return out


def pose_metrics(
    gt_joints_m: np.ndarray,
    pred_joints_m: np.ndarray,
    gt_vertices_m: np.ndarray | None = None,
    pred_vertices_m: np.ndarray | None = None,
    scale_translation: bool = False,
) -> dict[str, object]:
    """The pose block of ``metrics.json`` plus the PCK curves for the figures.

    Returns ``mpjpe_mm`` (root-relative), ``pa_mpjpe_mm``, ``auc_j``, and with vertices
    ``pa_mpvpe_mm``, ``auc_v``, ``f_at_5mm``, ``f_at_15mm``; with ``scale_translation`` also
    HO3D's ``sc_tr_mpjpe_mm``. AUCs are computed on the Procrustes-aligned errors in metres
    (0-50 mm, 100 thresholds). ``curves`` holds ``pck_j``/``pck_v`` ``(T,)`` averaged over
    points, and ``thresholds_mm``.
    """
    joint_err = point_errors(root_align(gt_joints_m), root_align(pred_joints_m))
    pa_joint_err = point_errors(gt_joints_m, procrustes_align(gt_joints_m, pred_joints_m))
    pck_j = pck_curves(pa_joint_err)
    metrics: dict[str, object] = {
        "mpjpe_mm": mean_point_error(joint_err) * M_TO_MM,
        "pa_mpjpe_mm": mean_point_error(pa_joint_err) * M_TO_MM,
        "auc_j": auc_from_pck(pck_j),
    }
    curves = {"thresholds_mm": PCK_THRESHOLDS_M * M_TO_MM, "pck_j": pck_j.mean(axis=0)}
    if scale_translation:
        st = scale_translation_align(gt_joints_m, pred_joints_m)
        metrics["sc_tr_mpjpe_mm"] = mean_point_error(point_errors(gt_joints_m, st)) * M_TO_MM
    if pred_vertices_m is not None and gt_vertices_m is not None:
        aligned = procrustes_align(gt_vertices_m, pred_vertices_m)
        pa_vert_err = point_errors(gt_vertices_m, aligned)
        pck_v = pck_curves(pa_vert_err)
        f = f_scores(gt_vertices_m, aligned).mean(axis=0)
        metrics.update(
            pa_mpvpe_mm=mean_point_error(pa_vert_err) * M_TO_MM,
            auc_v=auc_from_pck(pck_v),
            f_at_5mm=float(f[0]),
            f_at_15mm=float(f[1]),
        )
        curves["pck_v"] = pck_v.mean(axis=0)
    return {"metrics": metrics, "curves": curves}
