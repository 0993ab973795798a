"""The paper's method: ``Sigma = W diag(sigma^2) W^T`` through one linear layer ``W`` shared by
every hand (Sec. 3.2, Eq. 5), and its ablation without ``W``.

==================  =========================  ==========================================
kind                handuq readout             release key
==================  =========================  ==========================================
ours                ``log_var``  (F -> d)      ``dec3dkeypoint``
ours                ``weight`` (d, d)          ``out_layer_keypoints_3d.weight`` (no bias)
ours_wo_linear      ``log_var``  (F -> d)      ``dec3dkeypoint``
==================  =========================  ==========================================

As in the release, ``W`` is initialised like ``nn.Linear(d, d, bias=False)`` (uniform in
``+-1/sqrt(d)``, so at initialisation ``Sigma_ii ~ v/3``) and applied to the latent draws as
``W z``; the readouts keep PyTorch's default initialisation.
"""

from __future__ import annotations

import functools
import math

import torch
from torch import Tensor, nn

from handuq.topology import JOINT_DIM
from handuq.uncertainty.gaussian import LOG_2PI, JointGaussian, check_shape, full_precision, promote
from handuq.uncertainty.heads.base import UncertaintyHead, register_head
from handuq.uncertainty.linalg import symmetrised
from handuq.uncertainty.nll import RELEASE_VARIANCE_FLOOR_M2, check_target, diagonal_nll
from handuq.uncertainty.sample_mse import shared_linear_sample_mse

__all__ = ["OursHead", "OursWoLinearHead", "SharedLinearGaussian"]


class SharedLinearGaussian(JointGaussian):
    """The paper's method: ``y = mu + W z``, ``z ~ N(0, diag(exp(l)))`` (Sec. 3.2, Eq. 5).

    Hence ``Sigma = W diag(v) W^T`` with ``v = exp(l)`` per hand and one ``W`` shared by
    the whole batch. ``weight=None`` is the ablation without the linear layer (``W = I``,
    identical to :class:`DiagonalGaussian`).

    Args:
        mean: ``(B, K, 3)`` (m).
        log_var: ``(B, d)`` log-variances of the latent ``z`` (log m^2).
        weight: ``(d, d)`` shared ``W`` (the paper release's ``out_layer_keypoints_3d.weight``,
            applied as ``W z``), or ``None``.

    Maths (``r = y - mu``, ``u = W^-1 r``)::

        Sigma_ii           = sum_k W_ik^2 v_k                      O(d^2) per hand
        joint block j      = W_j diag(v) W_j^T,  W_j = rows 3j..3j+2 of W
        log det Sigma      = 2 log|det W| + sum_k l_k
        r^T Sigma^-1 r     = sum_k u_k^2 / v_k
        y                  = mu + W (sqrt(v) * eps)                O(d^2) per draw

    ``W`` is factorised once per batch (LU, O(d^3)); each hand then costs one O(d^2) solve.

    Singular ``W``: if ``W`` is singular, or numerically so in the working dtype (smallest
    singular value at most ``d * eps * largest``), ``Sigma`` is rank deficient and has no
    density with respect to Lebesgue measure on R^d. ``log_prob`` then returns ``-inf`` for
    every hand (almost every ``y`` lies off the support) instead of a meaningless finite
    number or NaN; ``covariance``, ``uncertainty`` and ``rsample`` stay exact and finite.
    """

    trains_sample_mse = True

    def __init__(
        self,
        mean: Tensor,
        log_var: Tensor,
        weight: Tensor | None,
    ) -> None:
        super().__init__(mean)
        check_shape("log_var", log_var, (self.batch_size, self.dim))
        self.log_var = promote(log_var).to(self.dtype)
        if weight is not None:
            check_shape("weight", weight, (self.dim, self.dim))
            weight = promote(weight).to(self.dtype)
        self.weight = weight

    def _parameters(self) -> tuple[Tensor, Tensor, Tensor | None]:
        return self._mean, self.log_var, self.weight

    @functools.cached_property
    def latent_variance(self) -> Tensor:
        """``(B, d)``: ``v = exp(log_var)``, the variance of ``z`` before ``W``."""
        return self.log_var.exp()

    @functools.cached_property
    @full_precision
    def covariance(self) -> Tensor:
        v = self.latent_variance
        if self.weight is None:
            return torch.diag_embed(v)
        w = self.weight
        return symmetrised((w * v.unsqueeze(-2)) @ w.mT)  # W diag(v) W^T

    @functools.cached_property
    @full_precision
    def variance(self) -> Tensor:
        if self.weight is None:
            return self.latent_variance
        return self.latent_variance @ self.weight.square().mT

    @functools.cached_property
    @full_precision
    def uncertainty(self) -> Tensor:
        # tr Sigma_jj = sum_k v_k ||W_jk||^2 over the 3 rows of joint j: O(B K d), no Sigma
        if self.weight is None:
            return super().uncertainty
        squared = self.weight.square().reshape(self.num_joints, JOINT_DIM, self.dim).sum(1)
        return self.latent_variance @ squared.mT

    @functools.cached_property
    @full_precision
    def joint_covariance(self) -> Tensor:
        v = self.latent_variance
        if self.weight is None:
            return torch.diag_embed(v.reshape(self.batch_size, self.num_joints, JOINT_DIM))
        w = self.weight.reshape(self.num_joints, JOINT_DIM, self.dim)
        return torch.einsum("kad,bd,kcd->bkac", w, v, w)

    @functools.cached_property
    @full_precision
    def _weight_lu(self) -> tuple[Tensor, Tensor, Tensor, Tensor]:
        """LU of ``W`` once per batch: ``(lu, pivots, log|det W|, is_singular)``."""
        w = self.weight
        lu, pivots, _ = torch.linalg.lu_factor_ex(w)
        log_abs_det = torch.diagonal(lu).abs().log().sum()
        singular_values = torch.linalg.svdvals(w)
        tol = self.dim * torch.finfo(w.dtype).eps * singular_values[0]
        is_singular = ~(singular_values[-1] > tol)  # also catches NaN
        return lu, pivots, log_abs_det, is_singular

    @full_precision
    def log_prob(self, value: Tensor) -> Tensor:
        r = self._flat_residual(value)
        const = self.dim * LOG_2PI
        if self.weight is None:
            maha = (r.square() * torch.exp(-self.log_var)).sum(-1)
            return -0.5 * (maha + self.log_var.sum(-1) + const)
        lu, pivots, log_abs_det, is_singular = self._weight_lu
        u = torch.linalg.lu_solve(lu, pivots, r.mT).mT  # (B, d): W^-1 r for every hand
        maha = (u.square() * torch.exp(-self.log_var)).sum(-1)
        result = -0.5 * (maha + 2.0 * log_abs_det + self.log_var.sum(-1) + const)
        return torch.where(is_singular, torch.full_like(result, -math.inf), result)

    def _noise(self, eps: Tensor) -> Tensor:
        z = eps * torch.exp(0.5 * self.log_var)
        return z if self.weight is None else z @ self.weight.mT

    def paper_nll(self, target: Tensor, joint_mask: Tensor | None = None) -> Tensor:
        """Paper Eq. 2 on the latent ``(mean, log_var)`` before ``W``, as the release."""
        return diagonal_nll(self._mean, self.log_var, target, joint_mask)

    def release_nll(self, target: Tensor, joint_mask: Tensor | None = None) -> Tensor:
        """The latent Eq. 2 with the release's 1e-6 m^2 added to the variance of the squared
        error (``HAMER_OURS`` and its ablation feed the latent log-variance to it)."""
        return diagonal_nll(self._mean, self.log_var, target, joint_mask, RELEASE_VARIANCE_FLOOR_M2)

    def sample_mse(
        self,
        target: Tensor,
        joint_mask: Tensor | None,
        num_samples: int,
        generator: torch.Generator | None = None,
    ) -> Tensor:
        """Eq. 6 through the fused
        :func:`~handuq.uncertainty.sample_mse.shared_linear_sample_mse` (the same standard
        normal draws :meth:`rsample` would take from ``generator``)."""
        mask = check_target(target, self._mean, joint_mask)
        b, d = self.batch_size, self.dim
        coord_mask = None
        if joint_mask is not None:
            coord_mask = mask.unsqueeze(-1).expand(-1, -1, JOINT_DIM).reshape(b, d)
        with torch.autocast(device_type=self.device.type, enabled=False):
            residual = (target.to(self.dtype) - self._mean).reshape(b, d)
            return shared_linear_sample_mse(
                residual, self.log_var, self.weight, num_samples, coord_mask, generator
            )

    @full_precision
    def to_torch(self) -> torch.distributions.MultivariateNormal:
        return torch.distributions.MultivariateNormal(
            self.flat_mean, covariance_matrix=self.covariance
        )


@register_head
class OursHead(UncertaintyHead):
    """The paper's method: ``log_var = Linear(F, d)`` and one shared ``weight`` ``W (d, d)``.

    Args:
        use_linear: ``False`` is the ablation without the linear layer (``W = I``, no
            ``weight`` parameter), registered as :class:`OursWoLinearHead`.
        Other arguments as :class:`UncertaintyHead`.
    """

    kind = "ours"
    in_release = True
    has_shared_weight = True
    parameter_note = "W (d_o x d_o) shared over the batch, no bias"

    @classmethod
    def formula(cls, d_f: int, d_o: int) -> tuple[str, int]:
        return "2 d_f d_o + d_o^2", 2 * d_f * d_o + d_o**2

    def __init__(self, in_features: int, use_linear: bool = True, **kwargs) -> None:
        super().__init__(in_features, **kwargs)
        self.log_var = nn.Linear(in_features, self.out_dim)
        if use_linear:
            bound = 1.0 / math.sqrt(self.out_dim)  # nn.Linear's default init, as the release
            self.weight = nn.Parameter(torch.empty(self.out_dim, self.out_dim))
            nn.init.uniform_(self.weight, -bound, bound)
        else:
            self.register_parameter("weight", None)

    def distribution(self, features: Tensor, mean: Tensor) -> SharedLinearGaussian:
        return SharedLinearGaussian(mean, self.log_var(features), self.weight)


@register_head
class OursWoLinearHead(OursHead):
    """The ablation of :class:`OursHead` without the linear layer: ``W = I``."""

    kind = "ours_wo_linear"
    has_shared_weight = False
    parameter_note = "ablation, not in Table 1 (W = I)"

    @classmethod
    def formula(cls, d_f: int, d_o: int) -> tuple[str, int]:
        return "2 d_f d_o", 2 * d_f * d_o  # the same readouts as Diagonal's

    def __init__(self, in_features: int, **kwargs) -> None:
        super().__init__(in_features, use_linear=False, **kwargs)
