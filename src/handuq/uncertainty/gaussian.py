"""The contract of every uncertainty parameterisation: a Gaussian over the hand's 3-D points.

Convention:
    A distribution describes ``B`` hands of ``K`` joints in 3-D (``K = 21`` by default, see
    :mod:`handuq.topology`; any ``K`` works, e.g. 778 vertices). The flattened vector is
    joint-major, ``d = 3 K``: ``[x0, y0, z0, x1, y1, z1, ...]``. Units are those of ``mean``
    (metres in handuq), so covariances are in m^2.

Every parameterisation derives all quantities lazily from one canonical factor and shares one
interface (:class:`JointGaussian`): ``mean (B, K, 3)``, ``covariance (B, d, d)``,
``variance (B, d)``, ``joint_covariance (B, K, 3, 3)``, ``uncertainty (B, K)`` (trace of each
joint's 3x3 block, the paper's per-joint uncertainty), ``linear_map(M (Q, d)) -> (mean (B, Q),
cov (B, Q, Q))`` (derived quantities such as bone vectors), ``log_prob(y (B, K, 3)) -> (B,)``,
``rsample(sample_shape) -> (*sample_shape, B, K, 3)`` and ``to_torch()``. The
parameterisations themselves live one per module in :mod:`handuq.uncertainty.heads`, each beside
the head that predicts it (``handuq params`` lists them with their Table 1 rows).

Numerics: parameters in float16/bfloat16 are promoted to float32 on construction
(:func:`promote`) and every computation runs with autocast disabled (:func:`full_precision`),
so a distribution built inside a bfloat16 autocast region does its exponentials, solves and
factorisations in float32.
"""

from __future__ import annotations

import functools
import math
from collections.abc import Callable, Sequence
from typing import TypeVar

import torch
from torch import Tensor

from handuq.topology import JOINT_DIM
from handuq.uncertainty.linalg import symmetrised
from handuq.uncertainty.nll import check_target, hand_weight

__all__ = [
    "LOG_2PI",
    "JointGaussian",
    "check_shape",
    "diagonal_blocks",
    "full_precision",
    "promote",
    "terms_of_covariance",
]

LOG_2PI = math.log(2.0 * math.pi)

_T = TypeVar("_T")


def full_precision(method: Callable[..., _T]) -> Callable[..., _T]:
    """Decorate a :class:`JointGaussian` method to run with autocast disabled on the
    distribution's device (every computation of the family does)."""

    @functools.wraps(method)
    def wrapper(self: JointGaussian, *args, **kwargs) -> _T:
        with torch.autocast(device_type=self.device.type, enabled=False):
            return method(self, *args, **kwargs)

    return wrapper


def promote(tensor: Tensor) -> Tensor:
    """Promote 16-bit floating tensors to float32; leave float32/float64 untouched."""
    if tensor.dtype in (torch.float16, torch.bfloat16):
        return tensor.float()
    return tensor


def check_shape(name: str, tensor: Tensor, expected: Sequence[int | None]) -> None:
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
        self._mean = promote(mean)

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
    @full_precision
    def joint_covariance(self) -> Tensor:
        """``(B, K, 3, 3)``: the 3x3 diagonal block of ``covariance`` for each joint."""
        return diagonal_blocks(self.covariance).clone()  # its own memory, not a view

    @functools.cached_property
    def uncertainty(self) -> Tensor:
        """``(B, K)``: trace of each joint's 3x3 block (m^2), the per-joint uncertainty."""
        return self.variance.reshape(self.batch_size, self.num_joints, JOINT_DIM).sum(-1)

    @full_precision
    def linear_map(self, matrix: Tensor) -> tuple[Tensor, Tensor]:
        """The Gaussian of ``M y`` for a linear map ``matrix (Q, d)`` of the flat joint vector:
        ``(mean (B, Q), covariance (B, Q, Q))``, i.e. ``M mu`` and ``M Sigma M^T``.

        For the quantities a downstream task reads: a bone vector (rows ``+I`` at the child's
        coordinates, ``-I`` at the parent's), a grasp aperture (two fingertips), a palm centre;
        :mod:`handuq.evaluation.correlation` holds such maps. Their covariance needs the
        cross-joint terms, which the per-joint blocks lack.
        """
        check_shape("matrix", matrix, (None, self.dim))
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

    @full_precision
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
        check_shape("value", value, tuple(self._mean.shape))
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

    def vertex_gaussian(self) -> JointGaussian | None:
        """The Gaussian over the mesh's 778 vertices relative to the wrist joint, where the
        parameterisation has one (the MANO tangent heads); ``None`` here."""
        return None

    def score_draws(self, num_samples: int, generator: torch.Generator | None = None) -> Tensor:
        """``(N, B, K, 3)``: the draws a sample-based score reads (:meth:`rsample` here; a
        Gaussian whose draws go through a hand model overrides it)."""
        return self.rsample((num_samples,), generator=generator)

    def energy_score(
        self,
        target: Tensor,
        joint_mask: Tensor | None,
        num_samples: int,
        generator: torch.Generator | None = None,
    ) -> Tensor:
        """The energy score per hand ``(B,)`` in mm, a proper score of the draws
        (:meth:`score_draws`): ``1/N sum_n ||x_n - y|| - 1/(2 N (N - 1)) sum_{n != m} ||x_n -
        x_m||`` over the flat ``3 K`` coordinates, weighted like :meth:`exact_nll` (a hand
        counts with ``min_j m_j``)."""
        if num_samples < 2:
            raise ValueError(
                f"num_samples: the energy score needs 2 draws or more, got {num_samples}"
            )
        weight = hand_weight(check_target(target, self._mean, joint_mask))
        draws = self.score_draws(num_samples, generator).flatten(2) * 1000.0  # (N, B, d) mm
        truth = target.to(draws.dtype).flatten(1) * 1000.0
        to_truth = (draws - truth).norm(dim=-1).mean(0)
        first, second = torch.triu_indices(num_samples, num_samples, offset=1)
        between = (draws[first] - draws[second]).norm(dim=-1).mean(0)
        score = to_truth - 0.5 * between
        return torch.where(weight > 0, weight * score, torch.zeros_like(score))

    def sample_mse(
        self,
        target: Tensor,
        joint_mask: Tensor | None,
        num_samples: int,
        generator: torch.Generator | None = None,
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
