"""Reading a head out as the pose model does: a head that needs MANO poses gets some."""

from __future__ import annotations

import functools

import torch

from handuq.hand import HandLayer, build_hand_layer
from handuq.hand.tangent import HandPose, so3_exp
from handuq.uncertainty.gaussian import JointGaussian
from handuq.uncertainty.heads import UncertaintyHead


@functools.cache
def hand_layer(dtype: torch.dtype = torch.float64) -> HandLayer:
    """The procedural hand in ``dtype`` (built once)."""
    return build_hand_layer(None).to(dtype)


def random_pose(batch: int, dtype: torch.dtype = torch.float64, seed: int = 0) -> HandPose:
    """``batch`` MANO poses with rotations of about 0.3 rad per axis and shapes of 0.5."""
    gen = torch.Generator().manual_seed(seed)
    orient = so3_exp(0.3 * torch.randn(batch, 1, 3, generator=gen, dtype=torch.float64))
    pose = so3_exp(0.3 * torch.randn(batch, 15, 3, generator=gen, dtype=torch.float64))
    betas = 0.5 * torch.randn(batch, 10, generator=gen, dtype=torch.float64)
    return HandPose(hand_layer(dtype), orient.to(dtype), pose.to(dtype), betas.to(dtype))


def read_out(
    head: UncertaintyHead, features: torch.Tensor, mean: torch.Tensor | None = None
) -> tuple[torch.Tensor, JointGaussian | None]:
    """``head(features, mean)``, with poses of the features' batch and dtype where the head
    ``needs_pose``."""
    pose = None
    if head.needs_pose:
        pose = random_pose(features.shape[0], features.dtype)
    return head(features, mean, pose)
