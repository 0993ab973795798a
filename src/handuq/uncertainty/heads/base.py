"""The heads' contract and registry: linear readouts from a feature vector to a
:class:`~handuq.uncertainty.gaussian.JointGaussian`.

A head is called as
``head(features (B, F), mean (B, K, 3) | None, pose: HandPose | None) -> (mean (B, K, 3),
JointGaussian | None)``.
With ``regress_mean=True`` the head also regresses the mean (``mean_readout``, the layout the
paper's Table 1 counts); with ``regress_mean=False`` the pose model supplies it (HaMeR does,
through MANO) and the head adds only the uncertainty. A head with ``needs_pose`` (its Gaussian
lives in MANO's tangent space) also takes the predicted MANO poses
(:class:`~handuq.hand.tangent.HandPose`); the others ignore ``pose``.

A head class declares itself with :func:`register_head` in its own module of
:mod:`handuq.uncertainty.heads`; :data:`HEADS` maps each kind to its class, the paper's release
heads first and then handuq's, and :func:`make_head` builds one by kind. A class carries the
model's own facts: :meth:`UncertaintyHead.formula` (its Table 1 row), ``parameter_note``,
``predicts_uncertainty``, ``in_release`` (it can train with ``loss.nll release``),
``has_shared_weight`` and ``recommended`` (the head the README recommends; new runs get it).
Which heads ``handuq demo``'s study trains, and how, is the study's (:mod:`handuq.demo.presets`).
"""

from __future__ import annotations

from collections.abc import Iterable

from torch import Tensor, nn

from handuq.hand.tangent import HandPose
from handuq.registry import lookup
from handuq.topology import JOINT_DIM, OUT_DIM
from handuq.uncertainty.gaussian import JointGaussian

# kind -> head class, filled by register_head as the modules of handuq.uncertainty.heads load
HEADS: dict[str, type[UncertaintyHead]] = {}


class UncertaintyHead(nn.Module):
    """Base head: checks inputs, supplies or regresses the mean, builds the distribution.

    Args:
        in_features: ``F``, the feature size.
        regress_mean: regress the mean with ``mean_readout`` (``F -> d``); otherwise the
            caller passes ``mean`` to ``forward``.
        out_dim: ``d = 3 K`` (63 joints by default; 2334 for the 778 MANO vertices).
    """

    kind: str = ""
    predicts_uncertainty: bool = True  # False: the head returns (mean, None)
    in_release: bool = False  # the paper's release has it: it can train with loss.nll release
    has_shared_weight: bool = False  # a W shared by every hand (``weight``), as the paper's
    recommended: bool = False  # the head the README recommends (exactly one)
    parameter_note: str = ""  # a remark beside its Table 1 row
    needs_pose: bool = False  # its distribution needs the predicted MANO poses (forward's pose)
    joints_only: bool = False  # it takes only the 21 joints (out_dim 63), not any K points
    covers_vertices: bool = False  # its Gaussian covers the 778 vertices too (vertex_gaussian)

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
        if self.joints_only and out_dim != OUT_DIM:
            raise ValueError(
                f"out_dim: the {self.kind} head needs the 21 joints ({OUT_DIM} outputs),"
                f" got {out_dim}"
            )
        self.in_features = in_features
        self.out_dim = out_dim
        self.regress_mean = regress_mean
        self.mean_readout = nn.Linear(in_features, out_dim) if regress_mean else None

    @property
    def num_joints(self) -> int:
        return self.out_dim // JOINT_DIM

    def forward(
        self, features: Tensor, mean: Tensor | None = None, pose: HandPose | None = None
    ) -> tuple[Tensor, JointGaussian | None]:
        """``features (B, F)``, ``mean (B, K, 3) | None``, ``pose`` (``B`` MANO poses; read by
        a head that ``needs_pose``) -> ``(mean (B, K, 3), distribution)``."""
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
        if not self.needs_pose:
            return mean, self.distribution(features, mean)
        if pose is None or pose.batch_size != batch:
            got = "none" if pose is None else f"{pose.batch_size}"
            raise ValueError(f"pose: the {self.kind} head needs {batch} MANO poses, got {got}")
        return mean, self.distribution(features, mean, pose)

    def distribution(
        self, features: Tensor, mean: Tensor, pose: HandPose | None = None
    ) -> JointGaussian | None:
        """The predicted distribution for ``features (B, F)`` around ``mean (B, K, 3)`` (at the
        MANO poses ``pose`` for a head that ``needs_pose``)."""
        raise NotImplementedError

    def extra_repr(self) -> str:
        return (
            f"kind={self.kind!r}, in_features={self.in_features}, out_dim={self.out_dim},"
            f" regress_mean={self.regress_mean}"
        )


def register_head(cls: type[UncertaintyHead]) -> type[UncertaintyHead]:
    """Class decorator: enter ``cls`` in :data:`HEADS` under its ``kind``.

    Raises:
        ValueError: an empty kind, or a kind already registered by another class.
    """
    if not cls.kind:
        raise ValueError(f"{cls.__name__}: a registered head needs a kind")
    if HEADS.get(cls.kind, cls) is not cls:
        raise ValueError(f"{cls.__name__}: head kind {cls.kind!r} is {HEADS[cls.kind].__name__}'s")
    HEADS[cls.kind] = cls
    return cls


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
    """Build the head registered as ``kind`` (one of :data:`HEADS`).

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
