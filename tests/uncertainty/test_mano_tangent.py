"""The MANO tangent-space heads against independent float64 references: autodiff and central
differences through MANO for the linearised moments, many draws through MANO for the wide ones;
their draws are hands, and the vertices get the same Gaussian as the joints."""

import math

import pytest
import torch
from head_helpers import hand_layer, random_pose

from handuq.hand.tangent import TANGENT_DIM, HandPose, monte_carlo_moments, tangent_jacobians
from handuq.topology import BONES
from handuq.uncertainty.heads import make_head
from handuq.uncertainty.heads.mano_tangent import (
    LINEAR_MAX_STD_RAD,
    STATE_DIM,
    ManoTangentGaussian,
)

F64 = torch.float64
BATCH = 3


def _scale(rotation_std: float, seed: int = 0) -> torch.Tensor:
    """``(B, 61, 61)`` a block-diagonal state scale: correlated rotations of about
    ``rotation_std`` per axis, shape offsets of 0.2, a translation of 3 mm."""
    gen = torch.Generator().manual_seed(seed)
    rot = rotation_std * (
        torch.eye(48, dtype=F64) + 0.3 * torch.randn(BATCH, 48, 48, generator=gen, dtype=F64) / 7
    )
    rot = torch.tril(rot)
    scale = torch.zeros(BATCH, STATE_DIM, STATE_DIM, dtype=F64)
    scale[:, :48, :48] = rot
    scale[:, 48:58, 48:58] = 0.2 * torch.eye(10, dtype=F64)
    scale[:, 58:, 58:] = torch.tril(0.003 * (torch.eye(3, dtype=F64) + 0.2 * torch.randn(
        BATCH, 3, 3, generator=gen, dtype=F64)))  # fmt: skip
    return scale


def _gaussian(rotation_std: float, seed: int = 0) -> ManoTangentGaussian:
    pose = random_pose(BATCH, F64, seed)
    gen = torch.Generator().manual_seed(seed + 1)
    log_var = 2 * math.log(0.002) + 0.2 * torch.randn(BATCH, 63, generator=gen, dtype=F64)
    return ManoTangentGaussian(pose.posed().joints_m, log_var, _scale(rotation_std, seed), pose)


def _extended(jacobian: torch.Tensor) -> torch.Tensor:
    """``[J, translation]``: ``(B, P, 58)`` -> ``(B, P, 61)``."""
    points = jacobian.shape[1] // 3
    translation = torch.eye(3, dtype=F64).repeat(points, 1).expand(jacobian.shape[0], -1, -1)
    return torch.cat([jacobian, translation], dim=-1)


def test_small_rotations_give_the_linearisation_through_autodiff():
    dist = _gaussian(0.5 * LINEAR_MAX_STD_RAD)
    pose = dist.pose
    joints_jac, _ = tangent_jacobians(pose.layer, pose.global_orient, pose.hand_pose, pose.betas)
    factor = _extended(joints_jac) @ dist.tangent_scale
    expected = factor @ factor.mT + torch.diag_embed(dist.log_var.exp())
    torch.testing.assert_close(dist.covariance, expected, rtol=1e-10, atol=1e-14)


def test_vertex_factor_is_the_state_scale_through_central_differences():
    dist = _gaussian(0.5 * LINEAR_MAX_STD_RAD, seed=3)
    pose, scale, h = dist.pose, dist.tangent_scale, 1e-5

    def vertices(state):  # (B, 61) -> (B, 2334)
        moved = pose.posed(state[:, :TANGENT_DIM]).vertices_m + state[:, None, TANGENT_DIM:]
        return moved.flatten(1)

    columns = [(vertices(h * scale[:, :, i]) - vertices(-h * scale[:, :, i])) / (2 * h)
               for i in range(STATE_DIM)]  # fmt: skip
    reference = torch.stack(columns, dim=-1)
    torch.testing.assert_close(dist.vertex_factor[..., :STATE_DIM], reference, rtol=0, atol=1e-9)
    assert dist.vertex_factor.shape[-1] == STATE_DIM  # no hand needed draws
    mesh = dist.vertex_gaussian(wrist_relative=False)
    assert mesh.mean.shape == (BATCH, 778, 3)
    torch.testing.assert_close(mesh.mean, pose.posed().vertices_m)
    noise = dist.log_var.exp().mean(-1, keepdim=True)
    variance = reference.square().sum(-1) + noise
    torch.testing.assert_close(mesh.variance, variance, rtol=1e-8, atol=1e-14)

    # relative to the wrist: v - w moves by (V_v - V_w) x, plus its own and the wrist's noise
    relative = dist.vertex_gaussian()
    wrist = pose.posed().joints_m[:, :1]
    torch.testing.assert_close(relative.mean, pose.posed().vertices_m - wrist)
    rows = torch.tensor([3 * v + c for v in (0, 120, 500, 777) for c in range(3)])
    wrist_factor = dist.joint_factor[:, :3].repeat(1, 4, 1)
    moved = reference[:, rows] - wrist_factor
    wrist_noise = torch.diag_embed(dist.log_var.exp()[:, :3]).repeat(1, 4, 4)
    expected = moved @ moved.mT + wrist_noise + noise[..., None] * torch.eye(12, dtype=F64)
    got = relative.cov_factor[:, rows] @ relative.cov_factor[:, rows].mT + torch.diag_embed(
        relative.log_var.exp()[:, rows])  # fmt: skip
    torch.testing.assert_close(got, expected, rtol=1e-7, atol=1e-13)


def test_wide_rotations_give_the_second_moment_of_draws_through_mano():
    """At 0.3 rad per axis the linearisation is off; the Gaussian holds the draws' second
    moment about the posed hand (128 fixed draws), here against 8,000 draws."""
    dist = _gaussian(0.3, seed=5)
    pose, scale = dist.pose, dist.tangent_scale
    cov_delta = scale[:, :TANGENT_DIM, :TANGENT_DIM] @ scale[:, :TANGENT_DIM, :TANGENT_DIM].mT
    mean, cov = monte_carlo_moments(
        pose.layer, pose.global_orient, pose.hand_pose, pose.betas, cov_delta, 8_000,
        generator=torch.Generator().manual_seed(0),
    )  # fmt: skip
    shift = mean - pose.posed().joints_m.flatten(1)
    translation = scale[:, TANGENT_DIM:, TANGENT_DIM:] @ scale[:, TANGENT_DIM:, TANGENT_DIM:].mT
    second = cov + shift[:, :, None] * shift[:, None] + translation.repeat(1, 21, 21)
    moments = dist.joint_factor @ dist.joint_factor.mT
    trace_ratio = torch.diagonal(moments, dim1=-2, dim2=-1).sum(-1) / torch.diagonal(
        second, dim1=-2, dim2=-1).sum(-1)  # fmt: skip
    assert ((trace_ratio > 0.93) & (trace_ratio < 1.07)).all(), trace_ratio
    linear = _extended(pose.joint_jacobian()) @ scale
    linear_ratio = (linear.square().sum((-2, -1)) / torch.diagonal(second, dim1=-2, dim2=-1)
                    .sum(-1))  # fmt: skip
    assert ((linear_ratio - 1).abs() > 0.1).all(), linear_ratio  # it misses the draws here
    again = _gaussian(0.3, seed=5)  # the moments' draws are fixed
    torch.testing.assert_close(again.covariance, dist.covariance, rtol=0, atol=0)


def test_draws_are_hands_whose_bones_change_only_with_the_shape():
    dist = _gaussian(0.2, seed=7)
    scale = dist.tangent_scale.clone()
    scale[:, 48:58, 48:58] = 0.0  # no shape offset: every draw has the predicted bones
    rigid = ManoTangentGaussian(dist.mean, dist.log_var, scale, dist.pose)
    joints, vertices = rigid.hands((50,), generator=torch.Generator().manual_seed(0))
    assert joints.shape == (50, BATCH, 21, 3) and vertices.shape == (50, BATCH, 778, 3)

    def lengths(points):
        return torch.stack([(points[..., c, :] - points[..., p, :]).norm(dim=-1)
                            for p, c in BONES], dim=-1)  # fmt: skip

    hand_spread = lengths(joints).std(0)
    gaussian_spread = lengths(rigid.rsample((50,), generator=torch.Generator().manual_seed(0)))
    tip = torch.tensor([child in (4, 8, 12, 16, 20) for _, child in BONES])
    assert hand_spread[..., ~tip].max() < 1e-12  # MANO's own joints: rigid bones
    # a fingertip is a skinned vertex, blended over two joints: its bone bends by a little
    assert hand_spread[..., tip].max() < 0.03 * gaussian_spread.std(0).mean()
    assert joints.std(0).mean() > 5e-3  # the hands do move
    # and the vertices are those of the same hands
    out = rigid.pose.posed()
    assert (vertices - out.vertices_m).norm(dim=-1).mean() > 1e-3


def test_head_needs_the_poses_and_its_gradient_reaches_them():
    head = make_head("mano_tangent", 8, regress_mean=False).double()
    features = torch.randn(2, 8, dtype=F64)
    pose = random_pose(2, F64)
    orient = pose.global_orient.clone().requires_grad_(True)
    pose = HandPose(hand_layer(F64), orient, pose.hand_pose, pose.betas)
    mean = pose.posed().joints_m.detach()
    with pytest.raises(ValueError, match="pose: the mano_tangent head needs 2 MANO poses"):
        head(features, mean)
    _, dist = head(features, mean, pose)
    target = mean + 0.003
    dist.log_prob(target).sum().backward(retain_graph=True)
    assert orient.grad is not None and orient.grad.abs().sum() > 0
    orient.grad = None
    dist.detach_mean().log_prob(target).sum().backward()
    assert orient.grad is None


@pytest.mark.parametrize("kind", ["mano_tangent", "mano_tangent_full"])
def test_fresh_heads_start_from_independent_rotations_of_their_initial_std(kind):
    head = make_head(kind, 8, regress_mean=False).double()
    scale = head.tangent_scale(torch.zeros(2, 8, dtype=F64))
    expected = torch.diag(torch.cat([torch.full((48,), 0.03), torch.full((10,), 0.3),
                                     torch.full((3,), 0.005)]).to(F64))  # fmt: skip
    torch.testing.assert_close(scale, expected.expand(2, -1, -1))


def test_tree_scale_follows_manos_kinematic_tree():
    """omega_k = A_k omega_p + C_k e_k: a joint's rows of L are its link times its parent's,
    plus its own block."""
    head = make_head("mano_tangent", 8, regress_mean=False).double()
    with torch.no_grad():
        for layer in (head.rotation_link, head.rotation_offdiag):
            layer.bias.normal_(0.0, 0.3)
    scale = head.tangent_scale(torch.zeros(1, 8, dtype=F64))[0, :48, :48]
    links = head.rotation_link.bias.reshape(15, 3, 3)
    from handuq.topology import MANO_PARENTS

    for k, parent in enumerate(MANO_PARENTS):
        if parent < 0:
            continue
        own = scale[3 * k : 3 * k + 3] - links[k - 1] @ scale[3 * parent : 3 * parent + 3]
        torch.testing.assert_close(own[:, : 3 * k], torch.zeros(3, 3 * k, dtype=F64))
        assert (torch.diagonal(own[:, 3 * k : 3 * k + 3]) > 0).all()
    assert torch.equal(scale, torch.tril(scale))


def test_the_energy_scores_draws_are_hands_with_the_gaussians_moments():
    """Near the linear regime the score's draws (MANO hands plus the joint noise) have the
    Gaussian's mean and covariance; they are not the Gaussian's own draws."""
    scale = _scale(0.01, seed=9)
    pose = random_pose(BATCH, F64, 9)
    log_var = torch.full((BATCH, 63), 2 * math.log(0.002), dtype=F64)
    dist = ManoTangentGaussian(pose.posed().joints_m, log_var, scale, pose)
    n = 4000
    draws = dist.score_draws(n, torch.Generator().manual_seed(3)).reshape(n, BATCH, 63)
    centred = draws - draws.mean(0)
    empirical = torch.einsum("nbi,nbj->bij", centred, centred) / (n - 1)
    cov = dist.covariance
    var = torch.diagonal(cov, dim1=-2, dim2=-1)
    stderr = torch.sqrt((var.unsqueeze(-1) * var.unsqueeze(-2) + cov.square()) / n)
    assert ((empirical - cov).abs() <= 6 * stderr).all()
    assert ((draws.mean(0) - dist.flat_mean).abs() <= 6 * torch.sqrt(var / n)).all()


def test_the_export_path_draws_every_hand_and_picks_the_same_factor(monkeypatch):
    """Under ``torch.export`` no branch on the predicted values: every hand is drawn and
    ``torch.where`` keeps each hand's own regime, so a batch of one linear and two wide hands
    gets the eager factor (its 61 linear columns padded with zeros)."""
    from handuq.uncertainty.heads.mano_tangent import state_factor

    scale = _scale(2.0 * LINEAR_MAX_STD_RAD, seed=4)
    scale[0, :48, :48] *= 0.2  # hand 0 in the linear regime
    pose = random_pose(BATCH, F64, 4)
    eager = state_factor(pose, scale)
    assert eager.shape[-1] == 128 and (eager[0, :, STATE_DIM:] == 0).all()
    assert (eager[1:, :, STATE_DIM:] != 0).any()
    monkeypatch.setattr(torch.compiler, "is_exporting", lambda: True)
    torch.testing.assert_close(state_factor(pose, scale), eager, rtol=0, atol=1e-15)
