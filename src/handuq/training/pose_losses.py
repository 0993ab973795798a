"""HaMeR's deterministic losses (``L_DETER`` of the paper's Eq. 7) and its pose discriminator.

Convention:
    Every term is summed over joints, coordinates *and the batch* (HaMeR's reduction, which
    its loss weights assume):

    - 3-D joints: L1 on root-relative joints (joint 0, the wrist, subtracted from each set),
      ``sum_b sum_j m3_bj |(p_bj - p_b0) - (g_bj - g_b0)|_1`` in metres, masked per joint by
      ``mask_joints_3d``; weight 0.05.
    - 2-D joints: L1 in normalised crop coordinates ([-0.5, 0.5]), masked per joint by
      ``mask_joints_2d``; weight 0.01.
    - MANO parameters: squared error on rotation matrices (global orientation 1 x 3 x 3, hand
      pose 15 x 3 x 3; the targets are converted from axis-angle) and on the 10 betas, masked
      per hand by ``has_mano``; weights 0.001, 0.001, 0.0005.
    - Adversarial (optional; weight ``adversarial``, 0 by default, HaMeR's 0.0005): least
      squares against a pose discriminator,
      ``sum_b sum_k (D(theta_b)_k - 1)^2 / B`` for the generator and
      ``sum (D(fake))^2 / B + sum (D(real) - 1)^2 / B`` for the discriminator.

The weights are those of the run config's ``loss`` section
(:class:`handuq.training.config.LossConfig`, HaMeR's ``LOSS_WEIGHTS``). The targets come from
the sample dict of :mod:`handuq.data` (``joints_m``,
``joints_2d_crop``, ``mano_global_orient``, ``mano_hand_pose``, ``mano_betas`` and the masks).
"""

from __future__ import annotations

from collections.abc import Mapping

import torch
from torch import Tensor, nn

from handuq.models.rotation import axis_angle_to_rotmat
from handuq.topology import NUM_BETAS, NUM_HAND_POSE_JOINTS
from handuq.training.config import LossConfig

__all__ = [
    "PoseDiscriminator",
    "deterministic_losses",
    "discriminator_loss",
    "generator_adversarial_loss",
    "keypoint_2d_l1",
    "keypoint_3d_l1",
    "rotmat_parameter_l2",
]


def keypoint_3d_l1(pred_joints_m: Tensor, gt_joints_m: Tensor, mask: Tensor) -> Tensor:
    """Root-relative L1 of ``(B, J, 3)`` joints, masked by ``mask (B, J)``; summed to a scalar."""
    pred = pred_joints_m - pred_joints_m[:, :1]
    gt = gt_joints_m - gt_joints_m[:, :1]
    return (mask.unsqueeze(-1) * (pred - gt).abs()).sum()


def keypoint_2d_l1(pred_crop: Tensor, gt_crop: Tensor, mask: Tensor) -> Tensor:
    """L1 of ``(B, J, 2)`` normalised crop coordinates, masked by ``mask (B, J)``; a scalar."""
    return (mask.unsqueeze(-1) * (pred_crop - gt_crop).abs()).sum()


def rotmat_parameter_l2(pred: Tensor, gt: Tensor, has_param: Tensor) -> Tensor:
    """Squared error of ``(B, ...)`` parameters, masked per hand by ``has_param (B,)``; a scalar."""
    squared = (pred - gt).pow(2).reshape(pred.shape[0], -1)
    return (has_param.reshape(-1, 1) * squared).sum()


def deterministic_losses(
    output: object, batch: Mapping[str, Tensor], weights: LossConfig
) -> dict[str, Tensor]:
    """HaMeR's supervised terms (without the adversarial one) for a model output and a batch.

    ``output`` is a :class:`handuq.models.ModelOutput` (``joints_m``, ``joints_2d_crop``,
    ``global_orient (B,1,3,3)``, ``hand_pose (B,15,3,3)``, ``betas (B,10)``). Returns the
    unweighted scalar terms ``keypoints_3d``, ``keypoints_2d``, ``global_orient``,
    ``hand_pose``, ``betas`` and their weighted sum ``loss``.
    """
    batch_size = output.joints_m.shape[0]
    dtype = output.joints_m.dtype
    has_mano = batch["has_mano"].to(dtype)
    has_betas = batch["has_betas"].to(dtype) if "has_betas" in batch else has_mano
    gt_orient = axis_angle_to_rotmat(batch["mano_global_orient"].to(dtype).reshape(-1, 1, 3))
    gt_pose = axis_angle_to_rotmat(
        batch["mano_hand_pose"].to(dtype).reshape(-1, NUM_HAND_POSE_JOINTS, 3)
    )
    terms = {
        "keypoints_3d": keypoint_3d_l1(
            output.joints_m, batch["joints_m"].to(dtype), batch["mask_joints_3d"].to(dtype)
        ),
        "keypoints_2d": keypoint_2d_l1(
            output.joints_2d_crop,
            batch["joints_2d_crop"].to(dtype),
            batch["mask_joints_2d"].to(dtype),
        ),
        "global_orient": rotmat_parameter_l2(
            output.global_orient.reshape(batch_size, 1, 3, 3), gt_orient, has_mano
        ),
        "hand_pose": rotmat_parameter_l2(
            output.hand_pose.reshape(batch_size, NUM_HAND_POSE_JOINTS, 3, 3), gt_pose, has_mano
        ),
        "betas": rotmat_parameter_l2(
            output.betas.reshape(batch_size, NUM_BETAS), batch["mano_betas"].to(dtype), has_betas
        ),
    }
    terms["loss"] = sum(getattr(weights, name) * value for name, value in terms.items())
    return terms


class PoseDiscriminator(nn.Module):
    """HaMeR's (HMR-style) MANO discriminator: one score per joint, one for the shape, one overall.

    ``forward(hand_pose (B, 15, 3, 3) rotmat, betas (B, 10)) -> (B, 17)`` scores. Layer names
    match HaMeR's checkpoints (``discriminator.D_conv1``, ``pose_out.k``, ``betas_fc1``,
    ``D_alljoints_fc1``, ...): a shared 1x1 convolution stack over each joint's 9 rotation
    entries (9 -> 32 -> 32), a linear score per joint, a 10 -> 10 -> 5 -> 1 shape branch and
    a 480 -> 1024 -> 1024 -> 1 branch over all joints' features.
    """

    def __init__(self, num_joints: int = NUM_HAND_POSE_JOINTS, width: int = 32) -> None:
        super().__init__()
        self.num_joints = num_joints
        self.D_conv1 = nn.Conv2d(9, width, kernel_size=1)
        self.D_conv2 = nn.Conv2d(width, width, kernel_size=1)
        self.pose_out = nn.ModuleList(nn.Linear(width, 1) for _ in range(num_joints))
        self.betas_fc1 = nn.Linear(NUM_BETAS, 10)
        self.betas_fc2 = nn.Linear(10, 5)
        self.betas_out = nn.Linear(5, 1)
        self.D_alljoints_fc1 = nn.Linear(width * num_joints, 1024)
        self.D_alljoints_fc2 = nn.Linear(1024, 1024)
        self.D_alljoints_out = nn.Linear(1024, 1)
        self.act = nn.ReLU()

    def forward(self, hand_pose: Tensor, betas: Tensor) -> Tensor:
        batch_size = hand_pose.shape[0]
        # (B, 15, 3, 3) -> (B, 9, 15, 1): one 9-channel "pixel" per joint
        poses = hand_pose.reshape(batch_size, self.num_joints, 9).transpose(1, 2).unsqueeze(-1)
        features = self.act(self.D_conv2(self.act(self.D_conv1(poses))))  # (B, 32, 15, 1)
        per_joint = torch.cat(
            [head(features[:, :, j, 0]) for j, head in enumerate(self.pose_out)], dim=1
        )
        shape = self.act(self.betas_fc2(self.act(self.betas_fc1(betas))))
        overall = self.act(self.D_alljoints_fc1(features.reshape(batch_size, -1)))
        overall = self.act(self.D_alljoints_fc2(overall))
        return torch.cat((per_joint, self.betas_out(shape), self.D_alljoints_out(overall)), dim=1)


def generator_adversarial_loss(scores_fake: Tensor) -> Tensor:
    """``sum (D(fake) - 1)^2 / B`` for scores ``(B, K)``: the generator's least-squares term."""
    return (scores_fake - 1.0).pow(2).sum() / scores_fake.shape[0]


def discriminator_loss(
    scores_fake: Tensor, scores_real: Tensor, real_divisor: int | None = None
) -> Tensor:
    """``sum D(fake)^2 / B + sum (D(real) - 1)^2 / R``: the discriminator's least-squares loss
    for scores ``(B, K)`` and ``(M, K)``. ``R`` is ``real_divisor``, or ``M`` when ``None``
    (the release divides by the image batch ``B`` while its mocap batch holds ``M = 2 B``);
    no real hands (``M = 0``) leave the fake part alone."""
    fake = scores_fake.pow(2).sum() / scores_fake.shape[0]
    if scores_real.shape[0] == 0:
        return fake
    return fake + (scores_real - 1.0).pow(2).sum() / (real_divisor or scores_real.shape[0])
