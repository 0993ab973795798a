"""The NLL terms of the paper's losses as functions of tensors (no distribution objects).

Convention:
    ``target (B, K, 3)`` joints (m), ``joint_mask (B, K)`` per-joint confidence in [0, 1]
    (``None`` means all ones). Every function returns a per-hand ``(B,)`` tensor, summed over
    joints and coordinates. :mod:`handuq.uncertainty.losses` states the terms and how they
    are weighted; the distributions call these for their ``paper_nll``.
"""

from __future__ import annotations

import torch
from torch import Tensor

from handuq.topology import JOINT_DIM

__all__ = [
    "RELEASE_VARIANCE_FLOOR_M2",
    "check_target",
    "diagonal_nll",
    "full_nll",
    "full_nll_release",
    "hand_weight",
]

# the paper's release adds this to each variance in the squared-error part of its diagonal NLL
RELEASE_VARIANCE_FLOOR_M2 = 1e-6


def check_target(target: Tensor, mean: Tensor, joint_mask: Tensor | None) -> Tensor:
    """Check ``target`` against ``mean (B, K, 3)``; return the mask ``(B, K)`` (ones if None)."""
    if tuple(target.shape) != tuple(mean.shape):
        raise ValueError(f"target: expected shape {tuple(mean.shape)}, got {tuple(target.shape)}")
    if joint_mask is None:
        return torch.ones(mean.shape[:2], device=mean.device, dtype=mean.dtype)
    if tuple(joint_mask.shape) != tuple(mean.shape[:2]):
        raise ValueError(
            f"joint_mask: expected shape {tuple(mean.shape[:2])}, got {tuple(joint_mask.shape)}"
        )
    return joint_mask.to(device=mean.device, dtype=mean.dtype)


def hand_weight(mask: Tensor) -> Tensor:
    """``(B,)``: a correlated term counts a hand only if all joints are annotated (min)."""
    return mask.min(dim=-1).values


def diagonal_nll(
    mean: Tensor,
    log_var: Tensor,
    target: Tensor,
    joint_mask: Tensor | None = None,
    variance_floor_m2: float = 0.0,
) -> Tensor:
    """Paper Eq. 2 per hand ``(B,)``: ``sum m [(y - mu)^2 / (2 exp(l)) + l / 2]``.

    Args:
        mean: ``(B, K, 3)`` (m). log_var: ``(B, 3K)`` (log m^2). target: ``(B, K, 3)``.
        joint_mask: ``(B, K)`` per-joint confidence or ``None``.
        variance_floor_m2: ``e`` added to the variance in the squared-error part only,
            ``(y - mu)^2 / (2 (exp(l) + e))``; the release's code uses
            :data:`RELEASE_VARIANCE_FLOOR_M2`, the paper's Eq. 2 none (0: ``exp(-l)`` exactly).
    """
    mask = check_target(target, mean, joint_mask)
    b, k = mask.shape
    if tuple(log_var.shape) != (b, k * JOINT_DIM):
        raise ValueError(
            f"log_var: expected shape ({b}, {k * JOINT_DIM}), got {tuple(log_var.shape)}"
        )
    log_var = log_var.reshape(b, k, JOINT_DIM).to(mean.dtype)
    if variance_floor_m2:
        inverse_variance = 1.0 / (torch.exp(log_var) + variance_floor_m2)
    else:
        inverse_variance = torch.exp(-log_var)
    per_coord = 0.5 * ((target - mean).square() * inverse_variance + log_var)
    return (mask.unsqueeze(-1) * per_coord).sum(dim=(1, 2))


def full_nll(
    mean: Tensor, precision_tril: Tensor, target: Tensor, joint_mask: Tensor | None = None
) -> Tensor:
    """Paper Eq. 4 per hand ``(B,)``: ``1/2 ||L^T (y - mu)||^2 - sum_i log L_ii``.

    Args:
        mean: ``(B, K, 3)``. precision_tril: ``(B, 3K, 3K)`` lower-triangular ``L``,
            precision ``L L^T``. target: ``(B, K, 3)``. joint_mask: ``(B, K)`` or ``None``;
            a hand counts with weight ``min_j m_j``.
    """
    mask = check_target(target, mean, joint_mask)
    return hand_weight(mask) * _half_mahalanobis_minus_log_det(mean, precision_tril, target)


def full_nll_release(
    mean: Tensor, precision_tril: Tensor, target: Tensor, joint_mask: Tensor | None = None
) -> Tensor:
    """The release's Full NLL per hand ``(B,)``: twice Eq. 4, ``||L^T r||^2 - 2 sum log L_ii``,
    with a hand counted (weight 1) only when its ``K`` confidences sum to exactly ``K``
    (weight 0 otherwise: one unannotated or fractional joint drops it). Arguments as
    :func:`full_nll`."""
    mask = check_target(target, mean, joint_mask)
    whole = (mask.sum(-1) == mask.shape[-1]).to(mean.dtype)
    return whole * 2.0 * _half_mahalanobis_minus_log_det(mean, precision_tril, target)


def _half_mahalanobis_minus_log_det(mean: Tensor, precision_tril: Tensor, target: Tensor) -> Tensor:
    """``1/2 ||L^T (y - mu)||^2 - sum_i log L_ii`` per hand ``(B,)``, shapes checked."""
    b, k = mean.shape[:2]
    d = k * JOINT_DIM
    if tuple(precision_tril.shape) != (b, d, d):
        raise ValueError(
            f"precision_tril: expected shape ({b}, {d}, {d}), got {tuple(precision_tril.shape)}"
        )
    tril = torch.tril(precision_tril.to(mean.dtype))
    r = (target - mean).reshape(b, 1, d)
    z = (r @ tril).squeeze(1)
    log_det = torch.diagonal(tril, dim1=-2, dim2=-1).log().sum(-1)
    return 0.5 * z.square().sum(-1) - log_det
