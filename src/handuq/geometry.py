"""Pinhole projection of 3-D points and Gaussians, 2-D ellipses, and HaMeR's crop camera.

Convention:
    Camera frame: OpenCV (x right, y down, z forward), metres. Pixels: x right, y down, the
    centre of pixel ``(row, col)`` at ``(x, y) = (col, row)`` (``cv2.warpAffine``'s convention,
    as in :mod:`handuq.data`), so a ``W x H`` image spans ``[-0.5, W - 0.5] x [-0.5, H - 0.5]``
    and its centre is ``((W - 1) / 2, (H - 1) / 2)``. ``K (*, 3, 3)`` maps camera coordinates
    to homogeneous pixels, ``pi(X) = (K X)[:2] / (K X)[2]``.

The projection of a Gaussian ``N(mu, Sigma_3d)`` is linearised at its mean (first-order, the
"delta method"): with ``J = d pi / d X (mu)`` (2 x 3), the 2-D Gaussian is
``N(pi(mu), J Sigma_3d J^T)``. For ``w = K[2] . X`` and ``x = pi(X)``, exactly
``J = (K[:2] - x K[2]) / w``, i.e. ``[[fx/Z, 0, -fx X/Z^2], [0, fy/Z, -fy Y/Z^2]]`` for a
camera without skew.

HaMeR's camera: the network predicts a weak-perspective camera ``cam = (s, tx, ty)`` for the
square crop; with the crop focal length ``focal_crop`` (in crop widths, HaMeR's
``FOCAL_LENGTH / IMAGE_SIZE = 5000 / 256``) the crop translation is
``(tx, ty, 2 focal_crop / s)``. :func:`cam_crop_to_full` converts it to the translation in the
full image's camera for a box of side ``b`` pixels centred at ``(bx, by)``:
``tz = 2 fx / (b s)``, ``tx_full = tx + (bx - cx) tz / fx`` and
``ty_full = ty fx / fy + (by - cy) tz / fy``. For ``fx = fy`` and the principal point at the
image centre this is HaMeR's ``cam_crop_to_full`` (``hamer/utils/renderer.py``).
"""

from __future__ import annotations

import math

import torch
from torch import Tensor

__all__ = [
    "HAMER_FOCAL_PX",
    "HAMER_IMAGE_SIZE_PX",
    "cam_crop_to_full",
    "chi2_2dof_quantile",
    "covariance_to_ellipse",
    "default_intrinsics",
    "project_covariance",
    "project_points",
    "projection_jacobian",
]

# HaMeR's EXTRA.FOCAL_LENGTH for its MODEL.IMAGE_SIZE crop: a focal of 5000/256 crop widths.
HAMER_FOCAL_PX = 5000.0
HAMER_IMAGE_SIZE_PX = 256
# Keeps the weak-perspective scale away from zero, as HaMeR does.
_SCALE_EPS = 1e-9


def _check_shapes(points_m: Tensor, K: Tensor) -> None:
    if points_m.shape[-1] != 3:
        raise ValueError(f"points_m must have shape (*, N, 3), got {tuple(points_m.shape)}")
    if K.shape[-2:] != (3, 3):
        raise ValueError(f"K must have shape (*, 3, 3), got {tuple(K.shape)}")


def project_points(points_m: Tensor, K: Tensor) -> Tensor:
    """Pinhole projection ``pi(X) = (K X)[:2] / (K X)[2]``.

    Args:
        points_m: ``(*, N, 3)`` camera-frame points in front of the camera.
        K: ``(*, 3, 3)`` intrinsics, broadcast over the leading dimensions.

    Returns:
        ``(*, N, 2)`` pixel coordinates.
    """
    _check_shapes(points_m, K)
    homogeneous = points_m @ K.transpose(-1, -2)
    return homogeneous[..., :2] / homogeneous[..., 2:3]


def projection_jacobian(points_m: Tensor, K: Tensor) -> Tensor:
    """Exact Jacobian ``d pi / d X`` of :func:`project_points` at each point.

    Args:
        points_m: ``(*, N, 3)`` camera-frame points.
        K: ``(*, 3, 3)`` intrinsics.

    Returns:
        ``(*, N, 2, 3)``: ``(K[:2] - pi(X) K[2]) / (K[2] . X)``, in pixels per metre.
    """
    _check_shapes(points_m, K)
    homogeneous = points_m @ K.transpose(-1, -2)  # (*, N, 3)
    depth = homogeneous[..., 2:3, None]  # (*, N, 1, 1)
    pixels = homogeneous[..., :2] / homogeneous[..., 2:3]  # (*, N, 2)
    rows_xy = K[..., None, :2, :]  # (*, 1, 2, 3)
    row_w = K[..., None, 2:3, :]  # (*, 1, 1, 3)
    return (rows_xy - pixels[..., :, None] * row_w) / depth


def project_covariance(points_m: Tensor, cov_m2: Tensor, K: Tensor) -> Tensor:
    """Linearised projection of per-point 3-D covariances: ``J Sigma_3d J^T``.

    Args:
        points_m: ``(*, N, 3)`` camera-frame means.
        cov_m2: ``(*, N, 3, 3)`` covariance of each point, m^2.
        K: ``(*, 3, 3)`` intrinsics.

    Returns:
        ``(*, N, 2, 2)`` covariance of each projected point, px^2.
    """
    if cov_m2.shape[-2:] != (3, 3) or cov_m2.shape[:-2] != points_m.shape[:-1]:
        raise ValueError(
            f"cov_m2 must have shape {(*points_m.shape[:-1], 3, 3)} for points_m of shape "
            f"{tuple(points_m.shape)}, got {tuple(cov_m2.shape)}"
        )
    jacobian = projection_jacobian(points_m, K)
    return jacobian @ cov_m2 @ jacobian.transpose(-1, -2)


def chi2_2dof_quantile(confidence: float) -> float:
    """Quantile of the chi-square distribution with 2 degrees of freedom: ``-2 ln(1 - p)``."""
    if not 0.0 < confidence < 1.0:
        raise ValueError(f"confidence must lie in (0, 1), got {confidence}")
    return -2.0 * math.log1p(-confidence)


def covariance_to_ellipse(cov_px2: Tensor, confidence: float = 0.95) -> tuple[Tensor, Tensor]:
    """The ellipse holding ``confidence`` of a 2-D Gaussian's mass.

    The ellipse ``{x : (x - mu)^T Sigma^-1 (x - mu) <= q}`` with ``q`` the chi-square (2 dof)
    quantile has semi-axes ``sqrt(q lambda_i)`` along the eigenvectors of ``Sigma``.

    Args:
        cov_px2: ``(*, 2, 2)`` symmetric positive semi-definite covariances, px^2.
        confidence: probability mass inside the ellipse, in (0, 1).

    Returns:
        ``semi_axes_px (*, 2)`` (major, minor) and ``angle_rad (*,)``, the angle of the major
        axis from the +x image axis towards +y (clockwise on screen, since y points down), in
        ``(-pi/2, pi/2]``.
    """
    if cov_px2.shape[-2:] != (2, 2):
        raise ValueError(f"cov_px2 must have shape (*, 2, 2), got {tuple(cov_px2.shape)}")
    a, b, c = (
        cov_px2[..., 0, 0],
        0.5 * (cov_px2[..., 0, 1] + cov_px2[..., 1, 0]),
        cov_px2[..., 1, 1],
    )
    half_trace = 0.5 * (a + c)
    radius = torch.sqrt((0.5 * (a - c)) ** 2 + b**2)
    eigenvalues = torch.stack([half_trace + radius, (half_trace - radius).clamp_min(0.0)], dim=-1)
    semi_axes_px = torch.sqrt(chi2_2dof_quantile(confidence) * eigenvalues)
    angle_rad = 0.5 * torch.atan2(2.0 * b, a - c)
    return semi_axes_px, angle_rad


def default_intrinsics(
    image_size_px: Tensor,
    focal_px: float = HAMER_FOCAL_PX,
    crop_size_px: int = HAMER_IMAGE_SIZE_PX,
) -> Tensor:
    """HaMeR's camera for an image of unknown intrinsics: scaled focal, principal point centred.

    The principal point is the image centre ``((W - 1) / 2, (H - 1) / 2)`` in the pixel
    convention above; HaMeR's demo uses ``(W / 2, H / 2)``, half a pixel away. The exact centre
    keeps a mirrored image's prediction the exact mirror of the original's.

    Args:
        image_size_px: ``(*, 2)`` image ``(width, height)``.
        focal_px, crop_size_px: the model's focal length for its crop size; the full image's
            focal is ``focal_px / crop_size_px * max(width, height)``.

    Returns:
        ``(*, 3, 3)`` intrinsics with ``fx = fy`` that scaled focal and the centred principal
        point.
    """
    if image_size_px.shape[-1] != 2:
        raise ValueError(f"image_size_px must have shape (*, 2), got {tuple(image_size_px.shape)}")
    focal = focal_px / crop_size_px * image_size_px.amax(dim=-1)
    K = torch.zeros((*image_size_px.shape[:-1], 3, 3), dtype=focal.dtype, device=focal.device)
    K[..., 0, 0] = focal
    K[..., 1, 1] = focal
    K[..., 0, 2] = 0.5 * (image_size_px[..., 0] - 1.0)
    K[..., 1, 2] = 0.5 * (image_size_px[..., 1] - 1.0)
    K[..., 2, 2] = 1.0
    return K


def cam_crop_to_full(cam: Tensor, box_center_px: Tensor, box_size_px: Tensor, K: Tensor) -> Tensor:
    """Camera translation in the full image from HaMeR's weak-perspective crop camera.

    Args:
        cam: ``(*, 3)`` ``(s, tx, ty)`` predicted for the crop (``tx``, ``ty`` in metres).
        box_center_px: ``(*, 2)`` centre of the square crop in the full image.
        box_size_px: ``(*,)`` side of the square crop in full-image pixels.
        K: ``(*, 3, 3)`` full-image intrinsics (no skew).

    Returns:
        ``(*, 3)`` translation, metres, that places the model-frame hand in the camera frame.
    """
    if cam.shape[-1] != 3 or box_center_px.shape[-1] != 2:
        raise ValueError(
            f"cam must be (*, 3) and box_center_px (*, 2), got {tuple(cam.shape)} and "
            f"{tuple(box_center_px.shape)}"
        )
    fx, fy = K[..., 0, 0], K[..., 1, 1]
    cx, cy = K[..., 0, 2], K[..., 1, 2]
    scale, tx, ty = cam.unbind(-1)
    tz = 2.0 * fx / (box_size_px * scale + _SCALE_EPS)
    tx_full = tx + (box_center_px[..., 0] - cx) * tz / fx
    ty_full = ty * fx / fy + (box_center_px[..., 1] - cy) * tz / fy
    return torch.stack([tx_full, ty_full, tz], dim=-1)
