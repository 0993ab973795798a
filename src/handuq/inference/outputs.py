"""The model's output as 3-D hands: the one path from a forward pass to joints, vertices and
covariances in float64, shared by ``handuq predict`` (:mod:`.images`), ``handuq infer``
(:mod:`.datasets`) and ``handuq track``.

Convention:
    The crop geometry (``box_center_px``, ``box_size_px``, ``K``) is that of the image the
    network's crop was cut from, *as the network saw it*: for a left hand, the full image
    mirrored (``x -> W - 1 - x``, so ``c_x -> W - 1 - c_x``), as :mod:`handuq.data.dataset`
    describes its samples. The crop camera becomes the translation ``cam_t_m`` in that frame
    (:func:`handuq.geometry.cam_crop_to_full`), and every output of a left hand is mirrored
    back (``x -> -x`` on points and on ``cam_t_m``, ``D Sigma D`` on covariances), so the
    results describe the original image. Joint order is unchanged.

Numerics:
    The distribution is cast to float64 *before* any covariance is formed
    (:meth:`~handuq.uncertainty.gaussian.JointGaussian.to`): a precision factor's
    inverse in float32 keeps only about ``c^2 * 6e-8`` of its digits (condition number ``c``;
    about 5e6 for the kinematic tree), and anything that inverts the covariance again (the
    Mahalanobis distance, the log-determinant, the video fusion) needs the float64 one.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch

from handuq.geometry import (
    cam_crop_to_full,
    mirror_covariance_x,
    mirror_factor_x,
    mirror_points_x,
)
from handuq.models.hamer import ModelOutput

__all__ = ["HandArrays", "hands_from_output", "mirrored_crop_geometry"]


@dataclass
class HandArrays:
    """``B`` hands as float64 tensors, each on its own side, in the full image's camera frame.

    Attributes:
        joints_m: ``(B, 21, 3)`` model joints plus ``cam_t_m``; vertices_m: ``(B, 778, 3)``.
        cam_t_m: ``(B, 3)`` the crop camera's translation (metres).
        joint_cov_m2: ``(B, 21, 3, 3)`` per-joint covariance blocks, or ``None`` (a model
            without an uncertainty head).
        uncertainty_m2: ``(B, 21)`` the trace of each block, or ``None``.
        cov_m2: ``(B, 63, 63)`` the full covariance when asked for, else ``None``.
        vertex_cov_m2: ``(B, 778, 3, 3)`` each vertex's covariance relative to the wrist, for
            a head with a vertex Gaussian (the MANO tangent heads), else ``None``.
        vertex_factor_m: ``(B, 2334, R)`` that Gaussian's factor and vertex_noise_m2 ``(B,)``
            its isotropic noise (``Sigma = F F^T + s^2 I``), when the full covariance is
            asked for, else ``None``.
    """

    joints_m: torch.Tensor
    vertices_m: torch.Tensor
    cam_t_m: torch.Tensor
    joint_cov_m2: torch.Tensor | None
    uncertainty_m2: torch.Tensor | None
    cov_m2: torch.Tensor | None
    vertex_cov_m2: torch.Tensor | None = None
    vertex_factor_m: torch.Tensor | None = None
    vertex_noise_m2: torch.Tensor | None = None


def hands_from_output(
    output: ModelOutput,
    box_center_px: torch.Tensor,
    box_size_px: torch.Tensor,
    K: torch.Tensor,
    is_right: torch.Tensor,
    full_covariance: bool = False,
) -> HandArrays:
    """The hands of one forward pass (see the module's convention for the frames).

    Args:
        output: the model's output for ``B`` crops.
        box_center_px: ``(B, 2)`` crop centres; box_size_px: ``(B,)`` crop sides; ``K``:
            ``(B, 3, 3)``; all in the frame the network saw (mirrored for left hands).
        is_right: ``(B,)`` boolean (or 0/1) side of each hand.
        full_covariance: also form the ``(B, 63, 63)`` covariance.
    """
    device = output.joints_m.device
    f64 = {"dtype": torch.float64, "device": device}
    left = ~torch.as_tensor(is_right, device=device).bool()
    cam_t = cam_crop_to_full(
        output.cam.to(**f64),
        torch.as_tensor(box_center_px).to(**f64),
        torch.as_tensor(box_size_px).to(**f64),
        torch.as_tensor(K).to(**f64),
    )
    joints = mirror_points_x(output.joints_m.to(**f64) + cam_t[:, None], left)
    vertices = mirror_points_x(output.vertices_m.to(**f64) + cam_t[:, None], left)
    cam_t = mirror_points_x(cam_t[:, None], left)[:, 0]
    joint_cov = uncertainty = cov = None
    vertex_cov = vertex_factor = vertex_noise = None
    if output.distribution is not None:
        distribution = output.distribution.to(torch.float64)
        joint_cov = mirror_covariance_x(distribution.joint_covariance, left)
        uncertainty = torch.diagonal(joint_cov, dim1=-2, dim2=-1).sum(-1)
        if full_covariance:
            cov = mirror_covariance_x(distribution.covariance, left)
        mesh = distribution.vertex_gaussian()
        if mesh is not None:
            vertex_cov = mirror_covariance_x(mesh.joint_covariance, left)
            if full_covariance:
                vertex_factor = mirror_factor_x(mesh.cov_factor, left)
                vertex_noise = mesh.log_var[:, 0].exp()
    return HandArrays(
        joints, vertices, cam_t, joint_cov, uncertainty, cov, vertex_cov, vertex_factor,
        vertex_noise,
    )  # fmt: skip


def mirrored_crop_geometry(
    box_center_px: torch.Tensor, K: torch.Tensor, width_px: torch.Tensor, is_right: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor]:
    """``(box_center_px (B, 2), K (B, 3, 3))`` of crops cut from the original images
    (``width_px (B,)``) as the network saw them: for left hands, ``x -> W - 1 - x`` on the
    centre and ``c_x -> W - 1 - c_x`` in ``K`` (the input :func:`hands_from_output` takes)."""
    left = ~torch.as_tensor(is_right, device=box_center_px.device).bool()
    flipped_x = (width_px - 1.0) - box_center_px[:, 0]
    center = box_center_px.clone()
    center[:, 0] = torch.where(left, flipped_x, box_center_px[:, 0])
    K = K.clone()
    K[:, 0, 2] = torch.where(left, (width_px - 1.0) - K[:, 0, 2], K[:, 0, 2])
    return center, K
