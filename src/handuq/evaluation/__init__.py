"""Evaluation toolkit: the FreiHAND/HO3D pose protocols, the paper's uncertainty protocol,
calibration of predicted Gaussians, bootstrap intervals, figures and the Markdown report.

Plain functions on arrays (float64 inside) that print nothing; :func:`evaluate` builds the
``metrics.json`` dict. A function of a ground truth and a prediction takes the ground truth
first, ``(gt, pred)``, as scikit-learn's ``(y_true, y_pred)``. Definitions:
``docs/evaluation.md``.
"""

from handuq.evaluation.align import (
    ALIGNMENTS,
    align,
    procrustes_align,
    root_align,
    scale_translation_align,
)
from handuq.evaluation.bootstrap import bootstrap_counts, bootstrap_intervals
from handuq.evaluation.calibration import (
    COVERAGE_LEVELS,
    apply_scale,
    calibration_error,
    coverage,
    fit_joint_scales,
    fit_scale,
    gaussian_nll,
    joint_mahalanobis_sq,
)
from handuq.evaluation.evaluate import MethodResult, as_uncertainty, evaluate, evaluate_method
from handuq.evaluation.io import (
    PredictedUncertainty,
    load_ground_truth,
    load_inputs,
    load_predictions,
    load_uncertainty,
)
from handuq.evaluation.pose import auc, f_scores, mean_point_error, pck_curves, pose_metrics
from handuq.evaluation.temporal import (
    FrameHands,
    IdentityMetrics,
    TrackCoverage,
    acceleration_error_mm,
    bone_covariance_m2,
    bone_length_spread_mm,
    bone_length_std_mm,
    frame_mpjpe_mm,
    frame_pa_mpjpe_mm,
    frame_rr_mpjpe_mm,
    identity_metrics,
    jitter_mm,
    present_frames,
    track_coverage,
    wrist_relative_bone_map,
)
from handuq.evaluation.uncertainty import (
    area_under,
    joint_errors_mm,
    keep_counts,
    pearson,
    pearson_within_joint,
    sparsification_curve,
    spearman,
    uncertainty_metrics,
)
from handuq.geometry import box_iou

__all__ = [
    "ALIGNMENTS",
    "COVERAGE_LEVELS",
    "FrameHands",
    "IdentityMetrics",
    "MethodResult",
    "PredictedUncertainty",
    "TrackCoverage",
    "acceleration_error_mm",
    "align",
    "apply_scale",
    "area_under",
    "as_uncertainty",
    "auc",
    "bootstrap_counts",
    "bootstrap_intervals",
    "bone_covariance_m2",
    "bone_length_spread_mm",
    "bone_length_std_mm",
    "box_iou",
    "calibration_error",
    "coverage",
    "evaluate",
    "evaluate_method",
    "f_scores",
    "fit_joint_scales",
    "fit_scale",
    "frame_mpjpe_mm",
    "frame_pa_mpjpe_mm",
    "frame_rr_mpjpe_mm",
    "gaussian_nll",
    "identity_metrics",
    "jitter_mm",
    "joint_errors_mm",
    "joint_mahalanobis_sq",
    "keep_counts",
    "load_ground_truth",
    "load_inputs",
    "load_predictions",
    "load_uncertainty",
    "mean_point_error",
    "pck_curves",
    "pearson",
    "pearson_within_joint",
    "pose_metrics",
    "present_frames",
    "procrustes_align",
    "root_align",
    "scale_translation_align",
    "sparsification_curve",
    "spearman",
    "track_coverage",
    "uncertainty_metrics",
    "wrist_relative_bone_map",
]
