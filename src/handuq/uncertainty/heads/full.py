"""A full covariance through its precision Cholesky factor (the paper's Full, Eq. 3-4).

==================  =========================  ==========================================
kind                handuq readout             release key
==================  =========================  ==========================================
full                ``precision_diag`` (F->d)  ``dec3dkeypoint_diag``
full                ``precision_offdiag``      ``dec3dkeypoint_cov`` (F -> d(d-1)/2 = 1953)
==================  =========================  ==========================================

As in the release, the precision Cholesky factor ``L`` has diagonal ``L_ii = exp(-a_i)`` with
``a = precision_diag(features)`` (so ``a_i`` is a log standard deviation and
``log det Sigma = 2 sum a``) and strictly-lower entries ``precision_offdiag(features)`` in
row-major order (``torch.tril_indices(d, d, -1)``, the same order as numpy's
``tril_indices(63, -1)`` that the release uses).
"""

from __future__ import annotations

import functools

import torch
from torch import Tensor, nn

from handuq.uncertainty import gaussian
from handuq.uncertainty.gaussian import LOG_2PI, JointGaussian, check_shape, full_precision, promote
from handuq.uncertainty.heads.base import UncertaintyHead, register_head
from handuq.uncertainty.linalg import lower_inverse, symmetrised, tril_inverse_blocked
from handuq.uncertainty.nll import full_nll, full_nll_release

__all__ = ["FullGaussian", "FullHead"]


class FullGaussian(JointGaussian):
    """Full covariance through its precision: ``Psi = Sigma^-1 = L L^T`` (paper Eq. 4).

    The paper's Full baseline regresses the precision directly because inverting a
    regressed covariance is unstable (Sec. 3.1).

    Args:
        mean: ``(B, K, 3)`` (m).
        precision_tril: ``(B, d, d)`` lower-triangular ``L`` with a positive diagonal
            (1/m). Only the lower triangle is read; positivity is the caller's contract
            (:class:`FullHead` builds the diagonal as ``exp(-a)``).

    Maths, with ``r = y - mu``::

        log p(y) = -1/2 ||L^T r||^2 + sum_i log L_ii - d/2 log(2 pi)      O(d^2) per hand
        Sigma    = L^-T L^-1                 (one triangular inverse per hand, O(d^3))
        y        = mu + L^-T eps             (a triangular solve; Cov = L^-T L^-1)
    """

    def __init__(self, mean: Tensor, precision_tril: Tensor) -> None:
        super().__init__(mean)
        check_shape("precision_tril", precision_tril, (self.batch_size, self.dim, self.dim))
        self.precision_tril = torch.tril(promote(precision_tril).to(self.dtype))

    def _parameters(self) -> tuple[Tensor, Tensor]:
        return self._mean, self.precision_tril

    @functools.cached_property
    def precision(self) -> Tensor:
        """``(B, d, d)`` precision ``L L^T`` (1/m^2), symmetrised against round-off."""
        return symmetrised(self.precision_tril @ self.precision_tril.mT)

    @functools.cached_property
    @full_precision
    def _inverse_tril(self) -> Tensor:
        """``L^-1 (B, d, d)``, lower triangular."""
        return lower_inverse(self.precision_tril)

    @functools.cached_property
    @full_precision
    def covariance(self) -> Tensor:
        inv = self._inverse_tril
        return symmetrised(inv.mT @ inv)

    @functools.cached_property
    @full_precision
    def variance(self) -> Tensor:
        # diag(L^-T L^-1)_i = sum_k (L^-1)_{ki}^2: column norms of L^-1
        return self._inverse_tril.square().sum(-2)

    @full_precision
    def log_prob(self, value: Tensor) -> Tensor:
        r = self._flat_residual(value)
        z = (r.unsqueeze(-2) @ self.precision_tril).squeeze(-2)  # r^T L = (L^T r)^T
        log_det_l = torch.diagonal(self.precision_tril, dim1=-2, dim2=-1).log().sum(-1)
        return -0.5 * z.square().sum(-1) + log_det_l - 0.5 * self.dim * LOG_2PI

    def _noise(self, eps: Tensor) -> Tensor:
        # solve L^T x = eps for all draws of a hand at once: x = L^-T eps, columns (B, d, S)
        columns = eps.permute(1, 2, 0)
        x = torch.linalg.solve_triangular(self.precision_tril.mT, columns, upper=True)
        return x.permute(2, 0, 1)

    def paper_nll(self, target: Tensor, joint_mask: Tensor | None = None) -> Tensor:
        """Paper Eq. 4 from the precision Cholesky (:func:`~handuq.uncertainty.nll.full_nll`)."""
        return full_nll(self._mean, self.precision_tril, target, joint_mask)

    def release_nll(self, target: Tensor, joint_mask: Tensor | None = None) -> Tensor:
        """Twice Eq. 4, whole hands only (:func:`~handuq.uncertainty.nll.full_nll_release`)."""
        return full_nll_release(self._mean, self.precision_tril, target, joint_mask)

    def export_terms(self, full_covariance: bool) -> tuple[Tensor, ...]:
        """The covariance ``L^-T L^-1`` through :func:`tril_inverse_blocked` (no solve)."""
        inverse = tril_inverse_blocked(self.precision_tril)
        return gaussian.terms_of_covariance(inverse.mT @ inverse, full_covariance)

    @full_precision
    def to_torch(self) -> torch.distributions.MultivariateNormal:
        return torch.distributions.MultivariateNormal(
            self.flat_mean, precision_matrix=self.precision
        )


@register_head
class FullHead(UncertaintyHead):
    """Full precision Cholesky factor (release layout, see the module docstring).

    ``precision_diag = Linear(F, d)`` gives ``L_ii = exp(-a_i)``; ``precision_offdiag =
    Linear(F, d(d-1)/2)`` fills the strictly-lower triangle row by row.

    Initialisation: ``precision_offdiag`` starts at zero (weights and bias), so a fresh head
    predicts a diagonal precision and is as well conditioned as the Diagonal head. (The
    release keeps PyTorch's default init, whose random factor has a condition number near
    1e20, numerically not positive definite in float32; long fine-tunes recover from it,
    short ones do not.) Gradients still reach every entry, since the features are non-zero.
    """

    kind = "full"
    in_release = True
    parameter_note = (
        "fewer than the formula: a Cholesky factor needs d_o(d_o+1)/2 outputs, not d_o^2"
    )

    @classmethod
    def formula(cls, d_f: int, d_o: int) -> tuple[str, int]:
        return "d_f (d_o + d_o^2)", d_f * (d_o + d_o**2)

    def __init__(self, in_features: int, **kwargs) -> None:
        super().__init__(in_features, **kwargs)
        d = self.out_dim
        self.precision_diag = nn.Linear(in_features, d)
        self.precision_offdiag = nn.Linear(in_features, d * (d - 1) // 2)
        nn.init.zeros_(self.precision_offdiag.weight)
        nn.init.zeros_(self.precision_offdiag.bias)
        rows, cols = torch.tril_indices(d, d, offset=-1)
        self.register_buffer("_tril_rows", rows, persistent=False)
        self.register_buffer("_tril_cols", cols, persistent=False)

    def precision_tril(self, features: Tensor) -> Tensor:
        """``(B, d, d)`` lower-triangular ``L`` with ``precision = L L^T``."""
        log_std = self.precision_diag(features)
        offdiag = self.precision_offdiag(features)
        d = self.out_dim
        tril = offdiag.new_zeros(features.shape[0], d, d)
        tril[:, self._tril_rows, self._tril_cols] = offdiag
        return tril + torch.diag_embed(torch.exp(-log_std.to(offdiag.dtype)))

    def distribution(self, features: Tensor, mean: Tensor) -> FullGaussian:
        return FullGaussian(mean, self.precision_tril(features))
