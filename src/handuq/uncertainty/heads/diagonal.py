"""Independent coordinates (the paper's Diagonal, Eq. 1-2): ``Sigma = diag(exp(log_var))``.

==================  =========================  ==========================================
kind                handuq readout             release key
==================  =========================  ==========================================
diagonal            ``log_var``  (F -> d)      ``dec3dkeypoint.0``
==================  =========================  ==========================================
"""

from __future__ import annotations

import functools

import torch
from torch import Tensor, nn

from handuq.uncertainty.gaussian import LOG_2PI, JointGaussian, check_shape, full_precision, promote
from handuq.uncertainty.heads.base import UncertaintyHead, register_head
from handuq.uncertainty.nll import RELEASE_VARIANCE_FLOOR_M2, diagonal_nll

__all__ = ["DiagonalGaussian", "DiagonalHead"]


class DiagonalGaussian(JointGaussian):
    """Independent coordinates: ``Sigma = diag(exp(log_var))`` (paper Eq. 1, Fig. 1b).

    Args:
        mean: ``(B, K, 3)`` (m).
        log_var: ``(B, 3K)`` log-variances (log m^2), joint-major.

    Maths, with ``v = exp(l)`` and ``r = y - mu``::

        log p(y) = -1/2 [ sum_i r_i^2 / v_i + sum_i l_i + d log(2 pi) ]
        y = mu + sqrt(v) * eps
    """

    def __init__(self, mean: Tensor, log_var: Tensor) -> None:
        super().__init__(mean)
        check_shape("log_var", log_var, (self.batch_size, self.dim))
        self.log_var = promote(log_var).to(self.dtype)

    def _parameters(self) -> tuple[Tensor, Tensor]:
        return self._mean, self.log_var

    @functools.cached_property
    def variance(self) -> Tensor:
        return self.log_var.exp()

    @functools.cached_property
    def covariance(self) -> Tensor:
        return torch.diag_embed(self.variance)

    @functools.cached_property
    def joint_covariance(self) -> Tensor:
        return torch.diag_embed(self.variance.reshape(self.batch_size, self.num_joints, 3))

    @full_precision
    def log_prob(self, value: Tensor) -> Tensor:
        r = self._flat_residual(value)
        maha = (r.square() * torch.exp(-self.log_var)).sum(-1)
        return -0.5 * (maha + self.log_var.sum(-1) + self.dim * LOG_2PI)

    def _noise(self, eps: Tensor) -> Tensor:
        return eps * torch.exp(0.5 * self.log_var)

    def paper_nll(self, target: Tensor, joint_mask: Tensor | None = None) -> Tensor:
        """Paper Eq. 2 on ``(mean, log_var)`` (:func:`~handuq.uncertainty.nll.diagonal_nll`)."""
        return diagonal_nll(self._mean, self.log_var, target, joint_mask)

    def release_nll(self, target: Tensor, joint_mask: Tensor | None = None) -> Tensor:
        """Eq. 2 with the release's 1e-6 m^2 added to the variance of the squared error."""
        return diagonal_nll(self._mean, self.log_var, target, joint_mask, RELEASE_VARIANCE_FLOOR_M2)

    @full_precision
    def to_torch(self) -> torch.distributions.MultivariateNormal:
        scale = torch.diag_embed(torch.exp(0.5 * self.log_var))
        return torch.distributions.MultivariateNormal(self.flat_mean, scale_tril=scale)


@register_head
class DiagonalHead(UncertaintyHead):
    """Independent coordinates: ``log_var = Linear(F, d)`` -> :class:`DiagonalGaussian`."""

    kind = "diagonal"
    in_release = True

    @classmethod
    def formula(cls, d_f: int, d_o: int) -> tuple[str, int]:
        return "2 d_f d_o", 2 * d_f * d_o

    def __init__(self, in_features: int, **kwargs) -> None:
        super().__init__(in_features, **kwargs)
        self.log_var = nn.Linear(in_features, self.out_dim)

    def distribution(self, features: Tensor, mean: Tensor) -> DiagonalGaussian:
        return DiagonalGaussian(mean, self.log_var(features))
