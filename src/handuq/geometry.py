"""Camera geometry: pinhole projection of points and Gaussians, 2-D ellipses, box overlap,
HaMeR's crop camera, left-hand mirroring and HO3D's camera frame.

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
``FOCAL_LENGTH / IMAGE_SIZE = 5000 / 256``; :func:`focal_length_px` in pixels) the crop
translation is ``(tx, ty, 2 focal_crop / s)`` (:func:`crop_translation`).
:func:`cam_crop_to_full` converts it to the translation in the full image's camera for a box
of side ``b`` pixels centred at ``(bx, by)``: ``tz = 2 fx / (b s)``,
``tx_full = tx + (bx - cx) tz / fx`` and ``ty_full = ty fx / fy + (by - cy) tz / fy``. For
``fx = fy`` and the principal point at the image centre this is HaMeR's ``cam_crop_to_full``
(``hamer/utils/renderer.py``).

Mirroring: a left hand is predicted as the mirror image of a right one, ``x -> -x``. Points
are multiplied by ``(-1, 1, 1)``; a covariance becomes ``D Sigma D`` with ``D = diag(-1, 1, 1)``
per point, i.e. the sign of every x row and column flips (:func:`mirror_covariance_x`). Joint
order is unchanged: the 21 joints are the same anatomical joints on either hand.

HO3D: its camera frame is OpenGL's (y up, the hand along -z), so coordinates are multiplied by
``diag(1, -1, -1)`` (:data:`OPENGL_TO_OPENCV`, its own inverse) and covariances become
``D Sigma D`` with that ``D`` per joint; its joint order is MANO's ``[16 joints, 5 tips]``
(:data:`handuq.topology.HO3D_TO_OPENPOSE`). handuq's convention is OpenPose's joint order in
OpenCV's frame.

The functions of the last two groups and :func:`project_points` take numpy arrays or torch
tensors and return the same kind.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import TypeVar

import numpy as np
import torch
from torch import Tensor

from handuq.topology import HO3D_TO_OPENPOSE, JOINT_DIM, OPENPOSE_TO_HO3D

__all__ = [
    "HAMER_FOCAL_PX",
    "HAMER_IMAGE_SIZE_PX",
    "MIRROR_X",
    "OPENGL_TO_OPENCV",
    "box_iou",
    "cam_crop_to_full",
    "chi2_2dof_quantile",
    "covariance_to_ellipse",
    "crop_translation",
    "default_intrinsics",
    "flip_covariance",
    "flip_factor",
    "focal_length_px",
    "handuq_to_ho3d_covariance",
    "handuq_to_ho3d_points",
    "ho3d_to_handuq_covariance",
    "ho3d_to_handuq_points",
    "mirror_covariance_x",
    "mirror_factor_x",
    "mirror_points_x",
    "project_covariance",
    "project_points",
    "projection_jacobian",
]

Array = TypeVar("Array", np.ndarray, Tensor)

# HaMeR's EXTRA.FOCAL_LENGTH for its MODEL.IMAGE_SIZE crop: a focal of 5000/256 crop widths.
HAMER_FOCAL_PX = 5000.0
HAMER_IMAGE_SIZE_PX = 256
# Keeps the weak-perspective scale away from zero, as HaMeR does.
_SCALE_EPS = 1e-9
# x -> -x: a left hand as the mirror image of a right one.
MIRROR_X = (-1.0, 1.0, 1.0)
# OpenCV <- OpenGL camera frame (HO3D): multiply coordinates by this diagonal (and back).
OPENGL_TO_OPENCV = (1.0, -1.0, -1.0)


def _check_shapes(points_m: Array, K: Array) -> None:
    if points_m.shape[-1] != 3:
        raise ValueError(f"points_m must have shape (*, N, 3), got {tuple(points_m.shape)}")
    if K.shape[-2:] != (3, 3):
        raise ValueError(f"K must have shape (*, 3, 3), got {tuple(K.shape)}")


def project_points(points_m: Array, K: Array) -> Array:
    """Pinhole projection ``pi(X) = (K X)[:2] / (K X)[2]``.

    Args:
        points_m: ``(*, N, 3)`` camera-frame points in front of the camera: a tensor, or an
            array (computed in float64).
        K: ``(*, 3, 3)`` intrinsics of the same kind, broadcast over the leading dimensions.

    Returns:
        ``(*, N, 2)`` pixel coordinates, a tensor or a float64 array.
    """
    if not isinstance(points_m, Tensor):
        points_m = np.asarray(points_m, dtype=np.float64)
        K = np.asarray(K, dtype=np.float64)
    _check_shapes(points_m, K)
    homogeneous = points_m @ K.swapaxes(-1, -2)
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


def box_iou(boxes_a_px: np.ndarray, boxes_b_px: np.ndarray) -> np.ndarray:
    """Intersection over union ``(K, L)`` of ``boxes_a_px (K, 4)`` and ``boxes_b_px (L, 4)``
    (``x_min, y_min, x_max, y_max``; a single box ``(4,)`` counts as ``K = 1``), float64; 0
    where the union has no area."""
    a = np.asarray(boxes_a_px, dtype=np.float64).reshape(-1, 4)[:, None]
    b = np.asarray(boxes_b_px, dtype=np.float64).reshape(-1, 4)[None]
    width = np.clip(np.minimum(a[..., 2], b[..., 2]) - np.maximum(a[..., 0], b[..., 0]), 0, None)
    height = np.clip(np.minimum(a[..., 3], b[..., 3]) - np.maximum(a[..., 1], b[..., 1]), 0, None)
    inter = width * height
    area_a = (a[..., 2] - a[..., 0]) * (a[..., 3] - a[..., 1])
    area_b = (b[..., 2] - b[..., 0]) * (b[..., 3] - b[..., 1])
    union = area_a + area_b - inter
    return np.where(union > 0, inter / np.where(union > 0, union, 1.0), 0.0)


def focal_length_px(
    size_px: float | Tensor,
    focal_px: float = HAMER_FOCAL_PX,
    crop_size_px: int = HAMER_IMAGE_SIZE_PX,
) -> float | Tensor:
    """HaMeR's focal length scaled to an image or crop of side ``size_px``:
    ``focal_px / crop_size_px * size_px`` (5000 px at 256 px)."""
    return focal_px / crop_size_px * size_px


def crop_translation(cam: Tensor, focal_px: float | Tensor, crop_size_px: float | Tensor) -> Tensor:
    """Translation of the hand in the crop's camera from HaMeR's weak-perspective camera.

    Args:
        cam: ``(*, 3)`` ``(s, tx, ty)`` predicted for the crop (``tx``, ``ty`` in metres).
        focal_px: the crop camera's focal length in pixels (:func:`focal_length_px`), a number
            or a ``(*,)`` tensor.
        crop_size_px: the crop's side in the same pixels, a number or a ``(*,)`` tensor.

    Returns:
        ``(*, 3)`` ``(tx, ty, 2 focal_px / (crop_size_px s))``, metres.
    """
    if cam.shape[-1] != 3:
        raise ValueError(f"cam must have shape (*, 3), got {tuple(cam.shape)}")
    scale, tx, ty = cam.unbind(-1)
    return torch.stack((tx, ty, 2.0 * focal_px / (crop_size_px * scale + _SCALE_EPS)), dim=-1)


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
    focal = focal_length_px(image_size_px.amax(dim=-1), focal_px, crop_size_px)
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
    tx, ty, tz = crop_translation(cam, fx, box_size_px).unbind(-1)
    tx_full = tx + (box_center_px[..., 0] - cx) * tz / fx
    ty_full = ty * fx / fy + (box_center_px[..., 1] - cy) * tz / fy
    return torch.stack([tx_full, ty_full, tz], dim=-1)


def _like(values: Sequence[float], like: Array) -> Array:
    """``values`` as an array or tensor of ``like``'s kind, dtype and device."""
    if isinstance(like, Tensor):
        return torch.tensor(values, dtype=like.dtype, device=like.device)
    return np.asarray(values, dtype=like.dtype)


def _where(mask: Array, a: Array, b: Array) -> Array:
    """``a`` where ``mask`` (its dimensions first, broadcast over the rest), else ``b``."""
    mask = mask.reshape(*mask.shape, *([1] * (a.ndim - mask.ndim)))
    return torch.where(mask, a, b) if isinstance(a, Tensor) else np.where(mask, a, b)


def _point_signs(cov: Array, sign: Sequence[float]) -> Array:
    """The diagonal of ``D`` for ``cov (*, N, 3, 3)`` (``sign``) or ``(*, 3N, 3N)`` (tiled)."""
    size = cov.shape[-1]
    if cov.ndim < 2 or cov.shape[-2] != size or size % JOINT_DIM:
        raise ValueError(f"cov must have shape (*, N, 3, 3) or (*, 3N, 3N), got {tuple(cov.shape)}")
    return _like(tuple(sign) * (size // JOINT_DIM), cov)


def flip_covariance(cov: Array, sign: Sequence[float]) -> Array:
    """``D Sigma D`` for covariances of points whose axes are scaled by ``sign``.

    Args:
        cov: ``(*, N, 3, 3)`` per-point blocks or ``(*, 3N, 3N)`` point-major covariance.
        sign: ``(3,)`` the diagonal of the per-point ``D`` (entries +-1).

    Returns:
        ``cov`` with the sign of the rows and columns of each negative axis flipped.
    """
    diagonal = _point_signs(cov, sign)
    return cov * diagonal[:, None] * diagonal[None, :]


def mirror_points_x(points: Array, left: Array | None = None) -> Array:
    """``x -> -x`` on ``points (*, N, 3)``; with a boolean ``left (*,)``, only where it is set."""
    mirrored = points * _like(MIRROR_X, points)
    return mirrored if left is None else _where(left, mirrored, points)


def flip_factor(factor: Array, sign: Sequence[float]) -> Array:
    """``D F`` for a factor ``F (*, 3N, R)`` of a point-major covariance ``F F^T`` whose
    points' axes are scaled by ``sign`` (so ``(D F) (D F)^T`` is :func:`flip_covariance` of
    ``F F^T``)."""
    size = factor.shape[-2]
    if factor.ndim < 2 or size % JOINT_DIM:
        raise ValueError(f"factor must have shape (*, 3N, R), got {tuple(factor.shape)}")
    return factor * _like(tuple(sign) * (size // JOINT_DIM), factor)[:, None]


def mirror_factor_x(factor: Array, left: Array | None = None) -> Array:
    """:func:`flip_factor` by ``diag(-1, 1, 1)`` per point; with a boolean ``left (*,)``, only
    where it is set."""
    mirrored = flip_factor(factor, MIRROR_X)
    return mirrored if left is None else _where(left, mirrored, factor)


def mirror_covariance_x(cov: Array, left: Array | None = None) -> Array:
    """``D Sigma D``, ``D = diag(-1, 1, 1)`` per point, on ``(*, N, 3, 3)`` blocks or a
    ``(*, 3N, 3N)`` covariance; with a boolean ``left (*,)``, only where it is set."""
    mirrored = flip_covariance(cov, MIRROR_X)
    return mirrored if left is None else _where(left, mirrored, cov)


def ho3d_to_handuq_points(points: Array, joints: bool = True) -> Array:
    """HO3D's ``(*, N, 3)`` points (OpenGL frame; HO3D's order when ``joints``, N = 21) in
    handuq's convention (OpenCV frame, OpenPose order). ``joints=False``: vertices or other
    points, only the frame changes."""
    if joints:
        points = points[..., list(HO3D_TO_OPENPOSE), :]
    return points * _like(OPENGL_TO_OPENCV, points)


def handuq_to_ho3d_points(points: Array, joints: bool = True) -> Array:
    """The inverse of :func:`ho3d_to_handuq_points`: handuq's convention -> HO3D's."""
    if joints:
        points = points[..., list(OPENPOSE_TO_HO3D), :]
    return points * _like(OPENGL_TO_OPENCV, points)


def _reorder_covariance(cov: Array, order: Sequence[int]) -> Array:
    """Joint ``order[k]`` of ``cov`` becomes joint ``k``, for blocks or a full covariance."""
    if cov.shape[-2:] == (JOINT_DIM, JOINT_DIM):
        return cov[..., list(order), :, :]
    dims = [JOINT_DIM * joint + axis for joint in order for axis in range(JOINT_DIM)]
    return cov[..., dims, :][..., dims]


def ho3d_to_handuq_covariance(cov: Array) -> Array:
    """HO3D's joint covariances, ``(*, 21, 3, 3)`` blocks or ``(*, 63, 63)``, in handuq's
    convention: joints reordered as :func:`ho3d_to_handuq_points`, ``D Sigma D`` with
    ``D = diag(1, -1, -1)`` per joint."""
    return flip_covariance(_reorder_covariance(cov, HO3D_TO_OPENPOSE), OPENGL_TO_OPENCV)


def handuq_to_ho3d_covariance(cov: Array) -> Array:
    """The inverse of :func:`ho3d_to_handuq_covariance`: handuq's convention -> HO3D's."""
    return flip_covariance(_reorder_covariance(cov, OPENPOSE_TO_HO3D), OPENGL_TO_OPENCV)
