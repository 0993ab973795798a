"""HaMeR's deterministic losses against a float64 per-sample loop, and the discriminator layout."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import torch
from scipy.spatial.transform import Rotation

from handuq.models import ModelOutput
from handuq.training.config import LossConfig
from handuq.training.pose_losses import (
    PoseDiscriminator,
    deterministic_losses,
    discriminator_loss,
    generator_adversarial_loss,
)

REFERENCE = Path("/work/shared/reference/hamer_state_dict_shapes.json")


def _case(batch_size: int = 3, seed: int = 0):
    g = torch.Generator().manual_seed(seed)
    rand = lambda *s: torch.randn(*s, generator=g, dtype=torch.float64)  # noqa: E731
    rotmats = torch.from_numpy(Rotation.random(batch_size * 16, random_state=seed).as_matrix())
    output = ModelOutput(
        joints_m=rand(batch_size, 21, 3) * 0.05,
        vertices_m=rand(batch_size, 778, 3),
        joints_2d_crop=rand(batch_size, 21, 2) * 0.2,
        cam=rand(batch_size, 3),
        cam_t=rand(batch_size, 3),
        global_orient=rotmats[:batch_size].reshape(batch_size, 1, 3, 3),
        hand_pose=rotmats[batch_size:].reshape(batch_size, 15, 3, 3)[:, :15],
        betas=rand(batch_size, 10),
        distribution=None,
    )
    batch = {
        "joints_m": rand(batch_size, 21, 3) * 0.05 + torch.tensor([0.0, 0.0, 0.6]),
        "joints_2d_crop": rand(batch_size, 21, 2) * 0.2,
        "mano_global_orient": rand(batch_size, 3),
        "mano_hand_pose": rand(batch_size, 45) * 0.3,
        "mano_betas": rand(batch_size, 10),
        "mask_joints_3d": (torch.rand(batch_size, 21, generator=g) > 0.3).double(),
        "mask_joints_2d": (torch.rand(batch_size, 21, generator=g) > 0.3).double(),
        "has_mano": torch.tensor([1.0, 0.0, 1.0][:batch_size], dtype=torch.float64),
    }
    return output, batch


def _naive(output, batch, w: LossConfig) -> dict[str, float]:
    """HaMeR's compute_loss written per hand, per joint, with scipy rotations."""
    terms = dict.fromkeys(
        ("keypoints_3d", "keypoints_2d", "global_orient", "hand_pose", "betas"), 0.0
    )
    for b in range(output.joints_m.shape[0]):
        pred3, gt3 = output.joints_m[b].numpy(), batch["joints_m"][b].numpy()
        for j in range(21):
            diff = (pred3[j] - pred3[0]) - (gt3[j] - gt3[0])
            terms["keypoints_3d"] += batch["mask_joints_3d"][b, j].item() * np.abs(diff).sum()
            diff2 = output.joints_2d_crop[b, j].numpy() - batch["joints_2d_crop"][b, j].numpy()
            terms["keypoints_2d"] += batch["mask_joints_2d"][b, j].item() * np.abs(diff2).sum()
        has = batch["has_mano"][b].item()
        gt_orient = Rotation.from_rotvec(batch["mano_global_orient"][b].numpy()).as_matrix()
        terms["global_orient"] += (
            has * ((output.global_orient[b, 0].numpy() - gt_orient) ** 2).sum()
        )
        for k in range(15):
            gt_pose = Rotation.from_rotvec(batch["mano_hand_pose"][b, 3 * k : 3 * k + 3].numpy())
            diff = output.hand_pose[b, k].numpy() - gt_pose.as_matrix()
            terms["hand_pose"] += has * (diff**2).sum()
        terms["betas"] += has * ((output.betas[b] - batch["mano_betas"][b]).numpy() ** 2).sum()
    terms["loss"] = sum(getattr(w, k) * v for k, v in terms.items())
    return terms


def test_matches_the_per_hand_reference():
    output, batch = _case()
    weights = LossConfig()
    got = deterministic_losses(output, batch, weights)
    expected = _naive(output, batch, weights)
    assert set(got) == set(expected)
    for name, value in expected.items():
        assert got[name].item() == pytest.approx(value, rel=1e-9, abs=1e-12), name


def test_the_betas_term_reads_its_own_flag():
    """HaMeR's tars flag the shape apart from the pose (``has_betas``; with BETAS_REG every hand
    has it): the betas term follows ``has_betas``, the rotation terms ``has_mano``; without the
    key both follow ``has_mano``. Catches the betas term gated by ``has_mano`` alone."""
    output, batch = _case()
    flagged = dict(batch, has_betas=torch.tensor([0.0, 1.0, 1.0], dtype=torch.float64))
    got = deterministic_losses(output, flagged, LossConfig())
    plain = deterministic_losses(output, batch, LossConfig())
    squared = ((output.betas - batch["mano_betas"]) ** 2).sum(-1)
    assert got["betas"].item() == pytest.approx(squared[1:].sum().item(), rel=1e-12)
    assert plain["betas"].item() == pytest.approx((squared[0] + squared[2]).item(), rel=1e-12)
    for name in ("global_orient", "hand_pose"):
        assert got[name].item() == plain[name].item()


def test_summed_over_the_batch_not_averaged():
    output, batch = _case(batch_size=3)
    whole = deterministic_losses(output, batch, LossConfig())["loss"]
    parts = 0.0
    for b in range(3):
        one = ModelOutput(
            **{k: None if v is None else v[b : b + 1] for k, v in vars(output).items()}
        )
        parts += deterministic_losses(
            one, {k: v[b : b + 1] for k, v in batch.items()}, LossConfig()
        )["loss"]
    assert whole.item() == pytest.approx(parts.item(), rel=1e-12)


def test_root_relative_3d_term_ignores_a_global_translation():
    output, batch = _case()
    shifted = dict(batch, joints_m=batch["joints_m"] + torch.tensor([0.3, -0.2, 1.0]))
    a = deterministic_losses(output, batch, LossConfig())["keypoints_3d"]
    b = deterministic_losses(output, shifted, LossConfig())["keypoints_3d"]
    assert a.item() == pytest.approx(b.item(), rel=1e-12)


def test_hamer_default_weights():
    """HaMeR's LOSS_WEIGHTS, its adversarial term (0.0005 in HaMeR) off unless asked for."""
    w = LossConfig()
    got = (w.keypoints_3d, w.keypoints_2d, w.global_orient, w.hand_pose, w.betas, w.adversarial)
    assert got == (0.05, 0.01, 0.001, 0.001, 0.0005, 0.0)


def test_discriminator_names_and_shapes_match_hamer():
    reference = json.loads(REFERENCE.read_text())["hamer"]
    expected = {
        k.removeprefix("discriminator."): tuple(v)
        for k, v in reference.items()
        if k.startswith("discriminator.")
    }
    got = {k: tuple(v.shape) for k, v in PoseDiscriminator().state_dict().items()}
    assert got == expected


def test_discriminator_scores_and_least_squares_losses():
    disc = PoseDiscriminator()
    pose = torch.eye(3).expand(4, 15, 3, 3)
    scores = disc(pose, torch.zeros(4, 10))
    assert scores.shape == (4, 17)  # 15 joints, shape, everything
    fake = torch.tensor([[0.5, 2.0], [1.0, 0.0]])
    real = torch.tensor([[1.5, 1.0], [0.0, 1.0]])
    assert generator_adversarial_loss(fake).item() == pytest.approx((0.25 + 1 + 0 + 1) / 2)
    assert discriminator_loss(fake, real).item() == pytest.approx(
        (0.25 + 4 + 1 + 0) / 2 + (0.25 + 0 + 1 + 0) / 2
    )
