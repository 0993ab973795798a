"""MANO in its tangent space: small rotations of MANO's 16 joint rotations and a shape offset,
pushed through the hand layer; the exact Jacobian of joints and vertices, the linearised
covariance, and the Monte Carlo moments it approximates.

A tangent vector ``delta (B, 58)`` holds one rotation vector ``omega_k`` (rad, axis-angle) per
MANO joint ``k`` (the wrist's global orientation first, then the 15 finger joints in MANO's
order) and a shape offset ``dbeta (10,)``. It moves a pose by ``R_k <- R_k exp([omega_k]_x)``
(each parent-relative rotation turned in its own joint's frame) and ``betas <- betas + dbeta``;
every ``delta`` gives a MANO hand, whose bone lengths change only with ``dbeta``.

A Gaussian ``delta ~ N(0, Sigma)`` pushed through MANO has joints ``f(delta)``; to first order
their mean is the posed hand and their covariance ``J Sigma J^T`` with ``J = df/d delta`` at
``delta = 0`` (:func:`tangent_jacobians`, forward-mode autodiff, exact; for the joints alone
:func:`joint_jacobian` gives the same in closed form, 2.6 MANO forwards' time where autodiff
takes 235: ``benchmarks/bench_tangent.py``). How far the linearisation is from the draws' own
moments (:func:`monte_carlo_moments`) grows with the rotations' size:
``benchmarks/mano_linearisation.py`` measures it.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass

import torch
from torch import Tensor
from torch.func import jacfwd, vmap

from handuq.hand.layer import HandLayer, HandOutput
from handuq.topology import NUM_BETAS, NUM_HAND_POSE_JOINTS

__all__ = [
    "NUM_ROTATIONS",
    "HandPose",
    "TANGENT_DIM",
    "joint_jacobian",
    "linearised_covariance",
    "monte_carlo_moments",
    "perturbed",
    "posed_joints",
    "so3_exp",
    "tangent_jacobians",
]

NUM_ROTATIONS = 1 + NUM_HAND_POSE_JOINTS  # the wrist, then MANO's 15 finger joints
TANGENT_DIM = 3 * NUM_ROTATIONS + NUM_BETAS  # 58
_SMALL_ANGLE_SQ = 1e-8  # below it exp uses its Taylor series (rad^2)


def so3_exp(omega: Tensor) -> Tensor:
    """``(..., 3)`` rotation vectors (rad) -> ``(..., 3, 3)`` rotation matrices (Rodrigues),
    with the series of ``sin(t)/t`` and ``(1 - cos t)/t^2`` near zero, so that its derivatives
    are exact and finite at ``omega = 0``."""
    theta_sq = (omega * omega).sum(-1, keepdim=True)[..., None]  # (..., 1, 1)
    small = theta_sq < _SMALL_ANGLE_SQ
    safe_sq = torch.where(small, torch.ones_like(theta_sq), theta_sq)
    theta = safe_sq.sqrt()
    a = torch.where(small, 1.0 - theta_sq / 6.0, torch.sin(theta) / theta)
    b = torch.where(small, 0.5 - theta_sq / 24.0, (1.0 - torch.cos(theta)) / safe_sq)
    skew = _cross_matrix(omega)
    eye = torch.eye(3, dtype=omega.dtype, device=omega.device).expand_as(skew)
    squared = omega[..., :, None] * omega[..., None, :] - theta_sq * eye  # [w]_x^2
    return eye + a * skew + b * squared


@dataclass(frozen=True)
class HandPose:
    """Where a tangent vector acts: MANO poses and the hand layer that poses them.

    Attributes:
        layer: the hand layer (MANO or the procedural hand).
        global_orient: ``(B, 1, 3, 3)``; hand_pose: ``(B, 15, 3, 3)`` rotation matrices;
            betas: ``(B, 10)``, as :meth:`HandLayer.forward` takes them.
    """

    layer: HandLayer
    global_orient: Tensor
    hand_pose: Tensor
    betas: Tensor

    @property
    def batch_size(self) -> int:
        return self.betas.shape[0]

    def to(self, dtype: torch.dtype) -> HandPose:
        """The same poses in ``dtype`` (the layer is shared)."""
        return HandPose(
            self.layer, self.global_orient.to(dtype), self.hand_pose.to(dtype), self.betas.to(dtype)
        )

    def detach(self) -> HandPose:
        """The same poses without their gradient."""
        return HandPose(
            self.layer, self.global_orient.detach(), self.hand_pose.detach(), self.betas.detach()
        )

    def repeat(self, count: int) -> HandPose:
        """The ``B`` poses ``count`` times over, draw-major: ``(count B)`` poses."""
        return HandPose(
            self.layer,
            self.global_orient.repeat(count, 1, 1, 1),
            self.hand_pose.repeat(count, 1, 1, 1),
            self.betas.repeat(count, 1),
        )

    def index(self, hands: Tensor) -> HandPose:
        """The poses of the hands ``hands`` (indices into the batch)."""
        return HandPose(
            self.layer, self.global_orient[hands], self.hand_pose[hands], self.betas[hands]
        )

    def posed(self, delta: Tensor | None = None) -> HandOutput:
        """The hands ``delta (B, 58)`` moves these poses to (:func:`perturbed`); ``None``: the
        poses themselves."""
        if delta is None:
            return self.layer(self.global_orient, self.hand_pose, self.betas)
        return perturbed(self.layer, self.global_orient, self.hand_pose, self.betas, delta)

    def moved_joints(self, delta: Tensor) -> Tensor:
        """``(B, 21, 3)``: the joints of :meth:`posed` (``delta (B, 58)``) by
        :func:`posed_joints`, without the other vertices."""
        omega, dbeta = _split(delta)
        rotations = torch.cat([self.global_orient, self.hand_pose], dim=1) @ so3_exp(omega)
        return posed_joints(self.layer, rotations[:, :1], rotations[:, 1:], self.betas + dbeta)

    def joint_jacobian(self) -> Tensor:
        """``(B, 63, 58)``, :func:`joint_jacobian` at these poses."""
        return joint_jacobian(self.layer, self.global_orient, self.hand_pose, self.betas)

    def vertex_jacobian(self) -> Tensor:
        """``(B, 2334, 58)``, the vertices' part of :func:`tangent_jacobians` at these poses."""
        return tangent_jacobians(self.layer, self.global_orient, self.hand_pose, self.betas)[1]


def _split(delta: Tensor) -> tuple[Tensor, Tensor]:
    """``(B, 58)`` -> rotation vectors ``(B, 16, 3)`` and the shape offset ``(B, 10)``."""
    if delta.shape[-1] != TANGENT_DIM:
        raise ValueError(f"delta: expected {TANGENT_DIM} values a hand, got {delta.shape[-1]}")
    rotations = delta[..., : 3 * NUM_ROTATIONS].reshape(*delta.shape[:-1], NUM_ROTATIONS, 3)
    return rotations, delta[..., 3 * NUM_ROTATIONS :]


def perturbed(
    layer: HandLayer,
    global_orient: Tensor,
    hand_pose: Tensor,
    betas: Tensor,
    delta: Tensor,
) -> HandOutput:
    """The hands ``delta (B, 58)`` moves the poses ``global_orient (B, 1, 3, 3)``, ``hand_pose
    (B, 15, 3, 3)`` (rotation matrices, as :meth:`HandLayer.forward` takes them) and ``betas
    (B, 10)`` to: joints and vertices in metres."""
    omega, dbeta = _split(delta)
    turns = so3_exp(omega)  # (B, 16, 3, 3)
    rotations = torch.cat([global_orient, hand_pose], dim=1) @ turns
    return layer(rotations[:, :1], rotations[:, 1:], betas + dbeta)


def tangent_jacobians(
    layer: HandLayer, global_orient: Tensor, hand_pose: Tensor, betas: Tensor
) -> tuple[Tensor, Tensor]:
    """The exact Jacobians at ``delta = 0`` of the hands' joints ``(B, 63, 58)`` and vertices
    ``(B, 2334, 58)`` (joint-major ``x, y, z`` rows, metres per radian or per unit of beta),
    by forward-mode autodiff through :func:`perturbed` (the inputs as there)."""

    def posed(delta: Tensor, orient: Tensor, pose: Tensor, shape: Tensor) -> tuple[Tensor, Tensor]:
        out = perturbed(layer, orient[None], pose[None], shape[None], delta[None])
        return out.joints_m.reshape(-1), out.vertices_m.reshape(-1)

    zero = torch.zeros(TANGENT_DIM, dtype=betas.dtype, device=betas.device)
    jacobian = vmap(jacfwd(posed), in_dims=(None, 0, 0, 0))
    return jacobian(zero, global_orient, hand_pose, betas)


def _cross_matrix(x: Tensor) -> Tensor:
    """``(..., 3)`` -> ``(..., 3, 3)`` with ``[x]_x y = x cross y``."""
    a, b, c = x.unbind(-1)
    zero = torch.zeros_like(a)
    return torch.stack([zero, -c, b, c, zero, -a, -b, a, zero], dim=-1).reshape(*x.shape, 3)


@dataclass(frozen=True)
class _Chain:
    """MANO's kinematic chain at a pose: local and world rotations ``(B, 16, 3, 3)``, the rest
    joints ``(B, 16, 3)`` and their rate in the shape ``(16, 3, 10)``, the posed joints
    ``(B, 16, 3)`` and (for a Jacobian) their rate in the shape ``(B, 16, 3, 10)``, the shape
    ``(B, 10)``, and each joint's subtree (itself included)."""

    rotations: Tensor
    world: Tensor
    rest: Tensor
    rest_rate: Tensor
    posed: Tensor
    shape_rate: Tensor | None
    betas: Tensor
    subtrees: tuple[tuple[int, ...], ...]


@functools.cache
def _tree(parents: tuple[int, ...]) -> tuple[tuple[tuple[int, ...], ...], tuple[int, ...],
                                             tuple[tuple[int, ...], ...]]:  # fmt: skip
    """The joints by depth below the root (each level's parents in the levels above), the
    permutation from level order back to joint order, and each joint's subtree."""
    depth = [0] * len(parents)
    for joint, parent in enumerate(parents):
        if parent >= 0:  # MANO lists a parent before its children
            depth[joint] = depth[parent] + 1
    levels = tuple(
        tuple(j for j in range(len(parents)) if depth[j] == d) for d in range(max(depth) + 1)
    )
    order = [j for level in levels for j in level]
    back = tuple(order.index(j) for j in range(len(parents)))
    subtrees = tuple(
        tuple(j for j in range(len(parents)) if _is_below(j, m, list(parents)))
        for m in range(len(parents))
    )
    return levels, back, subtrees


def _chain(
    layer: HandLayer,
    global_orient: Tensor,
    hand_pose: Tensor,
    betas: Tensor,
    shape_rates: bool = True,
) -> _Chain:
    """The chain of these poses, one batched step per depth (3 for MANO's fingers) rather than
    one per joint; ``shape_rates`` adds what the shape's Jacobian needs."""
    mano = layer.mano
    dtype = mano.shapedirs.dtype
    rotations = torch.cat([global_orient, hand_pose], dim=1).to(dtype)
    betas = betas.to(dtype)
    parents = tuple(mano.parents.tolist())
    levels, back, subtrees = _tree(parents)
    rest_rate = torch.einsum("jv,vcs->jcs", mano.J_regressor, mano.shapedirs)
    rest = mano.J_regressor @ mano.v_template + torch.einsum("jcs,bs->bjc", rest_rate, betas)
    world, posed = [rotations[:, :1]], [rest[:, :1]]
    shape_rate = [rest_rate[None, :1].expand(betas.shape[0], -1, -1, -1)]
    position = {0: 0}  # a joint's place in the level order
    for level in levels[1:]:
        joints, ups = list(level), [parents[k] for k in level]
        at = [position[up] for up in ups]
        upper = torch.cat(world, 1)[:, at]  # (B, n, 3, 3)
        bone = (rest[:, joints] - rest[:, ups])[..., None]
        world.append(upper @ rotations[:, joints])
        posed.append(torch.cat(posed, 1)[:, at] + (upper @ bone)[..., 0])
        if shape_rates:
            bone_rate = rest_rate[joints] - rest_rate[ups]
            shape_rate.append(torch.cat(shape_rate, 1)[:, at] + upper @ bone_rate)
        position.update({k: len(position) + i for i, k in enumerate(level)})
    index = list(back)
    rates = torch.cat(shape_rate, 1)[:, index] if shape_rates else None
    return _Chain(rotations, torch.cat(world, 1)[:, index], rest, rest_rate,
                  torch.cat(posed, 1)[:, index], rates, betas, subtrees)  # fmt: skip


def _rest_vertices(layer: HandLayer, chain: _Chain, vertex_ids: Tensor) -> tuple[Tensor, Tensor]:
    """The rest positions ``(B, n, 3)`` of the vertices ``vertex_ids``: the shaped template
    moved by MANO's pose correctives, and those correctives' ``posedirs (135, n, 3)``."""
    mano = layer.mano
    eye = torch.eye(3, dtype=chain.rest.dtype, device=chain.rest.device)
    features = (chain.rotations[:, 1:] - eye).flatten(1)
    posedirs = mano.posedirs.reshape(-1, mano.v_template.shape[0], 3)[:, vertex_ids]
    shaped = mano.v_template[vertex_ids] + torch.einsum(
        "vcs,bs->bvc", mano.shapedirs[vertex_ids], chain.betas
    )
    return shaped + torch.einsum("bp,pvc->bvc", features, posedirs), posedirs


def _skinned_jacobian(layer: HandLayer, chain: _Chain, vertex_ids: Tensor) -> Tensor:
    """``(B, n, 3, 58)``: the Jacobian of the skinned vertices ``vertex_ids`` (``n`` of them).

    Each of a vertex's skinning transforms below joint ``m`` turns about ``p_m`` by ``G_m
    omega``; MANO's pose correctives move its rest position by ``posedirs`` times ``R_m
    [omega]_x``, then skinned; the shape moves its rest position by ``shapedirs`` and each
    transform's joint by ``J_regressor shapedirs``."""
    mano = layer.mano
    batch, count = chain.rest.shape[0], len(vertex_ids)
    weights = mano.lbs_weights[vertex_ids]  # (n, 16)
    eye = torch.eye(3, dtype=chain.rest.dtype, device=chain.rest.device)
    rest, posedirs = _rest_vertices(layer, chain, vertex_ids)
    # each skinning transform's image of the rest position: (B, n, 16, 3)
    images = torch.einsum("bkcd,bvkd->bvkc", chain.world, rest[:, :, None] - chain.rest[:, None])
    images = images + chain.posed[:, None]
    skinned = torch.einsum("vk,bkcd->bvcd", weights, chain.world)  # (B, n, 3, 3)
    generators = _cross_matrix(eye)  # [e_i]_x, (3, 3, 3)
    posedirs_joint = posedirs.reshape(NUM_HAND_POSE_JOINTS, 3, 3, count, 3)
    jac = torch.zeros(batch, count, 3, TANGENT_DIM, dtype=rest.dtype, device=rest.device)
    for m, subtree in enumerate(chain.subtrees):
        arms = images[:, :, subtree] - chain.posed[:, None, m : m + 1]  # (B, n, s, 3)
        turned = -_cross_matrix(arms) @ chain.world[:, m, None, None]  # (B, n, s, 3, 3)
        rate = (weights[None, :, subtree, None, None] * turned).sum(2)  # (B, n, 3, 3)
        if m > 0:  # the pose correctives: d(R_m - I)/d omega_i = R_m [e_i]_x
            feature_rate = torch.einsum("brc,icd->bird", chain.rotations[:, m], generators)
            rest_rate = torch.einsum("bird,rdvc->bvci", feature_rate, posedirs_joint[m - 1])
            rate = rate + skinned @ rest_rate
        jac[..., 3 * m : 3 * m + 3] = rate
    shape_images = chain.world[:, None] @ (
        mano.shapedirs[vertex_ids][None, :, None] - chain.rest_rate[None, None]
    )  # (B, n, 16, 3, 10)
    jac[..., 3 * NUM_ROTATIONS :] = torch.einsum(
        "vk,bvkcs->bvcs", weights, shape_images + chain.shape_rate[:, None]
    )
    return jac


def posed_joints(
    layer: HandLayer, global_orient: Tensor, hand_pose: Tensor, betas: Tensor
) -> Tensor:
    """The 21 joints ``(B, 21, 3)`` of :meth:`HandLayer.forward` (OpenPose order, m) without
    skinning the other 773 vertices: MANO's 16 joints down the kinematic chain, the 5 tips by
    their skinning transforms and pose correctives."""
    chain = _chain(layer, global_orient, hand_pose, betas, shape_rates=False)
    mano, tips = layer.mano, layer.tip_vertex_ids
    rest, _ = _rest_vertices(layer, chain, tips)
    # the tips' blended transforms x -> A x + t, A = sum_k w_k G_k, t = sum_k w_k (p_k - G_k J_k)
    weights = mano.lbs_weights[tips]  # (5, 16)
    turned = (chain.world @ chain.rest[..., None])[..., 0]  # (B, 16, 3)
    blend = torch.einsum("vk,bkcd->bvcd", weights, chain.world)
    shift = torch.einsum("vk,bkc->bvc", weights, chain.posed - turned)
    skinned = (blend @ rest[..., None])[..., 0] + shift
    return torch.cat([chain.posed, skinned], dim=1)[:, layer.openpose_order]


def joint_jacobian(
    layer: HandLayer, global_orient: Tensor, hand_pose: Tensor, betas: Tensor
) -> Tensor:
    """The Jacobian at ``delta = 0`` of the 21 joints ``(B, 63, 58)`` (OpenPose order, as
    :func:`tangent_jacobians` gives it), in closed form through MANO's kinematic chain.

    Turning joint ``m`` by ``omega`` turns its whole subtree about its posed position ``p_m``
    by the world rotation vector ``G_m omega`` (``G_m`` its world rotation): a MANO joint ``j``
    below ``m`` moves by ``(G_m omega) x (p_j - p_m)``. The shape moves the rest joints by
    ``J_regressor shapedirs``, carried down the chain. A fingertip is a skinned vertex: each of
    its skinning transforms below ``m`` turns alike, MANO's pose correctives move its rest
    position by ``posedirs`` times ``R_m [omega]_x``, and the shape by ``shapedirs``.
    """
    chain = _chain(layer, global_orient, hand_pose, betas)
    batch = chain.rest.shape[0]
    joints = torch.zeros(batch, NUM_ROTATIONS, 3, TANGENT_DIM, dtype=chain.rest.dtype,
                         device=chain.rest.device)  # fmt: skip
    for m, subtree in enumerate(chain.subtrees):
        below = [j for j in subtree if j != m]
        if below:
            arms = chain.posed[:, below] - chain.posed[:, m : m + 1]  # (B, n, 3)
            joints[:, below, :, 3 * m : 3 * m + 3] = -_cross_matrix(arms) @ chain.world[:, m, None]
    joints[..., 3 * NUM_ROTATIONS :] = chain.shape_rate
    tips = _skinned_jacobian(layer, chain, layer.tip_vertex_ids)
    jac = torch.cat([joints, tips], dim=1)[:, layer.openpose_order]
    return jac.reshape(batch, -1, TANGENT_DIM)


def _is_below(joint: int, top: int, parents: list[int]) -> bool:
    """Whether ``joint`` is ``top`` or in its subtree."""
    while joint != -1:
        if joint == top:
            return True
        joint = parents[joint]
    return False


def linearised_covariance(jacobian: Tensor, cov_delta: Tensor) -> Tensor:
    """``J Sigma J^T``: ``jacobian (B, D, 58)`` and ``cov_delta (B, 58, 58)`` -> ``(B, D, D)``."""
    return jacobian @ cov_delta @ jacobian.mT


def monte_carlo_moments(
    layer: HandLayer,
    global_orient: Tensor,
    hand_pose: Tensor,
    betas: Tensor,
    cov_delta: Tensor,
    num_draws: int,
    generator: torch.Generator | None = None,
) -> tuple[Tensor, Tensor]:
    """The mean ``(B, 63)`` and covariance ``(B, 63, 63)`` of the joints of ``num_draws``
    hands drawn per hand with ``delta ~ N(0, cov_delta (B, 58, 58))`` (unbiased, ``N - 1``;
    the joints by :func:`posed_joints`)."""
    if num_draws < 2:
        raise ValueError(f"num_draws: at least 2, got {num_draws}")
    batch = betas.shape[0]
    chol = torch.linalg.cholesky(cov_delta)
    normal = torch.randn(
        batch, num_draws, TANGENT_DIM, dtype=betas.dtype, device=betas.device, generator=generator
    )
    delta = (normal @ chol.mT).reshape(batch * num_draws, TANGENT_DIM)

    def repeat(tensor: Tensor) -> Tensor:
        return tensor.repeat_interleave(num_draws, dim=0)

    pose = HandPose(layer, repeat(global_orient), repeat(hand_pose), repeat(betas))
    joints = pose.moved_joints(delta).reshape(batch, num_draws, -1)
    mean = joints.mean(1)
    centred = joints - mean[:, None]
    return mean, centred.mT @ centred / (num_draws - 1)
