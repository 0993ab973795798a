"""MANO's tangent space (``handuq.hand.tangent``): the exponential map against SciPy, the
exact Jacobian against central differences in float64, and the linearised covariance against
the draws' own (Monte Carlo) moments: equal for small rotations, apart for large ones."""

import dataclasses

import numpy as np
import pytest
import torch
from scipy.spatial.transform import Rotation

from handuq.hand import HandLayer, procedural_mano
from handuq.hand.tangent import (
    TANGENT_DIM,
    linearised_covariance,
    monte_carlo_moments,
    perturbed,
    so3_exp,
    tangent_jacobians,
)


@pytest.fixture(scope="module")
def hands():
    """A float64 hand layer and three posed hands (rotation matrices). The procedural hand has
    no pose correctives; real MANO has, so this one gets random ones (a few mm per radian)."""
    rng = np.random.default_rng(0)
    mano = procedural_mano()
    posedirs = rng.normal(0.0, 2e-3, mano.posedirs.shape)
    layer = HandLayer(dataclasses.replace(mano, posedirs=posedirs)).double()
    rotvecs = rng.normal(0.0, 0.4, (3, 16, 3))
    rotations = torch.from_numpy(Rotation.from_rotvec(rotvecs.reshape(-1, 3)).as_matrix())
    rotations = rotations.reshape(3, 16, 3, 3)
    betas = torch.from_numpy(rng.normal(0.0, 1.0, (3, 10)))
    return layer, rotations[:, :1], rotations[:, 1:], betas


def test_the_exponential_map_is_scipys_at_every_size():
    angles = np.array([0.0, 1e-9, 1e-5, 1e-3, 0.3, 1.5, 3.0])
    axes = np.random.default_rng(1).normal(size=(len(angles), 3))
    omega = axes / np.linalg.norm(axes, axis=1, keepdims=True) * angles[:, None]
    got = so3_exp(torch.from_numpy(omega)).numpy()
    np.testing.assert_allclose(got, Rotation.from_rotvec(omega).as_matrix(), atol=1e-14)


def test_no_delta_is_the_posed_hand(hands):
    layer, orient, pose, betas = hands
    zero = torch.zeros(3, TANGENT_DIM, dtype=torch.float64)
    moved = perturbed(layer, orient, pose, betas, zero)
    posed = layer(orient, pose, betas)
    assert torch.equal(moved.joints_m, posed.joints_m)
    assert torch.equal(moved.vertices_m, posed.vertices_m)


def test_the_jacobian_is_the_central_differences(hands):
    layer, orient, pose, betas = hands
    joints_jac, vertices_jac = tangent_jacobians(layer, orient, pose, betas)
    assert joints_jac.shape == (3, 63, TANGENT_DIM)
    assert vertices_jac.shape == (3, 2334, TANGENT_DIM)
    step = 1e-6
    basis = torch.eye(TANGENT_DIM, dtype=torch.float64)
    for hand in range(3):

        def posed(delta, hand=hand):
            out = perturbed(layer, orient[hand : hand + 1].expand(TANGENT_DIM, -1, -1, -1),
                            pose[hand : hand + 1].expand(TANGENT_DIM, -1, -1, -1),
                            betas[hand : hand + 1].expand(TANGENT_DIM, -1), delta)  # fmt: skip
            return torch.cat([out.joints_m.flatten(1), out.vertices_m.flatten(1)], dim=1)

        numeric = ((posed(step * basis) - posed(-step * basis)) / (2 * step)).T
        exact = torch.cat([joints_jac[hand], vertices_jac[hand]])
        assert (exact - numeric).abs().max() <= 1e-7 * numeric.abs().max()


def test_the_shape_moves_bones_and_the_rotations_do_not(hands):
    """Every draw is a hand: turning the joints keeps every bone between MANO joints at its
    length (to first order; the fingertips are skinned vertices, which skinning weights and
    MANO's pose correctives move)."""
    from handuq.topology import BONES, JOINT_NAMES

    tips = {j for j, name in enumerate(JOINT_NAMES) if name.endswith("_tip")}

    layer, orient, pose, betas = hands
    joints_jac, _ = tangent_jacobians(layer, orient, pose, betas)
    joints = layer(orient, pose, betas).joints_m
    jac = joints_jac.reshape(3, 21, 3, TANGENT_DIM)
    for parent, child in (bone for bone in BONES if bone[1] not in tips):
        bone = joints[:, child] - joints[:, parent]  # (3, 3)
        # d|bone|/d delta = bone^T (J_child - J_parent) / |bone|
        rate = torch.einsum("bi,bid->bd", bone, jac[:, child] - jac[:, parent])
        rate = rate / bone.norm(dim=1, keepdim=True)
        assert rate[:, :48].abs().max() < 1e-9  # the 16 rotations
    assert rate[:, 48:].abs().max() > 1e-4  # the shape does


@pytest.mark.parametrize(("degrees", "agrees"), [(0.5, True), (30.0, False)])
def test_the_linearised_covariance_holds_for_small_rotations_only(hands, degrees, agrees):
    layer, orient, pose, betas = hands[0], hands[1][:1], hands[2][:1], hands[3][:1]
    cov = torch.zeros(1, TANGENT_DIM, TANGENT_DIM, dtype=torch.float64)
    cov[:, :48, :48] = np.deg2rad(degrees) ** 2 * torch.eye(48, dtype=torch.float64)
    cov[:, 48:, 48:] = 1e-6 * torch.eye(10, dtype=torch.float64)
    joints_jac, _ = tangent_jacobians(layer, orient, pose, betas)
    linear = linearised_covariance(joints_jac, cov)
    generator = torch.Generator().manual_seed(0)
    mean, sampled = monte_carlo_moments(layer, orient, pose, betas, cov, 2000, generator)
    posed = layer(orient, pose, betas).joints_m.flatten(1)
    trace_ratio = float(
        sampled.diagonal(dim1=1, dim2=2).sum() / linear.diagonal(dim1=1, dim2=2).sum()
    )
    shift_m = float((mean - posed).reshape(21, 3).norm(dim=1).mean())
    spread_m = float(linear.diagonal(dim1=1, dim2=2).sum().sqrt())
    if agrees:  # within the Monte Carlo error of 2,000 draws
        assert abs(trace_ratio - 1) < 0.08 and shift_m < 0.05 * spread_m, (trace_ratio, shift_m)
    else:  # the draws' mean leaves the posed hand, their spread is not J Sigma J^T
        assert abs(trace_ratio - 1) > 0.1 or shift_m > 0.2 * spread_m, (trace_ratio, shift_m)


def test_a_rotation_turns_its_joint_in_the_joints_own_frame(hands):
    """``R_k <- R_k exp([omega_k]_x)``, as documented: here for the wrist and the index PIP."""
    layer, orient, pose, betas = hands
    omega = torch.tensor([0.2, -0.5, 0.3], dtype=torch.float64)
    turn = torch.from_numpy(Rotation.from_rotvec(omega.numpy()).as_matrix())
    for joint in (0, 2):
        delta = torch.zeros(3, TANGENT_DIM, dtype=torch.float64)
        delta[:, 3 * joint : 3 * joint + 3] = omega
        rotations = torch.cat([orient, pose], dim=1).clone()
        rotations[:, joint] = rotations[:, joint] @ turn
        expected = layer(rotations[:, :1], rotations[:, 1:], betas).joints_m
        got = perturbed(layer, orient, pose, betas, delta).joints_m
        assert (got - expected).abs().max() < 1e-12


def test_the_closed_form_joint_jacobian_is_the_autodiff_one(hands):
    """Catches a chain, a skinning weight or a pose corrective missed by ``joint_jacobian``
    (the fingertips' columns hold all three)."""
    from handuq.hand.tangent import joint_jacobian

    layer, orient, pose, betas = hands
    exact, _ = tangent_jacobians(layer, orient, pose, betas)
    fast = joint_jacobian(layer, orient, pose, betas)
    assert fast.shape == exact.shape == (3, 63, TANGENT_DIM)
    assert (fast - exact).abs().max() <= 1e-12 * exact.abs().max()


def test_the_joints_alone_are_the_layers_joints(hands):
    """``posed_joints`` skips 773 vertices; its tips still carry the skinning and the pose
    correctives (random here), so a missed term shows."""
    from handuq.hand.tangent import HandPose, posed_joints

    layer, orient, pose, betas = hands
    expected = layer(orient, pose, betas).joints_m
    got = posed_joints(layer, orient, pose, betas)
    assert (got - expected).abs().max() < 1e-14
    delta = 0.2 * torch.randn(3, TANGENT_DIM, generator=torch.Generator().manual_seed(0),
                              dtype=torch.float64)  # fmt: skip
    hand = HandPose(layer, orient, pose, betas)
    assert (hand.moved_joints(delta) - hand.posed(delta).joints_m).abs().max() < 1e-14
