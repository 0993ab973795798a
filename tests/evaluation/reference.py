"""Slow, obviously right references written from PROTOCOLS.md: one sample at a time, plain
loops, scipy/torch building blocks. The fast batched code is tested against these."""

from __future__ import annotations

import numpy as np
import torch
from scipy import stats
from scipy.integrate import simpson
from scipy.linalg import orthogonal_procrustes

PERCENT = list(range(2, 101, 2))


def procrustes_one(gt: np.ndarray, pred: np.ndarray) -> np.ndarray:
    """FreiHAND's align_w_scale for one sample, through scipy.linalg.orthogonal_procrustes."""
    t1, t2 = gt.mean(0), pred.mean(0)
    g, p = gt - t1, pred - t2
    s1 = np.linalg.norm(g) + 1e-8
    s2 = np.linalg.norm(p) + 1e-8
    g, p = g / s1, p / s2
    rotation, scale = orthogonal_procrustes(g, p)
    return np.dot(p, rotation.T) * scale * s1 + t1


def per_point_mean(errors_per_point: list[list[float]]) -> float:
    return float(np.mean([np.mean(e) for e in errors_per_point]))


def auc_one_list(errors_per_point: list[list[float]]) -> float:
    thresholds = np.linspace(0.0, 0.05, 100)
    norm = np.trapezoid(np.ones_like(thresholds), thresholds)
    aucs = []
    for data in errors_per_point:
        data = np.array(data)
        pck = [np.mean((data <= t).astype(float)) for t in thresholds]
        aucs.append(np.trapezoid(pck, thresholds) / norm)
    return float(np.mean(aucs))


def fscore_one(gt: np.ndarray, pred: np.ndarray, threshold: float) -> float:
    d = np.sqrt(((gt[:, None, :] - pred[None, :, :]) ** 2).sum(-1))
    d_gt, d_pred = d.min(axis=1), d.min(axis=0)
    precision = float(np.mean(d_gt < threshold))
    recall = float(np.mean(d_pred < threshold))
    if precision + recall == 0:
        return 0.0
    return 2 * precision * recall / (precision + recall)


def pose_reference(gt_j, gt_v, pred_j, pred_v) -> dict[str, float]:
    """The FreiHAND loop: each sample aligned and measured on its own."""
    n = len(gt_j)
    root_err = [[] for _ in range(21)]
    pa_j = [[] for _ in range(21)]
    pa_v = [[] for _ in range(778)]
    f5, f15 = [], []
    for i in range(n):
        rel_p = pred_j[i] - pred_j[i][0]
        rel_g = gt_j[i] - gt_j[i][0]
        aligned_j = procrustes_one(gt_j[i], pred_j[i])
        aligned_v = procrustes_one(gt_v[i], pred_v[i])
        for k in range(21):
            root_err[k].append(np.linalg.norm(rel_p[k] - rel_g[k]))
            pa_j[k].append(np.linalg.norm(aligned_j[k] - gt_j[i][k]))
        for k in range(778):
            pa_v[k].append(np.linalg.norm(aligned_v[k] - gt_v[i][k]))
        f5.append(fscore_one(gt_v[i], aligned_v, 0.005))
        f15.append(fscore_one(gt_v[i], aligned_v, 0.015))
    return {
        "mpjpe_mm": per_point_mean(root_err) * 1000,
        "pa_mpjpe_mm": per_point_mean(pa_j) * 1000,
        "auc_j": auc_one_list(pa_j),
        "pa_mpvpe_mm": per_point_mean(pa_v) * 1000,
        "auc_v": auc_one_list(pa_v),
        "f_at_5mm": float(np.mean(f5)),
        "f_at_15mm": float(np.mean(f15)),
    }


def uncertainty_reference(error_mm: np.ndarray, uncertainty: np.ndarray) -> dict[str, float]:
    """The release's loop: joint-major lists, sort, slice means, Simpson; wrist-free Pearson."""
    errors, uncs = [], []
    for joint in range(21):
        for i in range(len(error_mm)):
            errors.append(error_mm[i, joint])
            uncs.append(uncertainty[i, joint])
    errors, uncs = np.array(errors), np.array(uncs)
    by_unc = errors[np.argsort(uncs, kind="stable")]
    by_err = errors[np.argsort(errors, kind="stable")]
    curve, diff = [], []
    for x in PERCENT:
        k = int(len(errors) * (x / 100))
        curve.append(by_unc[:k].mean())
        diff.append(by_unc[:k].mean() - by_err[:k].mean())
    e_wo, u_wo = [], []
    for joint in range(1, 21):
        for i in range(len(error_mm)):
            e_wo.append(error_mm[i, joint])
            u_wo.append(uncertainty[i, joint])
    return {
        "ausc": float(simpson(curve, x=PERCENT)),
        "ause": float(simpson(diff, x=PERCENT)),
        "pearson": float(stats.pearsonr(e_wo, u_wo).statistic),
        "spearman": float(stats.spearmanr(e_wo, u_wo).statistic),
    }


def nll_reference(residual: np.ndarray, cov: np.ndarray, joints) -> np.ndarray:
    """torch.distributions.MultivariateNormal on the marginal over ``joints``, per hand."""
    dims = [3 * j + c for j in joints for c in range(3)]
    out = []
    for r, c in zip(residual, cov, strict=True):
        mvn = torch.distributions.MultivariateNormal(
            torch.zeros(len(dims), dtype=torch.float64),
            covariance_matrix=torch.from_numpy(c[np.ix_(dims, dims)]),
        )
        out.append(-float(mvn.log_prob(torch.from_numpy(r.reshape(-1)[dims]))))
    return np.array(out)


def joint_m2_reference(residual: np.ndarray, joint_cov: np.ndarray) -> np.ndarray:
    out = np.zeros(residual.shape[:2])
    for i in range(residual.shape[0]):
        for j in range(residual.shape[1]):
            out[i, j] = residual[i, j] @ np.linalg.inv(joint_cov[i, j]) @ residual[i, j]
    return out
