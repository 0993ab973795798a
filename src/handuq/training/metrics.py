"""Validation metrics of a training run, computed by the evaluation toolkit.

PA-MPJPE and MPJPE (root-relative) by the FreiHAND protocol (:mod:`handuq.evaluation.pose`);
AUSC, AUSE and Pearson's rho by the paper's uncertainty protocol
(:mod:`handuq.evaluation.uncertainty`, root-aligned errors), when the head predicts uncertainty.
"""

from __future__ import annotations

import numpy as np

from handuq.evaluation.pose import pose_metrics
from handuq.evaluation.uncertainty import joint_errors_mm, uncertainty_metrics

__all__ = ["validation_metrics"]


def validation_metrics(
    pred_joints_m: np.ndarray, gt_joints_m: np.ndarray, uncertainty_m2: np.ndarray | None
) -> dict[str, float]:
    """``pa_mpjpe_mm``, ``mpjpe_mm`` and, with ``uncertainty_m2 (N, 21)``, ``ausc``, ``ause``,
    ``pearson`` for predictions ``pred_joints_m (N, 21, 3)`` against ``gt_joints_m``."""
    pose = pose_metrics(gt_joints_m, pred_joints_m)["metrics"]
    values = {"pa_mpjpe_mm": float(pose["pa_mpjpe_mm"]), "mpjpe_mm": float(pose["mpjpe_mm"])}
    if uncertainty_m2 is not None and len(pred_joints_m) > 1:
        error_mm = joint_errors_mm(gt_joints_m, pred_joints_m, alignment="root")
        metrics = uncertainty_metrics(error_mm, np.asarray(uncertainty_m2, np.float64))["metrics"]
        values.update({name: float(metrics[name]) for name in ("ausc", "ause", "pearson")})
    return values
