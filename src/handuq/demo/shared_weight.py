"""Whether the paper's shared ``W`` learnt anything: how far it moved, and a control.

The paper's covariance is ``W diag(v) W^T`` with one ``W`` for every hand. Two readings of a
trained run:

- **movement**: ``||W - W_0||_F / ||W_0||_F``, with ``W_0`` the run's own initial value,
  replayed exactly from its saved config (:func:`handuq.training.run.initial_model`);
- **control**: Diagonal's predicted variances pushed through the same ``W`` (and through
  ``W_0``), and the per-hand mean of Diagonal's uncertainty, scored by Pearson's rho (pooled and
  within joints) on Diagonal's errors. When the paper's head scores no better than its
  controls, its ranking is that of the diagonal variances averaged by ``W``, not a learnt
  correlation.

Convention: ``weight (d, d)`` acts on the latent draws as ``W z``; ``variance (N, d)`` are
per-coordinate variances (m^2), joint-major; ``error_mm (N, 21)`` root-aligned joint errors.
"""

from __future__ import annotations

import numpy as np

from handuq.evaluation.uncertainty import pearson, pearson_within_joint
from handuq.topology import JOINT_DIM

__all__ = ["joint_traces_through", "relative_change", "shared_weight_report"]


def relative_change(weight: np.ndarray, initial: np.ndarray) -> float:
    """``||W - W_0||_F / ||W_0||_F``."""
    weight, initial = np.asarray(weight, np.float64), np.asarray(initial, np.float64)
    return float(np.linalg.norm(weight - initial) / np.linalg.norm(initial))


def joint_traces_through(weight: np.ndarray, variance: np.ndarray) -> np.ndarray:
    """``(N, K)``: the trace of each joint's block of ``W diag(v) W^T``, i.e.
    ``sum_{a in joint} sum_k W_ak^2 v_k``, for ``variance (N, d)``."""
    squared = np.asarray(weight, np.float64) ** 2  # (d, d)
    per_joint = squared.reshape(-1, JOINT_DIM, squared.shape[1]).sum(1)  # (K, d)
    return np.asarray(variance, np.float64) @ per_joint.T


def _rho(error_mm: np.ndarray, uncertainty: np.ndarray) -> dict[str, float]:
    return {
        "pearson": pearson(error_mm, uncertainty),
        "pearson_within_joint": pearson_within_joint(error_mm, uncertainty),
    }


def shared_weight_report(
    weight: np.ndarray,
    initial_weight: np.ndarray,
    diagonal_variance: np.ndarray,
    diagonal_error_mm: np.ndarray,
) -> dict[str, object]:
    """The movement of ``weight`` from ``initial_weight`` and the three controls on Diagonal's
    ``diagonal_variance (N, d)`` and ``diagonal_error_mm (N, 21)`` (see the module docstring)."""
    diagonal_trace = diagonal_variance.reshape(len(diagonal_variance), -1, JOINT_DIM).sum(-1)
    per_hand = np.broadcast_to(diagonal_trace.mean(1, keepdims=True), diagonal_trace.shape)
    return {
        "relative_change": relative_change(weight, initial_weight),
        "weight_fro": float(np.linalg.norm(weight)),
        "initial_weight_fro": float(np.linalg.norm(initial_weight)),
        "controls": {
            "diagonal_through_trained_w": _rho(
                diagonal_error_mm, joint_traces_through(weight, diagonal_variance)
            ),
            "diagonal_through_initial_w": _rho(
                diagonal_error_mm, joint_traces_through(initial_weight, diagonal_variance)
            ),
            "diagonal_per_hand_mean": _rho(diagonal_error_mm, per_hand),
        },
    }
