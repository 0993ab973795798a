"""A low-rank plus diagonal Gaussian: ``Sigma = S (G G^T + I) S``, ``S = diag(exp(l / 2))``.

``G (B, d, R)`` is a dimensionless factor of rank ``R`` predicted per hand, so the model is the
diagonal one (``G = 0``) plus ``R`` directions along which the coordinates move together, each
measured in units of the coordinates' own standard deviations. It is
``torch.distributions.LowRankMultivariateNormal(mean, cov_factor=S G, cov_diag=exp(l))``; with
the whitened residual ``w = S^-1 r`` and the capacitance ``C = I_R + G^T G`` (Woodbury)::

    r^T Sigma^-1 r = ||w||^2 - ||L^-1 G^T w||^2,     C = L L^T        O(d R + R^3)
    log det Sigma  = sum l + 2 sum log diag(L)

(with more columns than coordinates, ``R > d``, the same with ``C = I_d + G G^T`` and
``r^T Sigma^-1 r = ||L^-1 w||^2``: ``det C`` is the same, and ``C`` the smaller)
    a draw         = S (G eps_R + eps_d)                               R + d normals

==================  ==============================================  ===================
kind                handuq readout                                  release key
==================  ==============================================  ===================
low_rank[_16]       ``log_var`` (F -> d), ``factor`` (F -> d R)     beyond the paper
==================  ==============================================  ===================
"""

from __future__ import annotations

import functools

import torch
from torch import Tensor, nn

from handuq.topology import JOINT_DIM
from handuq.uncertainty.gaussian import LOG_2PI, JointGaussian, check_shape, full_precision, promote
from handuq.uncertainty.heads.base import UncertaintyHead, register_head

__all__ = ["LowRank16Head", "LowRankGaussian", "LowRankHead"]


class LowRankGaussian(JointGaussian):
    """``N(mean, S (G G^T + I) S)`` (see the module docstring).

    Args:
        mean: ``(B, K, 3)`` (m).
        log_var: ``(B, d)`` log-variances of the diagonal part (log m^2).
        factor: ``(B, d, R)`` the dimensionless ``G``.
    """

    capacitance_dtype: torch.dtype | None = None  # the capacitance's own dtype, if not the mean's

    def __init__(self, mean: Tensor, log_var: Tensor, factor: Tensor) -> None:
        super().__init__(mean)
        check_shape("log_var", log_var, (self.batch_size, self.dim))
        check_shape("factor", factor, (self.batch_size, self.dim, None))
        self.log_var = promote(log_var).to(self.dtype)
        self.factor = promote(factor).to(self.dtype)

    def _parameters(self) -> tuple[Tensor, Tensor, Tensor]:
        return self._mean, self.log_var, self.factor

    @property
    def rank(self) -> int:
        """``R``, the columns of the factor."""
        return self.factor.shape[-1]

    @functools.cached_property
    def _std(self) -> Tensor:
        return torch.exp(0.5 * self.log_var)

    @functools.cached_property
    @full_precision
    def cov_factor(self) -> Tensor:
        """``S G (B, d, R)`` (m), torch's ``cov_factor``."""
        return self._std.unsqueeze(-1) * self.factor

    @functools.cached_property
    @full_precision
    def covariance(self) -> Tensor:
        factor = self.cov_factor
        return factor @ factor.mT + torch.diag_embed(self.log_var.exp())

    @functools.cached_property
    @full_precision
    def variance(self) -> Tensor:
        return self.cov_factor.square().sum(-1) + self.log_var.exp()

    @functools.cached_property
    @full_precision
    def joint_covariance(self) -> Tensor:
        """``(B, K, 3, 3)`` from the factor, without forming the ``d x d`` covariance (778
        vertices: 2334 x 2334 a hand)."""
        b, k = self.batch_size, self.num_joints
        per_point = self.cov_factor.reshape(b, k, JOINT_DIM, self.rank)
        noise = self.log_var.exp().reshape(b, k, JOINT_DIM)
        return per_point @ per_point.mT + torch.diag_embed(noise)

    @property
    def _wide(self) -> bool:
        """More columns than coordinates: the ``d x d`` capacitance is the smaller."""
        return self.rank > self.dim

    @functools.cached_property
    @full_precision
    def _capacitance_tril(self) -> Tensor:
        """``L`` with ``L L^T`` the smaller of ``I_R + G^T G`` and ``I_d + G G^T`` (whose
        determinants are equal), factorised in :attr:`capacitance_dtype` where set."""
        dtype = self.capacitance_dtype or self.dtype
        factor = self.factor.to(dtype)
        gram = factor @ factor.mT if self._wide else factor.mT @ factor
        eye = torch.eye(gram.shape[-1], device=self.device, dtype=dtype)
        return torch.linalg.cholesky(eye + gram).to(self.dtype)

    @full_precision
    def log_prob(self, value: Tensor) -> Tensor:
        w = self._flat_residual(value) / self._std
        if self._wide:  # r^T Sigma^-1 r = ||L^-1 w||^2, L L^T = I_d + G G^T
            v = torch.linalg.solve_triangular(self._capacitance_tril, w.unsqueeze(-1), upper=False)
            maha = v.squeeze(-1).square().sum(-1)
        else:
            projected = self.factor.mT @ w.unsqueeze(-1)  # (B, R, 1)
            v = torch.linalg.solve_triangular(self._capacitance_tril, projected, upper=False)
            maha = w.square().sum(-1) - v.squeeze(-1).square().sum(-1)
        log_det = self.log_var.sum(-1) + 2.0 * torch.diagonal(
            self._capacitance_tril, dim1=-2, dim2=-1
        ).log().sum(-1)
        return -0.5 * (maha + log_det + self.dim * LOG_2PI)

    @property
    def _noise_dim(self) -> int:
        return self.dim + self.rank

    def _noise(self, eps: Tensor) -> Tensor:
        shared, own = eps[..., self.dim :], eps[..., : self.dim]
        correlated = (self.factor @ shared.permute(1, 2, 0)).permute(2, 0, 1)  # (S, B, d)
        return self._std * (correlated + own)

    @full_precision
    def to_torch(self) -> torch.distributions.LowRankMultivariateNormal:
        return torch.distributions.LowRankMultivariateNormal(
            self.flat_mean, cov_factor=self.cov_factor, cov_diag=self.log_var.exp()
        )


@register_head
class LowRankHead(UncertaintyHead):
    """A low-rank plus diagonal covariance of rank :attr:`rank` (:class:`LowRankGaussian`):
    ``log_var = Linear(F, d)`` and the dimensionless ``factor = Linear(F, d R)``.

    ``factor`` keeps PyTorch's default initialisation: at ``G = 0`` the NLL's gradient with
    respect to ``G`` is zero, so a zero start would never leave the diagonal model.
    """

    kind = "low_rank"
    rank = 4
    parameter_note = "beyond the paper: d_o (R + 1) outputs"

    @classmethod
    def formula(cls, d_f: int, d_o: int) -> tuple[str, int]:
        return f"d_f d_o ({cls.rank} + 2)", d_f * d_o * (cls.rank + 2)

    def __init__(self, in_features: int, **kwargs) -> None:
        super().__init__(in_features, **kwargs)
        self.log_var = nn.Linear(in_features, self.out_dim)
        self.factor = nn.Linear(in_features, self.out_dim * self.rank)

    def distribution(self, features: Tensor, mean: Tensor) -> LowRankGaussian:
        factor = self.factor(features).reshape(features.shape[0], self.out_dim, self.rank)
        return LowRankGaussian(mean, self.log_var(features), factor)


@register_head
class LowRank16Head(LowRankHead):
    """:class:`LowRankHead` of rank 16."""

    kind = "low_rank_16"
    rank = 16
