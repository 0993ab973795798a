"""Rotation conversions between 6-D, rotation-matrix and axis-angle forms.

Convention:
    Rotation matrices act on column vectors (``x' = R x``), angles are radians, and
    axis-angle vectors are ``angle * unit_axis``. The 6-D form is HaMeR's (Zhou et al., CVPR
    2019): the six numbers ``[a1 (3), a2 (3)]`` are the first two *columns* before
    Gram-Schmidt, so the identity is ``[1, 0, 0, 0, 1, 0]``.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F

__all__ = [
    "IDENTITY_ROT6D",
    "axis_angle_to_rotmat",
    "rot6d_to_rotmat",
    "rotmat_to_axis_angle",
    "rotmat_to_rot6d",
]

IDENTITY_ROT6D = (1.0, 0.0, 0.0, 0.0, 1.0, 0.0)


def rot6d_to_rotmat(rot6d: torch.Tensor) -> torch.Tensor:
    """Map ``rot6d (*, 6)`` to ``rotmat (*, 3, 3)`` by Gram-Schmidt on its two columns."""
    a1, a2 = rot6d[..., :3], rot6d[..., 3:6]
    b1 = F.normalize(a1, dim=-1)
    b2 = F.normalize(a2 - (b1 * a2).sum(-1, keepdim=True) * b1, dim=-1)
    b3 = torch.linalg.cross(b1, b2, dim=-1)
    return torch.stack((b1, b2, b3), dim=-1)


def rotmat_to_rot6d(rotmat: torch.Tensor) -> torch.Tensor:
    """Map ``rotmat (*, 3, 3)`` to ``rot6d (*, 6)``: its first two columns, column after column."""
    return torch.cat((rotmat[..., :, 0], rotmat[..., :, 1]), dim=-1)


def _skew(vector: torch.Tensor) -> torch.Tensor:
    """``vector (*, 3)`` -> the cross-product matrix ``[v]_x (*, 3, 3)``."""
    x, y, z = vector.unbind(-1)
    zero = torch.zeros_like(x)
    rows = (torch.stack((zero, -z, y), -1), torch.stack((z, zero, -x), -1))
    return torch.stack((*rows, torch.stack((-y, x, zero), -1)), dim=-2)


def axis_angle_to_rotmat(axis_angle: torch.Tensor) -> torch.Tensor:
    """Rodrigues' formula: ``axis_angle (*, 3)`` -> ``rotmat (*, 3, 3)``.

    ``R = I + a K + b K^2`` with ``K = [v]_x`` of the unnormalised vector, ``a = sin t / t`` and
    ``b = (1 - cos t) / t^2``; below ``t^2 = 1e-6`` their Taylor series are used instead.
    """
    theta_sq = (axis_angle * axis_angle).sum(-1, keepdim=True).unsqueeze(-1)
    small = theta_sq < 1e-6
    theta = torch.sqrt(torch.where(small, torch.ones_like(theta_sq), theta_sq))
    a = torch.where(small, 1.0 - theta_sq / 6.0, torch.sin(theta) / theta)
    b = torch.where(small, 0.5 - theta_sq / 24.0, (1.0 - torch.cos(theta)) / (theta * theta))
    skew = _skew(axis_angle)
    eye = torch.eye(3, dtype=axis_angle.dtype, device=axis_angle.device)
    return eye + a * skew + b * (skew @ skew)


def _rotmat_to_quaternion(rotmat: torch.Tensor) -> torch.Tensor:
    """``rotmat (*, 3, 3)`` -> unit quaternion ``(*, 4)`` as ``(w, x, y, z)`` with ``w >= 0``.

    Each of the four standard formulas divides by one quaternion component; the one with the
    largest component is taken, so the division is always well conditioned.
    """
    m = rotmat
    m00, m11, m22 = m[..., 0, 0], m[..., 1, 1], m[..., 2, 2]
    four_sq = torch.stack(
        (1 + m00 + m11 + m22, 1 + m00 - m11 - m22, 1 - m00 + m11 - m22, 1 - m00 - m11 + m22), -1
    )
    q_abs = torch.sqrt(four_sq.clamp(min=0.0))  # 2 |q_i|
    d21, d02, d10 = (
        m[..., 2, 1] - m[..., 1, 2],
        m[..., 0, 2] - m[..., 2, 0],
        m[..., 1, 0] - m[..., 0, 1],
    )
    s10, s20, s21 = (
        m[..., 1, 0] + m[..., 0, 1],
        m[..., 2, 0] + m[..., 0, 2],
        m[..., 2, 1] + m[..., 1, 2],
    )
    candidates = torch.stack(
        (
            torch.stack((four_sq[..., 0], d21, d02, d10), -1),
            torch.stack((d21, four_sq[..., 1], s10, s20), -1),
            torch.stack((d02, s10, four_sq[..., 2], s21), -1),
            torch.stack((d10, s20, s21, four_sq[..., 3]), -1),
        ),
        dim=-2,
    ) / (2.0 * q_abs.clamp(min=0.1)).unsqueeze(-1)
    best = q_abs.argmax(-1)
    quat = torch.gather(candidates, -2, best[..., None, None].expand(*best.shape, 1, 4))[..., 0, :]
    quat = F.normalize(quat, dim=-1)
    return torch.where(quat[..., :1] < 0, -quat, quat)


def rotmat_to_axis_angle(rotmat: torch.Tensor) -> torch.Tensor:
    """``rotmat (*, 3, 3)`` -> ``axis_angle (*, 3)`` with angle in ``[0, pi]``.

    Through the unit quaternion ``(w, v)``: angle ``2 atan2(|v|, w)``, axis ``v / |v|``; as
    ``|v| -> 0`` the factor ``angle / |v|`` tends to ``2 / w``.
    """
    quat = _rotmat_to_quaternion(rotmat)
    w, vector = quat[..., :1], quat[..., 1:]
    norm = vector.norm(dim=-1, keepdim=True)
    small = norm < 1e-6
    safe_norm = torch.where(small, torch.ones_like(norm), norm)
    factor = torch.where(small, 2.0 / w, 2.0 * torch.atan2(norm, w) / safe_norm)
    return vector * factor
