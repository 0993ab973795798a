"""Pose metrics by the FreiHAND protocol: MPJPE, PA-MPJPE/MPVPE, AUC of the PCK curve, F-scores.

Convention:
    Inputs are metres, ``joints (N, 21, 3)`` and ``vertices (N, 778, 3)``; errors are returned
    in the unit named by the function (``_m`` or ``_mm``). Points are "per-point then mean":
    a mean over points of each point's mean over samples, as the official ``EvalUtil`` does.
"""

from __future__ import annotations

import numpy as np
from scipy.spatial import cKDTree

from handuq.evaluation.align import procrustes_align, root_align, scale_translation_align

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
_CHUNK_SAMPLES = 128  # samples per k-d tree in the F-score search
_SAMPLE_GAP = 1.0  # extra coordinate separating samples; far above any F-score threshold


def point_errors(pred: np.ndarray, gt: np.ndarray) -> np.ndarray:
    """Euclidean distance per point, ``(N, P)``, in the inputs' unit."""
    diff = np.asarray(pred, dtype=np.float64) - np.asarray(gt, dtype=np.float64)
    x, y, z = diff[..., 0], diff[..., 1], diff[..., 2]
    return np.sqrt(x * x + y * y + z * z)  # per component: much faster than a sum over 3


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


def _covered(
    queries: np.ndarray, targets: np.ndarray, open_: np.ndarray, radii: tuple[float, ...]
) -> tuple[np.ndarray, np.ndarray]:
    """Nearest-target search for the query points flagged in ``open_ (T, N * V)``.

    ``queries`` and ``targets`` are ``(N, V, 3)``; ``radii`` ascending, and a point open at a
    radius must be open at every smaller one. Returns ``found (T, N * V)``: has query ``(n, v)``
    a target of sample ``n`` closer than ``radii[t]`` (False where not searched), and
    ``hit (T, N * V)``: that target's flat index ``n * V + j`` (-1 where none). Samples are
    searched ``_CHUNK_SAMPLES`` at a time in one k-d tree whose fourth coordinate is the
    sample's index times ``_SAMPLE_GAP``: points of different samples are then at least that
    far apart, and same-sample distances are exactly the 3-D ones. A point found within a
    smaller radius is not searched again.
    """
    n, v, _ = queries.shape
    flat_q, flat_t = queries.reshape(-1, 3), targets.reshape(-1, 3)
    found = np.zeros(open_.shape, dtype=bool)
    hit = np.full(open_.shape, -1, dtype=np.int64)
    bounds = np.minimum(np.arange(0, n + _CHUNK_SAMPLES, _CHUNK_SAMPLES), n) * v
    pending = [np.flatnonzero(row) for row in open_]
    splits = [np.searchsorted(p, bounds) for p in pending]
    tags = np.repeat(np.arange(_CHUNK_SAMPLES, dtype=np.float64) * _SAMPLE_GAP, v)[:, None]
    for c in range(len(bounds) - 1):
        lo, hi = int(bounds[c]), int(bounds[c + 1])
        if lo == hi or all(s[c] == s[c + 1] for s in splits):
            continue
        tag = tags[: hi - lo]
        tree = cKDTree(
            np.hstack([flat_t[lo:hi], tag]), leafsize=32, balanced_tree=False, compact_nodes=False
        )
        for t, radius in enumerate(radii):
            idx = pending[t][splits[t][c] : splits[t][c + 1]]
            if t > 0 and len(idx):
                before = found[t - 1, idx]
                found[t, idx[before]] = True
                hit[t, idx[before]] = hit[t - 1, idx[before]]
                idx = idx[~before]
            if len(idx) == 0:
                continue
            bound = float(np.nextafter(radius, np.inf))
            points = np.hstack([flat_q[idx], tag[idx - lo]])
            distance, index = tree.query(points, k=1, distance_upper_bound=bound, workers=-1)
            within = distance < radius
            found[t, idx[within]] = True
            hit[t, idx[within]] = index[within] + lo
    return found, hit


def f_scores(
    pred_vertices: np.ndarray,
    gt_vertices: np.ndarray,
    thresholds: tuple[float, ...] = F_THRESHOLDS_M,
    paired_errors: np.ndarray | None = None,
) -> np.ndarray:
    """F-score per sample and threshold, ``(N, T)``, for ``(N, V, 3)`` vertex sets.

    ``paired_errors (N, V)``, optional: ``point_errors(pred_vertices, gt_vertices)`` when the
    caller has it already.

    Precision: fraction of ground-truth vertices whose nearest predicted vertex is strictly
    closer than the threshold; recall: the same from the predicted side; ``F = 2PR / (P + R)``,
    0 when ``P + R = 0``. Only undecided points are searched (exactly, in k-d trees): vertex
    ``i`` of one set closer than the threshold to vertex ``i`` of the other settles both, a
    predicted vertex found within the threshold of a ground-truth vertex settles that one too,
    and a point found within a smaller threshold is within every larger one.
    """
    pred = np.asarray(pred_vertices, dtype=np.float64)
    gt = np.asarray(gt_vertices, dtype=np.float64)
    given = np.asarray(thresholds, dtype=np.float64)
    order = np.argsort(given, kind="stable")
    radii = tuple(float(r) for r in given[order])
    n, v, _ = gt.shape
    paired = (point_errors(pred, gt) if paired_errors is None else paired_errors).reshape(-1)
    close = np.stack([paired < r for r in radii])  # (T, N * V)
    pred_found, hit = _covered(pred, gt, ~close, radii)
    gt_found = close.copy()
    for t in range(len(radii)):
        gt_found[t, hit[t][hit[t] >= 0]] = True
    gt_found |= _covered(gt, pred, ~gt_found, radii)[0]
    recall = (close | pred_found).reshape(len(radii), n, v).mean(axis=2)
    precision = gt_found.reshape(len(radii), n, v).mean(axis=2)
    total = precision + recall
    safe = np.where(total > 0, total, 1.0)
    f = np.where(total > 0, 2.0 * precision * recall / safe, 0.0).T
    out = np.empty_like(f)
    out[:, order] = f
    return out


def pose_metrics(
    pred_joints_m: np.ndarray,
    gt_joints_m: np.ndarray,
    pred_vertices_m: np.ndarray | None = None,
    gt_vertices_m: np.ndarray | None = None,
    scale_translation: bool = False,
) -> dict[str, object]:
    """The pose block of ``metrics.json`` plus the PCK curves for the figures.

    Returns ``mpjpe_mm`` (root-relative), ``pa_mpjpe_mm``, ``auc_j``, and with vertices
    ``pa_mpvpe_mm``, ``auc_v``, ``f_at_5mm``, ``f_at_15mm``; with ``scale_translation`` also
    HO3D's ``sc_tr_mpjpe_mm``. AUCs are computed on the Procrustes-aligned errors in metres
    (0-50 mm, 100 thresholds). ``curves`` holds ``pck_j``/``pck_v`` ``(T,)`` averaged over
    points, and ``thresholds_mm``.
    """
    joint_err = point_errors(root_align(pred_joints_m), root_align(gt_joints_m))
    pa_joint_err = point_errors(procrustes_align(pred_joints_m, gt_joints_m), gt_joints_m)
    pck_j = pck_curves(pa_joint_err)
    metrics: dict[str, object] = {
        "mpjpe_mm": mean_point_error(joint_err) * M_TO_MM,
        "pa_mpjpe_mm": mean_point_error(pa_joint_err) * M_TO_MM,
        "auc_j": auc_from_pck(pck_j),
    }
    curves = {"thresholds_mm": PCK_THRESHOLDS_M * M_TO_MM, "pck_j": pck_j.mean(axis=0)}
    if scale_translation:
        st = scale_translation_align(pred_joints_m, gt_joints_m)
        metrics["sc_tr_mpjpe_mm"] = mean_point_error(point_errors(st, gt_joints_m)) * M_TO_MM
    if pred_vertices_m is not None and gt_vertices_m is not None:
        aligned = procrustes_align(pred_vertices_m, gt_vertices_m)
        pa_vert_err = point_errors(aligned, gt_vertices_m)
        pck_v = pck_curves(pa_vert_err)
        f = f_scores(aligned, gt_vertices_m, paired_errors=pa_vert_err).mean(axis=0)
        metrics.update(
            pa_mpvpe_mm=mean_point_error(pa_vert_err) * M_TO_MM,
            auc_v=auc_from_pck(pck_v),
            f_at_5mm=float(f[0]),
            f_at_15mm=float(f[1]),
        )
        curves["pck_v"] = pck_v.mean(axis=0)
    return {"metrics": metrics, "curves": curves}
