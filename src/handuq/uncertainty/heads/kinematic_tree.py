"""handuq's kinematic tree: a precision that follows the hand's skeleton, O(d) parameters and
an exact density.

The residual ``r`` of the joints is the root's (the wrist's) translation plus the joints' residual
relative to the root, ``s_j = r_j - r_root``, and on that part each joint follows its parent
through a 3x3 matrix, plus noise of its own (a Gaussian Bayesian network on the skeleton)::

    r_root = e_root,        r_j = r_root + s_j,
    s_j = A_j s_p(j) + e_j  (s_root = 0),       e_j ~ N(0, (D_j^T D_j)^-1)

with ``p`` the parent of each joint (:data:`handuq.topology.JOINT_PARENTS`, parents before
children), ``A_j (3, 3)`` the link (dimensionless; it acts from the second level down, as the
root's children have ``s_p = 0``) and ``D_j (3, 3)`` lower triangular with a positive diagonal
(1/m). The root-relative residuals ``s`` (what the evaluation protocol scores) are independent of
the root's translation, and their covariance is exactly the tree's, so fitting the model on
translation-aligned targets fits the root-relative part by its own factor.

Stacked, ``U r = z`` with ``z ~ N(0, I)`` and ``U = D T`` block lower triangular: ``T`` has
identity diagonal blocks, ``T_j,p(j) = -A_j`` and ``T_j,root = -(I - A_j)`` (``-I`` for the
root's children). Hence, all O(d) per hand without a factorisation::

    precision  Psi = U^T U        (blocks on the diagonal, the tree's edges and the root's row)
    log det Sigma = -2 sum_j log diag(D_j)
    r^T Psi r  = sum_j ||D_j (s_j - A_j s_p(j))||^2 + ||D_root r_root||^2
    a draw     s_j = A_j s_p(j) + D_j^-1 eps_j, root first, one tree level at a time

``A = 0`` gives root-relative joints independent of each other; ``A_j = I`` with a small noise
makes a child follow its parent, so that the bone vectors ``r_j - r_p(j) = e_j`` are much
tighter than the joints themselves. The covariance ``U^-1 U^-T`` is dense.

==================  ==============================================  ===================
kind                handuq readout                                  release key
==================  ==============================================  ===================
kinematic_tree      ``noise_log_std`` (F -> d), ``noise_offdiag``   beyond the paper
                    (F -> d), ``link`` (F -> 9 x 15)
==================  ==============================================  ===================
"""

from __future__ import annotations

import functools
from collections.abc import Sequence

import torch
from torch import Tensor, nn

from handuq.topology import JOINT_DIM, JOINT_PARENTS
from handuq.uncertainty import gaussian
from handuq.uncertainty.gaussian import LOG_2PI, JointGaussian, check_shape, full_precision, promote
from handuq.uncertainty.heads.base import UncertaintyHead, register_head
from handuq.uncertainty.linalg import lower_inverse, symmetrised, tril_inverse_blocked

__all__ = ["KinematicTreeGaussian", "KinematicTreeHead", "linked_joints", "roots_of", "tree_levels"]


def tree_levels(parents: Sequence[int]) -> list[list[int]]:
    """The joints by depth: ``[[roots], [their children], ...]``.

    Raises:
        ValueError: a parent that does not come before its child (or is out of range).
    """
    depth: list[int] = []
    for joint, parent in enumerate(parents):
        if parent >= joint or parent < -1:
            raise ValueError(
                f"parents: joint {joint} has parent {parent}; expected -1 or an earlier joint"
            )
        depth.append(0 if parent < 0 else depth[parent] + 1)
    return [[j for j, d in enumerate(depth) if d == level] for level in range(max(depth) + 1)]


def roots_of(parents: Sequence[int]) -> list[int]:
    """The root of each joint's tree (a root is its own)."""
    roots: list[int] = []
    for joint, parent in enumerate(parents):
        roots.append(joint if parent < 0 else roots[parent])
    return roots


def linked_joints(parents: Sequence[int]) -> list[int]:
    """The joints whose link ``A_j`` acts: those whose parent is not a root (depth >= 2)."""
    return [j for j, p in enumerate(parents) if p >= 0 and parents[p] >= 0]


class KinematicTreeGaussian(JointGaussian):
    """``r_root = e_root``, ``r_j = r_root + s_j`` with ``s_j = A_j s_p(j) + e_j`` on the
    kinematic tree (see the module docstring).

    Args:
        mean: ``(B, K, 3)`` (m).
        noise_tril: ``(B, K, 3, 3)`` the ``D_j``: lower triangular, positive diagonal (1/m);
            only the lower triangle is read, positivity is the caller's contract.
        link: ``(B, K, 3, 3)`` the ``A_j`` (dimensionless); only the entries of
            :func:`linked_joints` (below the root's children) are read.
        parents: the parent of each of the ``K`` joints (``-1`` for a root), parents first;
            default :data:`handuq.topology.JOINT_PARENTS` (``K = 21``).
    """

    def __init__(
        self,
        mean: Tensor,
        noise_tril: Tensor,
        link: Tensor,
        parents: Sequence[int] = JOINT_PARENTS,
    ) -> None:
        super().__init__(mean)
        b, k = self.batch_size, self.num_joints
        if len(parents) != k:
            raise ValueError(f"parents: expected {k} entries (one per joint), got {len(parents)}")
        self.parents = tuple(int(p) for p in parents)
        self._levels = [torch.tensor(level, device=self.device) for level in tree_levels(parents)]
        self._parent_index = torch.tensor(  # a root points at itself (its link is zero)
            [j if p < 0 else p for j, p in enumerate(self.parents)], device=self.device
        )
        self._root_index = torch.tensor(roots_of(self.parents), device=self.device)
        self._is_root = torch.tensor([p < 0 for p in self.parents], device=self.device)
        check_shape("noise_tril", noise_tril, (b, k, JOINT_DIM, JOINT_DIM))
        check_shape("link", link, (b, k, JOINT_DIM, JOINT_DIM))
        self.noise_tril = torch.tril(promote(noise_tril).to(self.dtype))
        linked = torch.tensor(linked_joints(self.parents), device=self.device, dtype=torch.long)
        acts = torch.zeros(k, dtype=torch.bool, device=self.device).index_fill(0, linked, True)
        self.link = torch.where(acts[:, None, None], promote(link).to(self.dtype), 0.0)

    def _parameters(self) -> tuple[Tensor, Tensor, Tensor]:
        return self._mean, self.noise_tril, self.link

    def _options(self) -> dict[str, object]:
        return {"parents": self.parents}

    def _innovation(self, r: Tensor) -> Tensor:
        """``(*, B, K, 3)``: ``s_j - A_j s_p(j)`` for every joint, ``r_root`` for a root."""
        s = r - r[..., self._root_index, :]  # root-relative; zero at the roots
        inherited = (self.link @ s[..., self._parent_index, :, None]).squeeze(-1)
        return torch.where(self._is_root[:, None], r, s - inherited)

    # --- the factor --------------------------------------------------------------------
    @functools.cached_property
    @full_precision
    def precision_factor(self) -> Tensor:
        """``U = D T (B, d, d)``, block lower triangular, with ``precision = U^T U``."""
        b, k = self.batch_size, self.num_joints
        eye = torch.eye(JOINT_DIM, device=self.device, dtype=self.dtype).expand(b, k, -1, -1)
        transfer = self.noise_tril.new_zeros(b, k, k, JOINT_DIM, JOINT_DIM)
        joints = torch.arange(k, device=self.device)
        # T: s_j - A_j s_p = r_j - A_j r_p - (I - A_j) r_root (a root's rows: r_root itself)
        parents = self._parent_index
        transfer[:, joints, self._root_index] = -(eye - self.link)
        transfer[:, joints, parents] = transfer[:, joints, parents] - self.link
        transfer[:, joints, joints] = eye
        blocks = self.noise_tril[:, :, None] @ transfer  # D_j T_j,:
        return blocks.permute(0, 1, 3, 2, 4).reshape(b, self.dim, self.dim)

    # --- statistics --------------------------------------------------------------------
    @functools.cached_property
    @full_precision
    def covariance(self) -> Tensor:
        return symmetrised(self.scale_tril @ self.scale_tril.mT)

    @functools.cached_property
    @full_precision
    def variance(self) -> Tensor:
        return self.scale_tril.square().sum(-1)

    @functools.cached_property
    @full_precision
    def scale_tril(self) -> Tensor:
        """``U^-1 (B, d, d)``, lower triangular: the covariance's Cholesky factor."""
        return lower_inverse(self.precision_factor)

    @full_precision
    def log_prob(self, value: Tensor) -> Tensor:
        r = self._flat_residual(value).reshape(self.batch_size, self.num_joints, JOINT_DIM)
        z = (self.noise_tril @ self._innovation(r)[..., None]).squeeze(-1)
        log_det = torch.diagonal(self.noise_tril, dim1=-2, dim2=-1).log().sum((-2, -1))
        return -0.5 * z.square().sum((-2, -1)) + log_det - 0.5 * self.dim * LOG_2PI

    def _noise(self, eps: Tensor) -> Tensor:
        s, b, k = eps.shape[0], self.batch_size, self.num_joints
        own = torch.linalg.solve_triangular(
            self.noise_tril, eps.reshape(s, b, k, JOINT_DIM, 1), upper=False
        ).squeeze(-1)  # D_j^-1 eps_j, (S, B, K, 3)
        is_root = self._is_root
        relative = torch.where(is_root[:, None], 0.0, own)  # s_j = e_j below the roots
        for joints in self._levels[2:]:
            parents = self._parent_index[joints]
            inherited = (self.link[:, joints] @ relative[:, :, parents, :, None]).squeeze(-1)
            relative = relative.index_add(2, joints, inherited)
        draws = relative + torch.where(is_root[:, None], own, 0.0)[:, :, self._root_index]
        return draws.reshape(s, b, self.dim)

    @full_precision
    def to_torch(self) -> torch.distributions.MultivariateNormal:
        return torch.distributions.MultivariateNormal(self.flat_mean, scale_tril=self.scale_tril)

    def export_terms(self, full_covariance: bool) -> tuple[Tensor, ...]:
        """The covariance ``U^-1 U^-T`` through :func:`tril_inverse_blocked` (no solve)."""
        scale = tril_inverse_blocked(self.precision_factor)
        return gaussian.terms_of_covariance(scale @ scale.mT, full_covariance)


@register_head
class KinematicTreeHead(UncertaintyHead):
    """A precision that follows the kinematic tree (:class:`KinematicTreeGaussian`).

    Per joint ``j`` (parents :data:`handuq.topology.JOINT_PARENTS`): ``noise_log_std`` gives
    ``a_j (3,)``, ``noise_offdiag`` the strictly-lower entries ``n_j (3,)`` of a unit lower
    triangle, so ``D_j = diag(exp(-a_j)) (I + N_j)`` (``a`` a log standard deviation, as the
    Full head's); ``link`` gives ``A_j (3, 3)`` for the 15 joints below the wrist's children
    (:func:`linked_joints`). ``noise_offdiag`` and ``link`` start
    at zero, so a fresh head has independent wrist-relative joints with diagonal noise.
    ``2 d + 9 x 15 = 261`` outputs, against Full's 2016.
    """

    kind = "kinematic_tree"
    recommended = True
    joints_only = True
    parameter_note = "beyond the paper: 2 d_o + 9 x 15 outputs, O(d_o) log-det and draws"

    @classmethod
    def formula(cls, d_f: int, d_o: int) -> tuple[str, int]:
        links = JOINT_DIM * JOINT_DIM * len(linked_joints(JOINT_PARENTS))
        return f"d_f (3 d_o + {links})", d_f * (3 * d_o + links)

    def __init__(self, in_features: int, **kwargs) -> None:
        super().__init__(in_features, **kwargs)
        d = self.out_dim
        linked = linked_joints(JOINT_PARENTS)
        self.noise_log_std = nn.Linear(in_features, d)
        self.noise_offdiag = nn.Linear(in_features, d)
        self.link = nn.Linear(in_features, JOINT_DIM * JOINT_DIM * len(linked))
        for layer in (self.noise_offdiag, self.link):
            nn.init.zeros_(layer.weight)
            nn.init.zeros_(layer.bias)
        rows, cols = torch.tril_indices(JOINT_DIM, JOINT_DIM, offset=-1)
        self.register_buffer("_tril_rows", rows, persistent=False)
        self.register_buffer("_tril_cols", cols, persistent=False)
        self.register_buffer("_linked", torch.tensor(linked), persistent=False)

    def distribution(self, features: Tensor, mean: Tensor) -> KinematicTreeGaussian:
        b, k = features.shape[0], self.num_joints
        # the factor in at least float32, also under a bfloat16 autocast (its log-det is exp'd)
        dtype = torch.promote_types(features.dtype, torch.float32)
        log_std = self.noise_log_std(features).to(dtype).reshape(b, k, JOINT_DIM)
        offdiag = self.noise_offdiag(features).to(dtype).reshape(b, k, JOINT_DIM)
        unit = torch.eye(JOINT_DIM, dtype=dtype, device=offdiag.device).repeat(b, k, 1, 1)
        unit[:, :, self._tril_rows, self._tril_cols] = offdiag
        noise_tril = torch.exp(-log_std).unsqueeze(-1) * unit
        links = self.link(features).to(dtype).reshape(b, -1, JOINT_DIM, JOINT_DIM)
        link = links.new_zeros(b, k, JOINT_DIM, JOINT_DIM).index_copy(1, self._linked, links)
        return KinematicTreeGaussian(mean, noise_tril, link)
