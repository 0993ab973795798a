"""The paper's Monte Carlo sample MSE (Eq. 6) for ``y = mu + W z``, fused.

Convention:
    ``residual (B, d) = y - mu`` (m), ``log_var (B, d)`` of the latent ``z`` (log m^2),
    ``weight W (d, d)`` shared by the batch or ``None`` (``W = I``), ``mask (B, d)``
    per-coordinate weights or ``None``; ``eps (N, B, d)`` are ``N`` independent standard
    normal draws per hand, drawn here with one ``torch.randn`` from ``generator`` (the call
    :meth:`~handuq.uncertainty.heads.ours.SharedLinearGaussian.rsample` makes, so the same
    generator
    state gives the same draws). With ``s = exp(l / 2)`` and ``z_n = s * eps_n`` the per-hand
    loss ``(B,)`` is::

        L = 1/N sum_n ||r - W z_n||_m^2
          = ||r||_m^2 - 2/N u^T z_sum + 1/N q,   u = W^T (m r),  z_sum = sum_n z_n,
        q = sum_n ||W z_n||_m^2                 (the only O(N d^2) part).

    This is the same function of the same draws as ``mean + W z`` from
    :meth:`~handuq.uncertainty.heads.ours.SharedLinearGaussian.rsample` followed by the squared
    error
    (``handuq.uncertainty.losses._sample_mse_of_draws``, the reference it is tested against),
    without the
    ``(N, B, d)`` draws, their residuals and squares, and their backward; the normals are
    scaled into ``Z`` in place.

How ``q`` is computed (and differentiated by hand, in :class:`_SharedLinearSampleMSE`):

- ``W = None``: ``q = sum_i m_i v_i sum_n eps_ni^2 = sum dq/dl``, O(N B d).
- Gram (no mask and ``2 d < N B``): with ``G = W^T W`` (O(d^3)) and ``P = Z G`` (one
  O(N B d^2) matmul), ``q = sum_n z_n^T G z_n = sum (Z * P)``; since ``dq/dz_n = 2 P_n``,
  ``dq/dl = sum_n z_n * P_n`` is already known and the backward needs only
  ``dq/dG = Z^T Z`` (one more matmul) and ``dq/dW = 2 W dq/dG`` (O(d^3)): two O(N B d^2)
  matmuls against three for autograd through the draws, which pays for the two O(d^3) ones
  when ``2 d < N B``.
- draws (a mask, or ``2 d >= N B``): ``Y = Z W^T`` and ``q = sum m Y^2``; the backward is
  the two matmuls ``dW = (2 m Y)^T Z`` and ``dZ = (2 m Y) W``, with no elementwise chain.
"""

from __future__ import annotations

import torch
from torch import Tensor

__all__ = ["shared_linear_sample_mse"]


def _use_gram(dim: int, rows: int, mask: Tensor | None) -> bool:
    """Gram path for ``rows = N B`` draws of dimension ``d``: no mask and ``2 d < N B``."""
    return mask is None and 2 * dim < rows


def _masked(values: Tensor, mask: Tensor | None) -> Tensor:
    return values if mask is None else mask * values


class _SharedLinearSampleMSE(torch.autograd.Function):
    """``L (B,)`` of the module docstring; analytic backward, itself not differentiable
    (``create_graph=True`` raises).

    Saves ``r``, ``W``, the mask, ``z_sum``, ``u`` and, by path: ``dq/dl (B, d)`` (``W =
    None``), ``Z (N, B, d)`` and ``dq/dl`` (Gram), or ``Z`` and ``Y = Z W^T (N, B, d)`` (draws).
    """

    @staticmethod
    def forward(
        ctx,
        residual: Tensor,
        log_var: Tensor,
        weight: Tensor | None,
        mask: Tensor | None,
        num_samples: int,
        generator: torch.Generator | None,
    ) -> Tensor:
        batch, dim = residual.shape
        eps = torch.randn(
            (num_samples, batch, dim),
            generator=generator,
            device=residual.device,
            dtype=residual.dtype,
        )
        std = torch.exp(0.5 * log_var)  # (B, d)
        m_r = _masked(residual, mask)
        ctx.path = "identity" if weight is None else "draws"
        if weight is None:
            z = None
            z_sum = std * eps.sum(0)
            u = m_r
            kept = _masked(eps.square_().sum(0).mul_(std.square()), mask)  # dq/dl
            q_terms = kept
        else:
            z = eps.mul_(std)  # (N, B, d)
            z_sum = z.sum(0)
            u = m_r @ weight  # (B, d): W^T (m r) per hand
            if _use_gram(dim, num_samples * batch, mask):
                ctx.path = "gram"
                gz = torch.mm(z.view(-1, dim), weight.mT @ weight).view(z.shape)  # G z_n
                kept = gz.mul_(z).sum(0)  # (B, d): sum_n z_n * G z_n = dq/dl
                q_terms = kept
            else:
                kept = torch.mm(z.view(-1, dim), weight.mT).view(z.shape)  # Y: W z_n
                q_terms = _masked(kept.square().sum(0), mask)
        per_coord = torch.addcmul(q_terms, u, z_sum, value=-2.0)
        per_coord = torch.addcmul(per_coord, m_r, residual, value=float(num_samples))
        ctx.num_samples = num_samples
        ctx.save_for_backward(residual, weight, mask, z_sum, u, z, kept)
        return per_coord.sum(-1).div_(num_samples)

    @staticmethod
    def backward(ctx, grad: Tensor) -> tuple[Tensor | None, ...]:
        if torch.is_grad_enabled():  # create_graph=True: the gradients would have no graph
            raise RuntimeError(
                "shared_linear_sample_mse has no double backward (create_graph=True): its "
                "gradients are computed analytically and carry no graph"
            )
        residual, weight, mask, z_sum, u, z, kept = ctx.saved_tensors
        n = ctx.num_samples
        per_hand = grad.unsqueeze(-1) / n  # (B, 1): a / N
        w_z_sum = z_sum if weight is None else z_sum @ weight.mT
        grad_residual = torch.add(residual, w_z_sum, alpha=-1.0 / n)
        grad_residual = _masked(grad_residual.mul_(2.0 * n * per_hand), mask)
        cross_log_var = u * z_sum
        if ctx.path != "draws":  # dq/dl kept
            grad_log_var = (kept - cross_log_var).mul_(per_hand)
        if weight is None:
            return grad_residual, grad_log_var, None, None, None, None
        dim = weight.shape[0]
        cross_weight = (per_hand * _masked(residual, mask)).mT @ z_sum  # sum_b a/N m r z_sum^T
        # (B, d) factors: (N, B, d) * (B, d) is a fast broadcast, (N, B, d) * (B, 1) is not
        if ctx.path == "gram":
            rows = z.view(-1, dim)
            if grad.stride(0) == 0:  # an expanded scalar (from a .sum()): one a for all hands
                grad_gram = (rows.mT @ rows).mul_(per_hand[0])
            else:
                grad_gram = (z * per_hand.expand(-1, dim).contiguous()).view(-1, dim).mT @ rows
            grad_weight = torch.addmm(cross_weight, weight, grad_gram, beta=-2.0, alpha=2.0)
        else:
            coefficient = _masked((2.0 * per_hand).expand(-1, dim), mask).contiguous()
            grad_y = (kept * coefficient).view(-1, dim)  # (N B, d)
            grad_weight = torch.addmm(cross_weight, grad_y.mT, z.view(-1, dim), beta=-2.0)
            grad_z = (grad_y @ weight).view(z.shape)
            grad_log_var = grad_z.mul_(z).sum(0).mul_(0.5) - per_hand * cross_log_var
        return grad_residual, grad_log_var, grad_weight, None, None, None


def shared_linear_sample_mse(
    residual: Tensor,
    log_var: Tensor,
    weight: Tensor | None,
    num_samples: int,
    mask: Tensor | None = None,
    generator: torch.Generator | None = None,
) -> Tensor:
    """``1/N sum_n ||r - W (exp(l/2) eps_n)||_m^2`` per hand ``(B,)``, ``N`` fresh draws;
    differentiable once (``create_graph=True`` raises).

    Args:
        residual: ``(B, d)`` target minus mean (m).
        log_var: ``(B, d)`` latent log-variances (log m^2).
        weight: ``(d, d)`` shared ``W``, or ``None`` for ``W = I``.
        num_samples: ``N``, standard normal draws per hand.
        mask: ``(B, d)`` per-coordinate weights, or ``None`` for all ones.
        generator: source of the ``(N, B, d)`` normals.
    """
    return _SharedLinearSampleMSE.apply(residual, log_var, weight, mask, num_samples, generator)
