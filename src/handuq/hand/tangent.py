"""MANO in its tangent space: small rotations of MANO's 16 joint rotations and a shape offset,
pushed through the hand layer; the exact Jacobian of joints and vertices, the linearised
covariance, and the Monte Carlo moments it approximates.

A tangent vector ``delta (B, 58)`` holds one rotation vector ``omega_k`` (rad, axis-angle) per
MANO joint ``k`` (the wrist's global orientation first, then the 15 finger joints in MANO's
order) and a shape offset ``dbeta (10,)``. It moves a pose by ``R_k <- R_k exp([omega_k]_x)``
(each parent-relative rotation turned in its own joint's frame) and ``betas <- betas + dbeta``;
every ``delta`` gives a MANO hand, whose bone lengths change only with ``dbeta``.

A Gaussian ``delta ~ N(0, Sigma)`` pushed through MANO has joints ``f(delta)``; to first order
their mean is the posed hand and their covariance ``J Sigma J^T`` with ``J = df/d delta`` at
``delta = 0`` (:func:`tangent_jacobians`, forward-mode autodiff, exact). How far that is from
the draws' own moments (:func:`monte_carlo_moments`) grows with the rotations' size:
``benchmarks/mano_linearisation.py`` measures it.
"""

from __future__ import annotations

import torch
from torch import Tensor
from torch.func import jacfwd, vmap

from handuq.hand.layer import HandLayer, HandOutput
from handuq.topology import NUM_BETAS, NUM_HAND_POSE_JOINTS

__all__ = [
    "NUM_ROTATIONS",
    "TANGENT_DIM",
    "linearised_covariance",
    "monte_carlo_moments",
    "perturbed",
    "so3_exp",
    "tangent_jacobians",
]

NUM_ROTATIONS = 1 + NUM_HAND_POSE_JOINTS  # the wrist, then MANO's 15 finger joints
TANGENT_DIM = 3 * NUM_ROTATIONS + NUM_BETAS  # 58
_SMALL_ANGLE_SQ = 1e-8  # below it exp uses its Taylor series (rad^2)


def so3_exp(omega: Tensor) -> Tensor:
    """``(..., 3)`` rotation vectors (rad) -> ``(..., 3, 3)`` rotation matrices (Rodrigues),
    with the series of ``sin(t)/t`` and ``(1 - cos t)/t^2`` near zero, so that its derivatives
    are exact and finite at ``omega = 0``."""
    theta_sq = (omega * omega).sum(-1, keepdim=True)[..., None]  # (..., 1, 1)
    small = theta_sq < _SMALL_ANGLE_SQ
    safe_sq = torch.where(small, torch.ones_like(theta_sq), theta_sq)
    theta = safe_sq.sqrt()
    a = torch.where(small, 1.0 - theta_sq / 6.0, torch.sin(theta) / theta)
    b = torch.where(small, 0.5 - theta_sq / 24.0, (1.0 - torch.cos(theta)) / safe_sq)
    x, y, z = omega.unbind(-1)
    zero = torch.zeros_like(x)
    skew = torch.stack([zero, -z, y, z, zero, -x, -y, x, zero], dim=-1)
    skew = skew.reshape(*omega.shape[:-1], 3, 3)
    eye = torch.eye(3, dtype=omega.dtype, device=omega.device).expand_as(skew)
    return eye + a * skew + b * (skew @ skew)


def _split(delta: Tensor) -> tuple[Tensor, Tensor]:
    """``(B, 58)`` -> rotation vectors ``(B, 16, 3)`` and the shape offset ``(B, 10)``."""
    if delta.shape[-1] != TANGENT_DIM:
        raise ValueError(f"delta: expected {TANGENT_DIM} values a hand, got {delta.shape[-1]}")
    rotations = delta[..., : 3 * NUM_ROTATIONS].reshape(*delta.shape[:-1], NUM_ROTATIONS, 3)
    return rotations, delta[..., 3 * NUM_ROTATIONS :]


def perturbed(
    layer: HandLayer,
    global_orient: Tensor,
    hand_pose: Tensor,
    betas: Tensor,
    delta: Tensor,
) -> HandOutput:
    """The hands ``delta (B, 58)`` moves the poses ``global_orient (B, 1, 3, 3)``, ``hand_pose
    (B, 15, 3, 3)`` (rotation matrices, as :meth:`HandLayer.forward` takes them) and ``betas
    (B, 10)`` to: joints and vertices in metres."""
    omega, dbeta = _split(delta)
    turns = so3_exp(omega)  # (B, 16, 3, 3)
    rotations = torch.cat([global_orient, hand_pose], dim=1) @ turns
    return layer(rotations[:, :1], rotations[:, 1:], betas + dbeta)


def tangent_jacobians(
    layer: HandLayer, global_orient: Tensor, hand_pose: Tensor, betas: Tensor
) -> tuple[Tensor, Tensor]:
    """The exact Jacobians at ``delta = 0`` of the hands' joints ``(B, 63, 58)`` and vertices
    ``(B, 2334, 58)`` (joint-major ``x, y, z`` rows, metres per radian or per unit of beta),
    by forward-mode autodiff through :func:`perturbed` (the inputs as there)."""

    def posed(delta: Tensor, orient: Tensor, pose: Tensor, shape: Tensor) -> tuple[Tensor, Tensor]:
        out = perturbed(layer, orient[None], pose[None], shape[None], delta[None])
        return out.joints_m.reshape(-1), out.vertices_m.reshape(-1)

    zero = torch.zeros(TANGENT_DIM, dtype=betas.dtype, device=betas.device)
    jacobian = vmap(jacfwd(posed), in_dims=(None, 0, 0, 0))
    return jacobian(zero, global_orient, hand_pose, betas)


def linearised_covariance(jacobian: Tensor, cov_delta: Tensor) -> Tensor:
    """``J Sigma J^T``: ``jacobian (B, D, 58)`` and ``cov_delta (B, 58, 58)`` -> ``(B, D, D)``."""
    return jacobian @ cov_delta @ jacobian.mT


def monte_carlo_moments(
    layer: HandLayer,
    global_orient: Tensor,
    hand_pose: Tensor,
    betas: Tensor,
    cov_delta: Tensor,
    num_draws: int,
    generator: torch.Generator | None = None,
) -> tuple[Tensor, Tensor]:
    """The mean ``(B, 63)`` and covariance ``(B, 63, 63)`` of the joints of ``num_draws``
    hands drawn per hand with ``delta ~ N(0, cov_delta (B, 58, 58))`` (unbiased, ``N - 1``)."""
    if num_draws < 2:
        raise ValueError(f"num_draws: at least 2, got {num_draws}")
    batch = betas.shape[0]
    chol = torch.linalg.cholesky(cov_delta)
    normal = torch.randn(
        batch, num_draws, TANGENT_DIM, dtype=betas.dtype, device=betas.device, generator=generator
    )
    delta = (normal @ chol.mT).reshape(batch * num_draws, TANGENT_DIM)

    def repeat(tensor: Tensor) -> Tensor:
        return tensor.repeat_interleave(num_draws, dim=0)

    joints = perturbed(
        layer, repeat(global_orient), repeat(hand_pose), repeat(betas), delta
    ).joints_m.reshape(batch, num_draws, -1)
    mean = joints.mean(1)
    centred = joints - mean[:, None]
    return mean, centred.mT @ centred / (num_draws - 1)
