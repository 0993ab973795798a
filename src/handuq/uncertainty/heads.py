"""Uncertainty heads: linear readouts from features to a :class:`JointGaussian`.

One base class, :class:`UncertaintyHead`, and one subclass per kind, in the registry
:data:`HEADS` (kind -> class; the kinds are :data:`HEAD_KINDS`) read by :func:`make_head`.
A head is called as
``head(features (B, F), mean (B, K, 3) | None) -> (mean (B, K, 3), JointGaussian | None)``.
With ``regress_mean=True`` the head also regresses the mean (``mean_readout``, the layout the
paper's Table 1 counts); with ``regress_mean=False`` the pose model supplies it (HaMeR does,
through MANO) and the head adds only the uncertainty.

Readouts are named after the paper's public release so its checkpoints map one to one
(``uncertainty_head.*`` in the release):

==================  =========================  ==========================================
kind                handuq readout             release key
==================  =========================  ==========================================
diagonal            ``log_var``  (F -> d)      ``dec3dkeypoint.0``
full                ``precision_diag`` (F->d)  ``dec3dkeypoint_diag``
full                ``precision_offdiag``      ``dec3dkeypoint_cov`` (F -> d(d-1)/2 = 1953)
ours                ``log_var``  (F -> d)      ``dec3dkeypoint``
ours                ``weight`` (d, d)          ``out_layer_keypoints_3d.weight`` (no bias)
ours_wo_linear      ``log_var``  (F -> d)      ``dec3dkeypoint``
kinematic_tree      ``noise_log_std`` (F -> d),  beyond the paper (:mod:`.kinematic`)
                    ``noise_offdiag`` (F -> d),
                    ``link`` (F -> 9 x 15)
low_rank[_16]       ``log_var`` (F -> d),        beyond the paper (:mod:`.low_rank`)
                    ``factor`` (F -> d R)
==================  =========================  ==========================================

Each head class carries what the rest of the package needs to know about it, so that a new
head is one class here: ``label`` (how tables name it), :meth:`UncertaintyHead.formula` (its
Table 1 row), ``study_loss`` (the loss options it trains with in ``handuq demo``'s study),
``in_study``, ``ablation`` (shown in the ablation tables, not the main ones) and
``recommended`` (the head the README recommends; the demo's gates read it).

Full head, as in the release: the precision Cholesky factor ``L`` has diagonal
``L_ii = exp(-a_i)`` with ``a = precision_diag(features)`` (so ``a_i`` is a log standard
deviation and ``log det Sigma = 2 sum a``) and strictly-lower entries
``precision_offdiag(features)`` in row-major order (``torch.tril_indices(d, d, -1)``, the same
order as numpy's ``tril_indices(63, -1)`` that the release uses).

Ours, as in the release: ``W`` is initialised like ``nn.Linear(d, d, bias=False)`` (uniform in
``+-1/sqrt(d)``, so at initialisation ``Sigma_ii ~ v/3``) and applied to the latent draws as
``W z``. All linear readouts keep PyTorch's default initialisation, as the release does.
"""

from __future__ import annotations

import math
from collections.abc import Iterable
from typing import Any, ClassVar

import torch
from torch import Tensor, nn

from handuq.registry import lookup
from handuq.topology import JOINT_DIM, JOINT_PARENTS, OUT_DIM
from handuq.uncertainty.distributions import (
    DiagonalGaussian,
    FullGaussian,
    JointGaussian,
    SharedLinearGaussian,
)
from handuq.uncertainty.kinematic import KinematicTreeGaussian, linked_joints
from handuq.uncertainty.low_rank import LowRankGaussian

__all__ = [
    "HEADS",
    "HEAD_KINDS",
    "UncertaintyHead",
    "DeterministicHead",
    "DiagonalHead",
    "FullHead",
    "OursHead",
    "OursWoLinearHead",
    "KinematicTreeHead",
    "LowRankHead",
    "LowRank16Head",
    "make_head",
    "recommended_kind",
    "trainable_parameters",
    "parameter_count",
]


class UncertaintyHead(nn.Module):
    """Base head: checks inputs, supplies or regresses the mean, builds the distribution.

    Args:
        in_features: ``F``, the feature size.
        regress_mean: regress the mean with ``mean_readout`` (``F -> d``); otherwise the
            caller passes ``mean`` to ``forward``.
        out_dim: ``d = 3 K`` (63 joints by default; 2334 for the 778 MANO vertices).
    """

    kind: str = ""
    label: str = ""  # how tables and figures name the head
    predicts_uncertainty: bool = True  # False: the head returns (mean, None)
    # the loss options (handuq.training.config.LossConfig fields) it trains with in the study
    study_loss: ClassVar[dict[str, Any]] = {}
    in_study: bool = True  # one of handuq demo's variants
    in_release: bool = False  # the paper's release has it: it can train with loss.nll release
    ablation: bool = False  # an ablation of another head: shown in the ablation tables only
    has_shared_weight: bool = False  # a W shared by every hand (``weight``), as the paper's
    recommended: bool = False  # the head the README recommends (exactly one)
    parameter_note: str = ""  # a remark beside its Table 1 row

    @classmethod
    def formula(cls, d_f: int, d_o: int) -> tuple[str, int]:
        """Its parameter count as Table 1 writes it (weights only, mean readout included):
        the formula and its value for features ``d_f`` and outputs ``d_o``."""
        raise NotImplementedError

    def __init__(
        self,
        in_features: int,
        regress_mean: bool = True,
        out_dim: int = OUT_DIM,
    ) -> None:
        super().__init__()
        if in_features < 1:
            raise ValueError(f"in_features: expected a positive integer, got {in_features}")
        if out_dim < JOINT_DIM or out_dim % JOINT_DIM:
            raise ValueError(f"out_dim: expected a positive multiple of 3, got {out_dim}")
        self.in_features = in_features
        self.out_dim = out_dim
        self.regress_mean = regress_mean
        self.mean_readout = nn.Linear(in_features, out_dim) if regress_mean else None

    @property
    def num_joints(self) -> int:
        return self.out_dim // JOINT_DIM

    def forward(
        self, features: Tensor, mean: Tensor | None = None
    ) -> tuple[Tensor, JointGaussian | None]:
        """``features (B, F)``, ``mean (B, K, 3) | None`` -> ``(mean (B, K, 3), distribution)``."""
        if features.dim() != 2 or features.shape[1] != self.in_features:
            raise ValueError(
                f"features: expected shape (B, {self.in_features}), got {tuple(features.shape)}"
            )
        batch = features.shape[0]
        if self.mean_readout is not None:
            if mean is not None:
                raise ValueError("mean: this head regresses the mean (regress_mean=True)")
            mean = self.mean_readout(features).reshape(batch, self.num_joints, JOINT_DIM)
        elif mean is None:
            raise ValueError("mean: required when regress_mean=False")
        elif tuple(mean.shape) != (batch, self.num_joints, JOINT_DIM):
            raise ValueError(
                f"mean: expected shape ({batch}, {self.num_joints}, {JOINT_DIM}),"
                f" got {tuple(mean.shape)}"
            )
        return mean, self.distribution(features, mean)

    def distribution(self, features: Tensor, mean: Tensor) -> JointGaussian | None:
        """The predicted distribution for ``features (B, F)`` around ``mean (B, K, 3)``."""
        raise NotImplementedError

    def extra_repr(self) -> str:
        return (
            f"kind={self.kind!r}, in_features={self.in_features}, out_dim={self.out_dim},"
            f" regress_mean={self.regress_mean}"
        )


class DeterministicHead(UncertaintyHead):
    """No uncertainty: returns ``(mean, None)`` (Table 1's ``d_f d_o`` row)."""

    kind = "deterministic"
    label = "Deterministic"
    in_release = True
    predicts_uncertainty = False

    @classmethod
    def formula(cls, d_f: int, d_o: int) -> tuple[str, int]:
        return "d_f d_o", d_f * d_o

    def distribution(self, features: Tensor, mean: Tensor) -> None:
        return None


class DiagonalHead(UncertaintyHead):
    """Independent coordinates: ``log_var = Linear(F, d)`` -> :class:`DiagonalGaussian`."""

    kind = "diagonal"
    label = "Diagonal"
    in_release = True

    @classmethod
    def formula(cls, d_f: int, d_o: int) -> tuple[str, int]:
        return "2 d_f d_o", 2 * d_f * d_o

    def __init__(self, in_features: int, **kwargs) -> None:
        super().__init__(in_features, **kwargs)
        self.log_var = nn.Linear(in_features, self.out_dim)

    def distribution(self, features: Tensor, mean: Tensor) -> DiagonalGaussian:
        return DiagonalGaussian(mean, self.log_var(features))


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
    label = "Full"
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


class OursHead(UncertaintyHead):
    """The paper's method: ``log_var = Linear(F, d)`` and one shared ``weight`` ``W (d, d)``.

    Args:
        use_linear: ``False`` is the ablation without the linear layer (``W = I``, no
            ``weight`` parameter), registered as :class:`OursWoLinearHead`.
        Other arguments as :class:`UncertaintyHead`.
    """

    kind = "ours"
    label = "Ours (paper)"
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


class OursWoLinearHead(OursHead):
    """The ablation of :class:`OursHead` without the linear layer: ``W = I``."""

    kind = "ours_wo_linear"
    label = "Ours w/o W"
    ablation = True
    has_shared_weight = False
    parameter_note = "ablation, not in Table 1 (W = I)"
    formula = DiagonalHead.formula  # the same readouts as Diagonal's

    def __init__(self, in_features: int, **kwargs) -> None:
        super().__init__(in_features, use_linear=False, **kwargs)


class KinematicTreeHead(UncertaintyHead):
    """A precision that follows the kinematic tree (:class:`KinematicTreeGaussian`).

    Per joint ``j`` (parents :data:`handuq.topology.JOINT_PARENTS`): ``noise_log_std`` gives
    ``a_j (3,)``, ``noise_offdiag`` the strictly-lower entries ``n_j (3,)`` of a unit lower
    triangle, so ``D_j = diag(exp(-a_j)) (I + N_j)`` (``a`` a log standard deviation, as the
    Full head's); ``link`` gives ``A_j (3, 3)`` for the 15 joints below the wrist's children
    (:func:`~handuq.uncertainty.kinematic.linked_joints`). ``noise_offdiag`` and ``link`` start
    at zero, so a fresh head has independent wrist-relative joints with diagonal noise.
    ``2 d + 9 x 15 = 261`` outputs, against Full's 2016.

    It trains with its exact NLL (``study_loss``), the pose's gradient through it kept.
    """

    kind = "kinematic_tree"
    label = "Kinematic tree"
    study_loss: ClassVar[dict[str, Any]] = {"nll": "exact"}
    recommended = True
    parameter_note = "beyond the paper: 2 d_o + 9 x 15 outputs, O(d_o) log-det and draws"

    @classmethod
    def formula(cls, d_f: int, d_o: int) -> tuple[str, int]:
        links = JOINT_DIM * JOINT_DIM * len(linked_joints(JOINT_PARENTS))
        return f"d_f (3 d_o + {links})", d_f * (3 * d_o + links)

    def __init__(self, in_features: int, **kwargs) -> None:
        super().__init__(in_features, **kwargs)
        k, d = self.num_joints, self.out_dim
        if k != len(JOINT_PARENTS):
            raise ValueError(
                f"out_dim: the kinematic tree head needs the {len(JOINT_PARENTS)} joints"
                f" ({3 * len(JOINT_PARENTS)} outputs), got {d}"
            )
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


class LowRankHead(UncertaintyHead):
    """A low-rank plus diagonal covariance of rank :attr:`rank` (:class:`LowRankGaussian`):
    ``log_var = Linear(F, d)`` and the dimensionless ``factor = Linear(F, d R)``.

    ``factor`` keeps PyTorch's default initialisation: at ``G = 0`` the NLL's gradient with
    respect to ``G`` is zero, so a zero start would never leave the diagonal model.
    """

    kind = "low_rank"
    label = "Low rank (R = 4) + diagonal"
    rank = 4
    in_study = False
    study_loss: ClassVar[dict[str, Any]] = {"nll": "exact", "uncertainty_pose_gradient": False}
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


class LowRank16Head(LowRankHead):
    """:class:`LowRankHead` of rank 16."""

    kind = "low_rank_16"
    label = "Low rank (R = 16) + diagonal"
    rank = 16


HEADS: dict[str, type[UncertaintyHead]] = {
    cls.kind: cls
    for cls in (
        DeterministicHead, DiagonalHead, FullHead, OursHead, OursWoLinearHead,
        KinematicTreeHead, LowRankHead, LowRank16Head,
    )
}  # fmt: skip
HEAD_KINDS: tuple[str, ...] = tuple(HEADS)


def recommended_kind() -> str:
    """The kind of the one head marked ``recommended``."""
    (kind,) = (kind for kind, cls in HEADS.items() if cls.recommended)
    return kind


def make_head(
    kind: str,
    in_features: int,
    regress_mean: bool = True,
    out_dim: int = OUT_DIM,
) -> UncertaintyHead:
    """Build the head registered as ``kind`` (one of :data:`HEAD_KINDS`).

    Raises:
        ValueError: unknown ``kind``; the message lists the valid ones.
    """
    head = lookup(HEADS, kind, "head kind")
    return head(in_features, regress_mean=regress_mean, out_dim=out_dim)


def trainable_parameters(module: nn.Module) -> list[nn.Parameter]:
    """Every parameter of ``module`` that requires a gradient, for building the optimiser.

    Build the optimiser from the whole model (backbone, pose head *and* uncertainty head):
    the paper's public release builds it from the backbone and pose head only, so its
    uncertainty readouts and ``W`` never train.
    """
    return [p for p in module.parameters() if p.requires_grad]


def parameter_count(parameters: Iterable[nn.Parameter]) -> int:
    """Total number of scalars in ``parameters``."""
    return sum(p.numel() for p in parameters)
