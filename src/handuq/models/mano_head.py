"""HaMeR's MANO regressor: decoded token -> MANO pose, shape and weak-perspective camera.

Parameter names follow HaMeR's ``mano_head``: ``transformer`` (the decoder), the readouts
``decpose`` (16 joints x 6-D), ``decshape`` (10 betas) and ``deccam`` (3), and the buffers
``init_hand_pose``, ``init_betas``, ``init_cam`` that the readouts are offsets from.

Convention:
    HaMeR runs one pass of iterative error feedback (``IEF_ITERS: 1``) with a constant zero
    query, so the prediction is exactly ``readout(token) + init``; further passes would add
    the same offset again, and are not offered.
    Without HaMeR's ``mano_mean_params.npz`` the initial values are built as HaMeR built
    them: the wrist unrotated and the 15 finger joints at the hand model's ``hands_mean``
    (HaMeR's mean pose is MANO's ``hands_mean``), as 6-D; zero betas; and the camera
    ``INIT_CAM``: scale ``s = 4`` (a hand about 0.2 m across then spans 0.4 of the crop, since
    a point ``x`` metres from the camera axis lands ``s * x / 2`` crop widths from the centre)
    and no offset. Imported checkpoints bring HaMeR's own buffers.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import nn

from handuq.models.decoder import TransformerDecoder
from handuq.models.rotation import (
    IDENTITY_ROT6D,
    axis_angle_to_rotmat,
    rot6d_to_rotmat,
    rotmat_to_rot6d,
)
from handuq.topology import NUM_BETAS, NUM_HAND_POSE_JOINTS, NUM_MANO_JOINTS

__all__ = ["CAM_DIM", "INIT_CAM", "ROT6D_DIM", "ManoHead", "ManoParams", "mean_pose_rot6d"]

ROT6D_DIM = 6
CAM_DIM = 3  # weak-perspective (s, tx, ty)
INIT_CAM = (4.0, 0.0, 0.0)
READOUT_INIT_GAIN = 0.01  # HaMeR's INIT_DECODER_XAVIER gain; with zero biases a fresh head
# starts at the mean parameters


def mean_pose_rot6d(hands_mean: torch.Tensor | None = None) -> torch.Tensor:
    """``(16 * 6,)`` initial pose: unrotated wrist, then ``hands_mean (45,)`` (axis-angle of
    the 15 finger joints; ``None``: unrotated) as 6-D rotations."""
    wrist = torch.tensor(IDENTITY_ROT6D)
    if hands_mean is None:
        return wrist.repeat(NUM_MANO_JOINTS)
    rotmats = axis_angle_to_rotmat(hands_mean.detach().double().reshape(NUM_HAND_POSE_JOINTS, 3))
    fingers = rotmat_to_rot6d(rotmats).to(wrist.dtype)
    return torch.cat([wrist, fingers.flatten()])


@dataclass(frozen=True)
class ManoParams:
    """MANO parameters as rotation matrices, and the weak-perspective camera.

    Attributes:
        global_orient: ``(B, 1, 3, 3)`` wrist rotation.
        hand_pose: ``(B, 15, 3, 3)`` rotations of the 15 finger joints.
        betas: ``(B, 10)`` shape coefficients.
        cam: ``(B, 3)`` weak-perspective ``(s, tx, ty)``, ``tx, ty`` in metres.
    """

    global_orient: torch.Tensor
    hand_pose: torch.Tensor
    betas: torch.Tensor
    cam: torch.Tensor


class ManoHead(nn.Module):
    """``context (B, N, context_dim)`` -> :class:`ManoParams` through one decoder token.

    Args:
        decoder: the transformer decoder (``transformer``); ``dim`` its token width.
        init_hand_pose: ``(96,)`` initial 6-D pose (default: :func:`mean_pose_rot6d`).
    """

    def __init__(
        self, decoder: TransformerDecoder, dim: int, init_hand_pose: torch.Tensor | None = None
    ) -> None:
        super().__init__()
        self.transformer = decoder
        self.decpose = nn.Linear(dim, NUM_MANO_JOINTS * ROT6D_DIM)
        self.decshape = nn.Linear(dim, NUM_BETAS)
        self.deccam = nn.Linear(dim, CAM_DIM)
        for readout in (self.decpose, self.decshape, self.deccam):
            nn.init.xavier_uniform_(readout.weight, gain=READOUT_INIT_GAIN)
            nn.init.zeros_(readout.bias)
        init_pose = mean_pose_rot6d() if init_hand_pose is None else init_hand_pose
        self.register_buffer("init_hand_pose", init_pose.reshape(1, NUM_MANO_JOINTS * ROT6D_DIM))
        self.register_buffer("init_betas", torch.zeros(1, NUM_BETAS))
        self.register_buffer("init_cam", torch.tensor(INIT_CAM)[None])

    def forward(self, context: torch.Tensor) -> ManoParams:
        token = self.transformer(context)
        rot6d = self.decpose(token) + self.init_hand_pose
        rotmat = rot6d_to_rotmat(rot6d.unflatten(-1, (NUM_MANO_JOINTS, ROT6D_DIM)))
        return ManoParams(
            global_orient=rotmat[:, :1],
            hand_pose=rotmat[:, 1:],
            betas=self.decshape(token) + self.init_betas,
            cam=self.deccam(token) + self.init_cam,
        )
