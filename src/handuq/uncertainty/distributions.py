"""Gaussian distributions over the hand joints: the paper's uncertainty parameterisations.

Convention:
    A distribution describes ``B`` hands of ``K`` joints in 3-D (``K = 21`` by default, see
    :mod:`handuq.topology`; any ``K`` works, e.g. 778 vertices). The flattened vector is
    joint-major, ``d = 3 K``: ``[x0, y0, z0, x1, y1, z1, ...]``. Units are those of ``mean``
    (metres in handuq), so covariances are in m^2.

Every class derives all quantities lazily from one canonical factor and shares one interface
(:class:`JointGaussian`): ``mean (B, K, 3)``, ``covariance (B, d, d)``, ``variance (B, d)``,
``joint_covariance (B, K, 3, 3)``, ``uncertainty (B, K)`` (trace of each joint's 3x3 block,
the paper's per-joint uncertainty), ``linear_map(M (Q, d)) -> (mean (B, Q), cov (B, Q, Q))``
(derived quantities such as bone vectors), ``log_prob(y (B, K, 3)) -> (B,)``,
``rsample(sample_shape) -> (*sample_shape, B, K, 3)`` and ``to_torch()``.

========================  ==============================  =================================
class                     canonical factor                covariance
========================  ==============================  =================================
DiagonalGaussian          log-variance ``l (B, d)``       ``diag(exp(l))``
FullGaussian              precision Cholesky ``L``        ``(L L^T)^-1``
SharedLinearGaussian      ``l (B, d)`` and ``W (d, d)``   ``W diag(exp(l)) W^T`` (W shared)
========================  ==============================  =================================

Numerics: parameters in float16/bfloat16 are promoted to float32 on construction and every
computation runs with autocast disabled, so a distribution built inside a bfloat16 autocast
region does its exponentials, solves and factorisations in float32.
"""

from __future__ import annotations

import functools
import math
from collections.abc import Callable, Sequence
from typing import TypeVar

import torch
from torch import Tensor

from handuq.topology import JOINT_DIM
from handuq.uncertainty.linalg import lower_inverse, symmetrised, tril_inverse_blocked
from handuq.uncertainty.nll import (
    RELEASE_VARIANCE_FLOOR_M2,
    check_target,
    diagonal_nll,
    full_nll,
    full_nll_release,
    hand_weight,
)
from handuq.uncertainty.sample_mse import shared_linear_sample_mse

__all__ = [
    "JointGaussian",
    "DiagonalGaussian",
    "FullGaussian",
    "SharedLinearGaussian",
]

LOG_2PI = math.log(2.0 * math.pi)

_T = TypeVar("_T")
_Generator = torch.Generator | None


def _full_precision(method: Callable[..., _T]) -> Callable[..., _T]:
    """Run ``method`` with autocast disabled on the distribution's device."""

    @functools.wraps(method)
    def wrapper(self: JointGaussian, *args, **kwargs) -> _T:
        with torch.autocast(device_type=self.device.type, enabled=False):
            return method(self, *args, **kwargs)

    return wrapper


def _promote(tensor: Tensor) -> Tensor:
    """Promote 16-bit floating tensors to float32; leave float32/float64 untouched."""
    if tensor.dtype in (torch.float16, torch.bfloat16):
        return tensor.float()
    return tensor


def _check_shape(name: str, tensor: Tensor, expected: Sequence[int | None]) -> None:
    """Raise ``ValueError`` naming ``name``, the expected and the received shape."""
    ok = tensor.dim() == len(expected) and all(
        e is None or e == s for e, s in zip(expected, tensor.shape, strict=True)
    )
    if not ok:
        wanted = "(" + ", ".join("*" if e is None else str(e) for e in expected) + ")"
        raise ValueError(f"{name}: expected shape {wanted}, got {tuple(tensor.shape)}")


class JointGaussian:
    """Base class and contract: a Gaussian over ``K`` 3-D points per hand, batch ``B``.

    Args:
        mean: ``(B, K, 3)``, the predicted joints (m).

    Subclasses implement ``covariance``, ``variance``, ``log_prob``, ``_noise`` (zero-mean
    reparameterised draws, flat) and ``to_torch``; ``joint_covariance`` and ``uncertainty``
    are derived here and may be overridden where the structure gives them cheaper.

    Training behaviour lives with the distribution too, so losses and exports never branch
    on its class: ``paper_nll`` (the NLL the paper trains it with; its exact NLL for a
    parameterisation beyond the paper), ``trains_sample_mse`` and ``sample_mse`` (the paper's
    Eq. 6), ``export_terms`` (covariances in operations ONNX can export).
    """

    trains_sample_mse: bool = False  # whether the paper's sample MSE (Eq. 6) applies

    def __init__(self, mean: Tensor) -> None:
        if mean.dim() != 3 or mean.shape[-1] != JOINT_DIM:
            raise ValueError(f"mean: expected shape (B, K, {JOINT_DIM}), got {tuple(mean.shape)}")
        self._mean = _promote(mean)

    # --- shape -------------------------------------------------------------------------
    @property
    def mean(self) -> Tensor:
        """``(B, K, 3)`` mean joints."""
        return self._mean

    @property
    def batch_size(self) -> int:
        return self._mean.shape[0]

    @property
    def num_joints(self) -> int:
        """``K``, the number of 3-D points."""
        return self._mean.shape[1]

    @property
    def dim(self) -> int:
        """``d = 3 K``, the event dimension."""
        return self.num_joints * JOINT_DIM

    @property
    def device(self) -> torch.device:
        return self._mean.device

    @property
    def dtype(self) -> torch.dtype:
        return self._mean.dtype

    @property
    def flat_mean(self) -> Tensor:
        """``(B, d)`` joint-major flattened mean."""
        return self._mean.reshape(self.batch_size, self.dim)

    # --- derived statistics ----------------------------------------------------------
    @property
    def covariance(self) -> Tensor:
        """``(B, d, d)`` covariance (m^2)."""
        raise NotImplementedError

    @property
    def variance(self) -> Tensor:
        """``(B, d)`` marginal variances, the diagonal of ``covariance``."""
        return torch.diagonal(self.covariance, dim1=-2, dim2=-1)

    @functools.cached_property
    @_full_precision
    def joint_covariance(self) -> Tensor:
        """``(B, K, 3, 3)``: the 3x3 diagonal block of ``covariance`` for each joint."""
        return diagonal_blocks(self.covariance).clone()  # its own memory, not a view

    @functools.cached_property
    def uncertainty(self) -> Tensor:
        """``(B, K)``: trace of each joint's 3x3 block (m^2), the per-joint uncertainty."""
        return self.variance.reshape(self.batch_size, self.num_joints, JOINT_DIM).sum(-1)

    @_full_precision
    def linear_map(self, matrix: Tensor) -> tuple[Tensor, Tensor]:
        """The Gaussian of ``M y`` for a linear map ``matrix (Q, d)`` of the flat joint vector:
        ``(mean (B, Q), covariance (B, Q, Q))``, i.e. ``M mu`` and ``M Sigma M^T``.

        For the quantities a downstream task reads: a bone vector (rows ``+I`` at the child's
        coordinates, ``-I`` at the parent's), a grasp aperture (two fingertips), a palm centre;
        :mod:`handuq.evaluation.correlation` holds such maps. Their covariance needs the
        cross-joint terms, which the per-joint blocks lack.
        """
        _check_shape("matrix", matrix, (None, self.dim))
        matrix = matrix.to(device=self.device, dtype=self.dtype)
        return self.flat_mean @ matrix.mT, symmetrised(matrix @ self.covariance @ matrix.mT)

    # --- density and sampling -------------------------------------------------------
    def log_prob(self, value: Tensor) -> Tensor:
        """Exact Gaussian log density of ``value (B, K, 3)``; returns ``(B,)``."""
        raise NotImplementedError

    def _noise(self, eps: Tensor) -> Tensor:
        """Map standard normal ``eps (S, B, n)`` to zero-mean draws ``(S, B, d)``."""
        raise NotImplementedError

    @property
    def _noise_dim(self) -> int:
        """``n``, the standard normals one draw takes (``d`` unless a subclass needs more)."""
        return self.dim

    @_full_precision
    def rsample(
        self,
        sample_shape: Sequence[int] = (),
        generator: torch.Generator | None = None,
    ) -> Tensor:
        """Reparameterised draws ``(*sample_shape, B, K, 3)``: ``mean + A eps``, eps ~ N(0, I).

        Gradients flow into every parameter; ``generator`` makes the draws reproducible.
        """
        shape = torch.Size(sample_shape)
        count = math.prod(shape)
        eps = torch.randn(
            (count, self.batch_size, self._noise_dim),
            generator=generator,
            device=self.device,
            dtype=self.dtype,
        )
        draws = self.flat_mean + self._noise(eps)
        return draws.reshape(*shape, self.batch_size, self.num_joints, JOINT_DIM)

    def to_torch(self) -> torch.distributions.MultivariateNormal:
        """The equivalent ``torch.distributions.MultivariateNormal`` over the flat ``(B, d)``."""
        raise NotImplementedError

    def _flat_residual(self, value: Tensor) -> Tensor:
        """``(B, d)``: ``value - mean`` flattened, after checking ``value (B, K, 3)``."""
        _check_shape("value", value, tuple(self._mean.shape))
        return (value.to(self.dtype) - self._mean).reshape(self.batch_size, self.dim)

    def __repr__(self) -> str:
        return (
            f"{type(self).__name__}(batch_size={self.batch_size}, num_joints={self.num_joints},"
            f" dtype={self.dtype})"
        )

    def _parameters(self) -> tuple[Tensor | None, ...]:
        """The constructor's tensor arguments, in order, ``mean`` first (subclasses)."""
        raise NotImplementedError

    def _options(self) -> dict[str, object]:
        """The constructor's other (non-tensor) keyword arguments."""
        return {}

    def to(self, dtype: torch.dtype) -> JointGaussian:
        """The same distribution with every parameter cast to ``dtype``.

        Evaluation casts to float64 before deriving covariances: a float32 precision factor
        of condition number ``c`` gives a covariance accurate only to about ``c^2 * 6e-8``.
        """
        params = (None if p is None else p.to(dtype) for p in self._parameters())
        return type(self)(*params, **self._options())

    def detach_mean(self) -> JointGaussian:
        """The same distribution with the gradient into ``mean`` stopped (the covariance's
        parameters keep theirs)."""
        mean, *rest = self._parameters()
        return type(self)(mean.detach(), *rest, **self._options())

    # --- training terms ----------------------------------------------------------------
    def exact_nll(self, target: Tensor, joint_mask: Tensor | None = None) -> Tensor:
        """``-log p(target)`` per hand ``(B,)``, the ``d/2 log 2 pi`` constant included; a hand
        counts with weight ``min_j m_j`` (a correlated density has no per-joint mask)."""
        weight = hand_weight(check_target(target, self._mean, joint_mask))
        nll = -self.log_prob(target)
        return torch.where(weight > 0, weight * nll, torch.zeros_like(nll))  # 0 * inf -> 0

    def paper_nll(self, target: Tensor, joint_mask: Tensor | None = None) -> Tensor:
        """The NLL the paper trains this parameterisation with, per hand ``(B,)``; here (no
        paper counterpart) :meth:`exact_nll`. The paper's Eq. 2 and 4 drop the constant
        ``d/2 log 2 pi`` that the exact NLL keeps, so the logged values of the two kinds differ
        by it."""
        return self.exact_nll(target, joint_mask)

    def release_nll(self, target: Tensor, joint_mask: Tensor | None = None) -> Tensor:
        """The NLL the paper's released code trains this parameterisation with, per hand
        ``(B,)`` (``loss.nll: release``); only the release's own heads have one."""
        raise ValueError(
            f"{type(self).__name__}: the paper's release has no such head, so no release NLL; "
            "use loss.nll paper or exact"
        )

    def sample_mse(
        self,
        target: Tensor,
        joint_mask: Tensor | None,
        num_samples: int,
        generator: _Generator = None,
    ) -> Tensor:
        """The paper's Eq. 6 by Monte Carlo per hand ``(B,)``: ``1/N sum_n sum_j m_j ||y_j -
        s_nj||^2`` over ``N = num_samples`` draws ``s`` of :meth:`rsample` (``joint_mask
        (B, K)`` or ``None``)."""
        mask = check_target(target, self._mean, joint_mask)
        draws = self.rsample((num_samples,), generator=generator)  # (N, B, K, 3)
        squared = (draws - target.to(draws.dtype)).square().sum(-1).mean(0)  # (B, K)
        return (mask * squared).sum(-1)

    def export_terms(self, full_covariance: bool) -> tuple[Tensor, ...]:
        """``(joint_cov (B, K, 3, 3), uncertainty (B, K)[, covariance (B, d, d)])`` in
        operations ONNX can export (subclasses whose covariance needs a triangular solve
        override it)."""
        terms = (self.joint_covariance, self.uncertainty)
        return terms + ((self.covariance,) if full_covariance else ())


def diagonal_blocks(covariance: Tensor) -> Tensor:
    """The ``(B, K, 3, 3)`` diagonal blocks of a joint-major ``covariance (B, 3K, 3K)``, in
    exportable operations."""
    b, k = covariance.shape[0], covariance.shape[-1] // JOINT_DIM
    blocks = covariance.reshape(b, k, JOINT_DIM, k, JOINT_DIM)
    return torch.diagonal(blocks, dim1=1, dim2=3).permute(0, 3, 1, 2)


def terms_of_covariance(covariance: Tensor, full_covariance: bool) -> tuple[Tensor, ...]:
    """``(joint_cov, uncertainty[, covariance])`` of ``covariance (B, d, d)``, symmetrised,
    in exportable operations (see :meth:`JointGaussian.export_terms`)."""
    covariance = symmetrised(covariance)
    joint_cov = diagonal_blocks(covariance)
    uncertainty = torch.diagonal(joint_cov, dim1=-2, dim2=-1).sum(-1)
    return (joint_cov, uncertainty) + ((covariance,) if full_covariance else ())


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
        _check_shape("log_var", log_var, (self.batch_size, self.dim))
        self.log_var = _promote(log_var).to(self.dtype)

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

    @_full_precision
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

    @_full_precision
    def to_torch(self) -> torch.distributions.MultivariateNormal:
        scale = torch.diag_embed(torch.exp(0.5 * self.log_var))
        return torch.distributions.MultivariateNormal(self.flat_mean, scale_tril=scale)


class FullGaussian(JointGaussian):
    """Full covariance through its precision: ``Psi = Sigma^-1 = L L^T`` (paper Eq. 4).

    The paper's Full baseline regresses the precision directly because inverting a
    regressed covariance is unstable (Sec. 3.1).

    Args:
        mean: ``(B, K, 3)`` (m).
        precision_tril: ``(B, d, d)`` lower-triangular ``L`` with a positive diagonal
            (1/m). Only the lower triangle is read; positivity is the caller's contract
            (:class:`handuq.uncertainty.heads.FullHead` builds the diagonal as ``exp(-a)``).

    Maths, with ``r = y - mu``::

        log p(y) = -1/2 ||L^T r||^2 + sum_i log L_ii - d/2 log(2 pi)      O(d^2) per hand
        Sigma    = L^-T L^-1                 (one triangular inverse per hand, O(d^3))
        y        = mu + L^-T eps             (a triangular solve; Cov = L^-T L^-1)
    """

    def __init__(self, mean: Tensor, precision_tril: Tensor) -> None:
        super().__init__(mean)
        _check_shape("precision_tril", precision_tril, (self.batch_size, self.dim, self.dim))
        self.precision_tril = torch.tril(_promote(precision_tril).to(self.dtype))

    def _parameters(self) -> tuple[Tensor, Tensor]:
        return self._mean, self.precision_tril

    @functools.cached_property
    def precision(self) -> Tensor:
        """``(B, d, d)`` precision ``L L^T`` (1/m^2), symmetrised against round-off."""
        return symmetrised(self.precision_tril @ self.precision_tril.mT)

    @functools.cached_property
    @_full_precision
    def _inverse_tril(self) -> Tensor:
        """``L^-1 (B, d, d)``, lower triangular."""
        return lower_inverse(self.precision_tril)

    @functools.cached_property
    @_full_precision
    def covariance(self) -> Tensor:
        inv = self._inverse_tril
        return symmetrised(inv.mT @ inv)

    @functools.cached_property
    @_full_precision
    def variance(self) -> Tensor:
        # diag(L^-T L^-1)_i = sum_k (L^-1)_{ki}^2: column norms of L^-1
        return self._inverse_tril.square().sum(-2)

    @_full_precision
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
        return terms_of_covariance(inverse.mT @ inverse, full_covariance)

    @_full_precision
    def to_torch(self) -> torch.distributions.MultivariateNormal:
        return torch.distributions.MultivariateNormal(
            self.flat_mean, precision_matrix=self.precision
        )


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
        _check_shape("log_var", log_var, (self.batch_size, self.dim))
        self.log_var = _promote(log_var).to(self.dtype)
        if weight is not None:
            _check_shape("weight", weight, (self.dim, self.dim))
            weight = _promote(weight).to(self.dtype)
        self.weight = weight

    def _parameters(self) -> tuple[Tensor, Tensor, Tensor | None]:
        return self._mean, self.log_var, self.weight

    @functools.cached_property
    def latent_variance(self) -> Tensor:
        """``(B, d)``: ``v = exp(log_var)``, the variance of ``z`` before ``W``."""
        return self.log_var.exp()

    @functools.cached_property
    @_full_precision
    def covariance(self) -> Tensor:
        v = self.latent_variance
        if self.weight is None:
            return torch.diag_embed(v)
        w = self.weight
        return symmetrised((w * v.unsqueeze(-2)) @ w.mT)  # W diag(v) W^T

    @functools.cached_property
    @_full_precision
    def variance(self) -> Tensor:
        if self.weight is None:
            return self.latent_variance
        return self.latent_variance @ self.weight.square().mT

    @functools.cached_property
    @_full_precision
    def uncertainty(self) -> Tensor:
        # tr Sigma_jj = sum_k v_k ||W_jk||^2 over the 3 rows of joint j: O(B K d), no Sigma
        if self.weight is None:
            return super().uncertainty
        squared = self.weight.square().reshape(self.num_joints, JOINT_DIM, self.dim).sum(1)
        return self.latent_variance @ squared.mT

    @functools.cached_property
    @_full_precision
    def joint_covariance(self) -> Tensor:
        v = self.latent_variance
        if self.weight is None:
            return torch.diag_embed(v.reshape(self.batch_size, self.num_joints, JOINT_DIM))
        w = self.weight.reshape(self.num_joints, JOINT_DIM, self.dim)
        return torch.einsum("kad,bd,kcd->bkac", w, v, w)

    @functools.cached_property
    @_full_precision
    def _weight_lu(self) -> tuple[Tensor, Tensor, Tensor, Tensor]:
        """LU of ``W`` once per batch: ``(lu, pivots, log|det W|, is_singular)``."""
        w = self.weight
        lu, pivots, _ = torch.linalg.lu_factor_ex(w)
        log_abs_det = torch.diagonal(lu).abs().log().sum()
        singular_values = torch.linalg.svdvals(w)
        tol = self.dim * torch.finfo(w.dtype).eps * singular_values[0]
        is_singular = ~(singular_values[-1] > tol)  # also catches NaN
        return lu, pivots, log_abs_det, is_singular

    @_full_precision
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
        self, target: Tensor, joint_mask: Tensor | None, num_samples: int, generator: _Generator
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

    @_full_precision
    def to_torch(self) -> torch.distributions.MultivariateNormal:
        return torch.distributions.MultivariateNormal(
            self.flat_mean, covariance_matrix=self.covariance
        )
