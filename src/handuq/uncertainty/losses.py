"""The paper's uncertainty losses (Sec. 3), as functions and one :class:`UncertaintyLoss` module.

Convention:
    ``target (B, K, 3)`` joints (m), ``joint_mask (B, K)`` per-joint confidence in [0, 1]
    (HaMeR's 3-D keypoint confidence; ``None`` means all ones). Every function returns a
    per-hand ``(B,)`` tensor, summed over joints and coordinates; :class:`UncertaintyLoss`
    sums it over the batch, as HaMeR and the paper's release do (``loss.sum()``).

Terms (``r = y - mu``, ``v = exp(l)``):

- :func:`diagonal_nll`, paper Eq. 2: ``sum_i m_j(i) [r_i^2 / (2 v_i) + l_i / 2]`` (the
  constant ``log 2 pi / 2`` is dropped). The release adds 1e-6 to ``v``; we use
  ``exp(-l)`` exactly, which is finite for any finite ``l``.
- :func:`full_nll`, paper Eq. 4 from the precision Cholesky ``L``:
  ``1/2 ||L^T r||^2 - sum_i log L_ii``. A joint mask cannot be applied per joint to a
  correlated density; as in the release, a hand counts (weight ``min_j m_j``) only when all
  its joints are annotated. The release's Full loss is twice Eq. 4 (``2 sum a + ||L^T r||^2``);
  we follow the paper, i.e. the release's lambda corresponds to ``2 lambda`` here.
- :func:`sample_mse_mc`, paper Eq. 6 by Monte Carlo:
  ``1/N sum_n sum_j m_j ||y_j - (mu + W z_n)_j||^2`` with ``N`` reparameterised draws
  (independent per hand). For ours the same draws go through the fused
  :func:`handuq.uncertainty.sample_mse.shared_linear_sample_mse` (expanded square, Gram matrix,
  analytic
  backward); :func:`_sample_mse_of_draws` is the direct computation it is tested against.
- :func:`sample_mse_closed_form`, its expectation: ``sum_j m_j (||r_j||^2 + tr Sigma_jj)``,
  since ``E||r - W z||^2 = ||r||^2 + tr(W diag(v) W^T)``. Same value and same gradient in
  expectation, without sampling noise; equal to ``||r||^2 + tr(Sigma)`` without masks.
- :func:`exact_nll`: ``-log p(y)`` of the full distribution (for ours,
  ``N(mu, W diag(v) W^T)``), an option beyond the paper; masked like :func:`full_nll`.

Which NLL the paper uses ("paper") is each distribution's own ``paper_nll``: Diagonal Eq. 2;
Full Eq. 4; ours and its ablation Eq. 2 on ``(mu, l)``, i.e. on the latent variances before
``W`` (the release's ``HAMER_OURS`` feeds ``keypoint_3d_log_var`` to its diagonal NLL), so
``W`` is trained by the sample MSE alone; a parameterisation the paper does not have trains
with its exact NLL. The sample MSE applies where the distribution says so
(``trains_sample_mse``: ours and ours_wo_linear); for the other kinds ``mse`` is zero.

``nll="energy"`` replaces the NLL by the energy score of ``num_samples`` draws (in mm; each
distribution's ``energy_score``, its draws from ``score_draws``: whole MANO hands plus the
joint-space noise for the MANO tangent heads), a proper score of the draws themselves.

``nll="release"`` is each distribution's ``release_nll``, the forms of the release's code that
depart from the equations: Diagonal and ours add 1e-6 m^2 to each variance in the squared-error
part, and Full is twice Eq. 4 and counts a hand only when its confidences sum to ``K``. The
``paper`` training preset uses it, so that its loss equals the release's term by term
(``docs/training.md``).

In expectation the sample MSE only shrinks ``W`` (and ``v``) toward zero, so the absolute scale
of the paper's covariance is not calibrated; ``docs/uncertainty.md`` ("What the sample MSE
does to W: shrinkage") derives it and says which uses stay meaningful.
"""

from __future__ import annotations

import math
from typing import Literal

import torch
from torch import Tensor, nn

from handuq.uncertainty.gaussian import JointGaussian
from handuq.uncertainty.loss_settings import LAMBDA_MSE, LAMBDA_NLL, NLL_FORMS, NUM_SAMPLES
from handuq.uncertainty.nll import check_target, diagonal_nll, full_nll

__all__ = [
    "diagonal_nll",
    "full_nll",
    "exact_nll",
    "sample_mse_mc",
    "sample_mse_closed_form",
    "paper_nll",
    "UncertaintyLoss",
]


def exact_nll(
    distribution: JointGaussian, target: Tensor, joint_mask: Tensor | None = None
) -> Tensor:
    """``-log p(target)`` per hand ``(B,)`` under the full distribution (beyond the paper).

    Includes the ``d/2 log 2 pi`` constant; a hand counts with weight ``min_j m_j``.
    """
    return distribution.exact_nll(target, joint_mask)


def sample_mse_mc(
    distribution: JointGaussian,
    target: Tensor,
    joint_mask: Tensor | None = None,
    num_samples: int = NUM_SAMPLES,
    generator: torch.Generator | None = None,
) -> Tensor:
    """Paper Eq. 6 by Monte Carlo, per hand ``(B,)``.

    ``1/N sum_n sum_j m_j ||y_j - s_nj||^2`` with ``s = distribution.rsample((N,))``,
    ``N = num_samples``, computed by the distribution's ``sample_mse`` (for
    :class:`~handuq.uncertainty.heads.ours.SharedLinearGaussian` the same standard normal
    draws go through :func:`handuq.uncertainty.sample_mse.shared_linear_sample_mse`, which never
    forms ``mu + W z_n``).
    """
    return distribution.sample_mse(target, joint_mask, num_samples, generator)


def sample_mse_closed_form(
    distribution: JointGaussian, target: Tensor, joint_mask: Tensor | None = None
) -> Tensor:
    """The expectation of :func:`sample_mse_mc`, per hand ``(B,)``.

    ``sum_j m_j (||y_j - mu_j||^2 + tr Sigma_jj)``; for ours ``tr Sigma_jj`` is the
    ``j``-th block of ``tr(W diag(v) W^T)``.
    """
    mask = check_target(target, distribution.mean, joint_mask)
    squared = (target.to(distribution.dtype) - distribution.mean).square().sum(-1)
    return (mask * (squared + distribution.uncertainty)).sum(-1)


def paper_nll(
    distribution: JointGaussian, target: Tensor, joint_mask: Tensor | None = None
) -> Tensor:
    """The NLL the paper trains each parameterisation with, per hand ``(B,)``: the
    distribution's ``paper_nll`` (Diagonal and ours with its ablation: Eq. 2 on
    ``(mean, log_var)``; Full: Eq. 4; a parameterisation beyond the paper: its exact NLL)."""
    check_target(target, distribution.mean, joint_mask)
    return distribution.paper_nll(target, joint_mask)


class UncertaintyLoss(nn.Module):
    """``lambda_nll L_NLL + lambda_mse L_MSE``, the uncertainty part of the paper's Eq. 7.

    ``L_DETER`` (HaMeR's keypoint and MANO losses) belongs to the training module.

    Args:
        lambda_nll, lambda_mse: the paper's weights (5e-4 each).
        num_samples: ``N``, the Monte Carlo draws per hand of ``mse="mc"`` (the paper's 25).
        mse: ``"mc"`` (paper, ``N`` draws from the distribution) or ``"closed_form"`` (same
            expectation and expected gradient, no sampling).
        nll: ``"paper"`` (see :func:`paper_nll`), ``"exact"`` (:func:`exact_nll`) or
            ``"release"`` (the release's code: Diagonal and ours add 1e-6 m^2 to the variance
            of the squared error; Full is twice Eq. 4 over whole hands only; the
            distribution's ``release_nll``).
        pose_gradient: ``False`` stops the gradient of these terms into the mean (the pose
            then trains on the deterministic losses alone; the uncertainty is fitted around it).

    Called as ``loss(distribution, target_joints_m (B, K, 3), joint_mask (B, K) | None,
    generator=None)``; returns scalar ``nll``, ``mse`` and ``loss`` (weighted sum), each
    summed over the batch. ``distribution=None`` (deterministic head) gives zeros. The MSE
    applies where ``distribution.trains_sample_mse`` (ours, ours_wo_linear); zero otherwise.
    """

    def __init__(
        self,
        lambda_nll: float = LAMBDA_NLL,
        lambda_mse: float = LAMBDA_MSE,
        num_samples: int = NUM_SAMPLES,
        mse: Literal["mc", "closed_form"] = "mc",
        nll: Literal["paper", "exact", "release"] = "paper",
        pose_gradient: bool = True,
    ) -> None:
        super().__init__()
        if mse not in ("mc", "closed_form"):
            raise ValueError(f"mse: expected 'mc' or 'closed_form', got {mse!r}")
        if nll not in NLL_FORMS:
            raise ValueError(f"nll: expected one of {', '.join(NLL_FORMS)}, got {nll!r}")
        if not (math.isfinite(lambda_nll) and math.isfinite(lambda_mse)):
            raise ValueError("lambda_nll, lambda_mse: expected finite weights")
        if isinstance(num_samples, bool) or not isinstance(num_samples, int) or num_samples < 1:
            raise ValueError(f"num_samples: expected a positive integer, got {num_samples!r}")
        self.lambda_nll = lambda_nll
        self.lambda_mse = lambda_mse
        self.num_samples = num_samples
        self.mse = mse
        self.nll = nll
        self.pose_gradient = bool(pose_gradient)

    def forward(
        self,
        distribution: JointGaussian | None,
        target_joints_m: Tensor,
        joint_mask: Tensor | None = None,
        generator: torch.Generator | None = None,
    ) -> dict[str, Tensor]:
        if distribution is None:
            zero = target_joints_m.new_zeros(())
            return {"nll": zero, "mse": zero, "loss": zero}
        if not self.pose_gradient:
            distribution = distribution.detach_mean()
        with torch.autocast(device_type=distribution.device.type, enabled=False):
            target = target_joints_m.to(distribution.dtype)
            if self.nll == "paper":
                nll = paper_nll(distribution, target, joint_mask).sum()
            elif self.nll == "release":
                check_target(target, distribution.mean, joint_mask)
                nll = distribution.release_nll(target, joint_mask).sum()
            elif self.nll == "energy":
                nll = distribution.energy_score(
                    target, joint_mask, self.num_samples, generator
                ).sum()
            else:
                nll = exact_nll(distribution, target, joint_mask).sum()
            if not distribution.trains_sample_mse:
                mse = nll.new_zeros(())
            elif self.mse == "mc":
                mse = sample_mse_mc(
                    distribution, target, joint_mask, self.num_samples, generator
                ).sum()
            else:
                mse = sample_mse_closed_form(distribution, target, joint_mask).sum()
            loss = self.lambda_nll * nll + self.lambda_mse * mse
        return {"nll": nll, "mse": mse, "loss": loss}

    def extra_repr(self) -> str:
        return (
            f"lambda_nll={self.lambda_nll}, lambda_mse={self.lambda_mse},"
            f" num_samples={self.num_samples}, mse={self.mse!r}, nll={self.nll!r},"
            f" pose_gradient={self.pose_gradient}"
        )


def _sample_mse_of_draws(
    distribution: JointGaussian,
    target: Tensor,
    mask: Tensor | None,
    num_samples: int,
    generator: torch.Generator | None,
) -> Tensor:
    """:func:`sample_mse_mc` from the ``(N, B, K, 3)`` draws themselves (the base class's
    unfused ``sample_mse``, for any distribution): the reference the fused path is tested
    against."""
    return JointGaussian.sample_mse(distribution, target, mask, num_samples, generator)
