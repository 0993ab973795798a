"""Predictors that read no pixel: what a pose model must beat to have learnt anything.

* the **mean training pose**: the plain mean of the root-relative training joints in the
  camera frame, predicted for every hand (it carries the average view, so its root-relative
  MPJPE is the reference for learning orientation);
* the **Procrustes mean** of the training poses (:func:`procrustes_mean_pose`): the mean
  shape after rotating every pose onto it. Under Procrustes alignment it is the best one
  can do without reading the articulation from the image, so a model's PA-MPJPE is
  compared with it.
"""

from __future__ import annotations

import numpy as np

from handuq.evaluation.align import procrustes_align
from handuq.evaluation.pose import pose_metrics

__all__ = ["constant_pose_baselines", "procrustes_mean_pose"]


def procrustes_mean_pose(joints_m: np.ndarray, iterations: int = 10) -> np.ndarray:
    """Generalised Procrustes mean ``(J, 3)`` of poses ``(N, J, 3)``: every pose rotated,
    scaled and translated onto the current mean (no reflections), then averaged; repeated
    ``iterations`` times from the first pose. Unlike the plain mean, it does not blur the hand
    over its global orientations."""
    mean = joints_m[0] - joints_m[0].mean(axis=0)
    for _ in range(iterations):
        mean = procrustes_align(mean, joints_m, fix_reflection=True).mean(axis=0)
        mean = mean - mean.mean(axis=0)
    return mean


def constant_pose_baselines(
    train_joints_m: np.ndarray, eval_joints_m: np.ndarray
) -> dict[str, float]:
    """The two constants of the module docstring, fitted on ``train_joints_m (N, 21, 3)`` and
    scored on ``eval_joints_m (M, 21, 3)`` by the FreiHAND protocol, in mm:
    ``mean_pose_pa_mpjpe_mm``, ``mean_pose_mpjpe_mm`` (root-relative) and
    ``procrustes_mean_pa_mpjpe_mm``."""
    train = np.asarray(train_joints_m, dtype=np.float64)
    held_out = np.asarray(eval_joints_m, dtype=np.float64)
    mean_pose = (train - train[:, :1]).mean(axis=0)
    mean_metrics = pose_metrics(held_out, np.broadcast_to(mean_pose, held_out.shape))["metrics"]
    procrustes = np.broadcast_to(procrustes_mean_pose(train), held_out.shape)
    return {
        "mean_pose_pa_mpjpe_mm": float(mean_metrics["pa_mpjpe_mm"]),
        "mean_pose_mpjpe_mm": float(mean_metrics["mpjpe_mm"]),
        "procrustes_mean_pa_mpjpe_mm": float(
            pose_metrics(held_out, procrustes)["metrics"]["pa_mpjpe_mm"]
        ),
    }
