"""Import of HaMeR's and the paper release's checkpoints into handuq's format.

:func:`import_checkpoint` (``handuq import-checkpoint``) maps every tensor of a HaMeR Lightning
checkpoint (``state_dict`` of ``hamer.ckpt``) or a paper-release checkpoint
(``hamer_diag/full/ours/ours_wo_linear.ckpt``) to handuq's names and writes a handuq checkpoint
(:mod:`handuq.models.checkpoint`):

=====================================  ===========================================
source key                             handuq key
=====================================  ===========================================
``backbone.*``, ``mano_head.*``        unchanged
``uncertainty_head.transformer.*``     unchanged
``uncertainty_head.dec3dkeypoint.0.*`` ``uncertainty_head.readout.log_var.*`` (diagonal)
``uncertainty_head.dec3dkeypoint.*``   ``uncertainty_head.readout.log_var.*`` (ours)
``uncertainty_head.dec3dkeypoint_diag`` ``uncertainty_head.readout.precision_diag.*`` (full)
``uncertainty_head.dec3dkeypoint_cov`` ``uncertainty_head.readout.precision_offdiag.*`` (full)
``out_layer_keypoints_3d.weight``      ``uncertainty_head.readout.weight`` (ours: W)
``mano.*``, ``initialized``            ignored: MANO's buffers, a Lightning flag
``uncertainty_head.init_*``            ignored: mean-parameter copies the release never reads
``discriminator.*``                    kept apart, as ``discriminator_state_dict``
=====================================  ===========================================

The head kind is read off the keys: ``dec3dkeypoint_cov`` means full, ``dec3dkeypoint.0``
diagonal, ``dec3dkeypoint`` ours with ``out_layer_keypoints_3d`` and ours_wo_linear without;
no ``uncertainty_head`` at all is plain HaMeR, onto which any head may be put, freshly
initialised (the paper's starting point).
"""

from __future__ import annotations

from collections.abc import Iterable, Mapping
from dataclasses import dataclass, field
from os import PathLike
from typing import Any

import torch
from torch import nn

from handuq.errors import InputError
from handuq.models.checkpoint import abbreviate_keys, handuq_metadata, write_checkpoint
from handuq.models.config import ArchitectureConfig
from handuq.models.hamer import build_backbone, build_mano_head, build_uncertainty_head
from handuq.models.presets import get_preset
from handuq.registry import lookup
from handuq.safe_load import read_checkpoint
from handuq.uncertainty.heads import HEADS
from handuq.weights import resolve_checkpoint

__all__ = [
    "DISCRIMINATOR_PREFIX",
    "CheckpointImportError",
    "ImportReport",
    "expected_state_shapes",
    "import_checkpoint",
    "infer_head_kind",
    "map_state_dict",
]

DISCRIMINATOR_PREFIX = "discriminator."

# (source prefix, handuq prefix); the first match wins.
_RENAMES: tuple[tuple[str, str], ...] = (
    ("backbone.", "backbone."),
    ("mano_head.", "mano_head."),
    ("uncertainty_head.transformer.", "uncertainty_head.transformer."),
    ("uncertainty_head.dec3dkeypoint.0.", "uncertainty_head.readout.log_var."),
    ("uncertainty_head.dec3dkeypoint.", "uncertainty_head.readout.log_var."),
    ("uncertainty_head.dec3dkeypoint_diag.", "uncertainty_head.readout.precision_diag."),
    ("uncertainty_head.dec3dkeypoint_cov.", "uncertainty_head.readout.precision_offdiag."),
    ("out_layer_keypoints_3d.weight", "uncertainty_head.readout.weight"),
)
# (source prefix or exact key, why it is not needed)
_IGNORED: tuple[tuple[str, str], ...] = (
    ("mano.", "MANO layer buffers (handuq's hand layer brings its own)"),
    ("initialized", "HaMeR's Lightning bookkeeping buffer"),
    ("uncertainty_head.init_", "release copies of the mean parameters, unused by its head"),
)
_RELEASE_HEAD_KEYS = {
    "full": "uncertainty_head.dec3dkeypoint_cov.weight",
    "diagonal": "uncertainty_head.dec3dkeypoint.0.weight",
    "ours": "uncertainty_head.dec3dkeypoint.weight",
}
_RELEASE_W_KEY = "out_layer_keypoints_3d.weight"


class CheckpointImportError(InputError):
    """A strict import found missing, unexpected or shape-mismatched keys; holds the report."""

    def __init__(self, path: str | PathLike[str], report: ImportReport) -> None:
        super().__init__(path, report.summary())
        self.report = report


@dataclass
class ImportReport:
    """What happened to every tensor of an imported checkpoint.

    Attributes:
        source: the file read.
        source_head: head kind found in the source (``deterministic``: plain HaMeR).
        head: head kind of the imported model.
        mapped: handuq keys filled from the source.
        fresh: handuq keys freshly initialised because the source has no uncertainty head.
        missing: handuq keys the source should have held but did not.
        unexpected: source keys with no handuq counterpart.
        mismatched: ``(source key, handuq key, source shape, expected shape)``.
        ignored: source keys deliberately left out, by reason.
        discriminator: source keys of HaMeR's pose discriminator, kept apart.
    """

    source: str
    source_head: str
    head: str
    mapped: list[str] = field(default_factory=list)
    fresh: list[str] = field(default_factory=list)
    missing: list[str] = field(default_factory=list)
    unexpected: list[str] = field(default_factory=list)
    mismatched: list[tuple[str, str, tuple[int, ...], tuple[int, ...]]] = field(
        default_factory=list
    )
    ignored: dict[str, list[str]] = field(default_factory=dict)
    discriminator: list[str] = field(default_factory=list)

    @property
    def ok(self) -> bool:
        """No missing, unexpected or mismatched keys."""
        return not (self.missing or self.unexpected or self.mismatched)

    def summary(self) -> str:
        """One line: the counts, and the first offending keys if any."""

        parts = [f"{len(self.mapped)} tensors mapped"]
        if self.fresh:
            parts.append(f"{len(self.fresh)} freshly initialised ({self.head} head)")
        if self.missing:
            parts.append(f"{len(self.missing)} missing: {abbreviate_keys(self.missing)}")
        if self.unexpected:
            parts.append(f"{len(self.unexpected)} unexpected: {abbreviate_keys(self.unexpected)}")
        if self.mismatched:
            shapes = [f"{s} {list(a)} vs {list(b)}" for s, _, a, b in self.mismatched]
            parts.append(f"{len(self.mismatched)} shape-mismatched: {abbreviate_keys(shapes)}")
        return "; ".join(parts)

    def format(self) -> str:
        """The full report, one key per line."""
        lines = [
            f"import of {self.source}: source head {self.source_head!r} -> head {self.head!r}",
            f"  mapped: {len(self.mapped)} tensors",
        ]
        sections: list[tuple[str, list[str]]] = [
            ("freshly initialised", self.fresh),
            ("MISSING", self.missing),
            ("UNEXPECTED", self.unexpected),
            (
                "SHAPE-MISMATCHED",
                [f"{s} -> {t}: {list(a)} vs expected {list(b)}" for s, t, a, b in self.mismatched],
            ),
            ("pose discriminator, kept as discriminator_state_dict", self.discriminator),
        ]
        sections += [(f"ignored, {reason}", keys) for reason, keys in self.ignored.items()]
        for title, keys in sections:
            if keys:
                lines.append(f"  {title}: {len(keys)}")
                lines.extend(f"    {key}" for key in keys)
        lines.append("  result: " + ("ok" if self.ok else "FAILED (strict)"))
        return "\n".join(lines)

    def to_dict(self) -> dict[str, Any]:
        """Counts and lists, for storing in the imported checkpoint."""
        return {
            "source": self.source,
            "source_head": self.source_head,
            "head": self.head,
            "mapped": len(self.mapped),
            "fresh": list(self.fresh),
            "missing": list(self.missing),
            "unexpected": list(self.unexpected),
            "mismatched": [[s, t, list(a), list(b)] for s, t, a, b in self.mismatched],
            "ignored": {reason: len(keys) for reason, keys in self.ignored.items()},
            "discriminator": len(self.discriminator),
        }


def infer_head_kind(keys: Iterable[str], path: str | PathLike[str] | None = None) -> str:
    """The uncertainty head kind a HaMeR / release state dict holds (see the module docstring).

    Raises:
        InputError: an ``uncertainty_head`` of no known layout.
    """
    keys = set(keys)
    for kind, key in _RELEASE_HEAD_KEYS.items():
        if key in keys:
            if kind == "ours" and _RELEASE_W_KEY not in keys:
                return "ours_wo_linear"
            return kind
    if any(k.startswith("uncertainty_head.") for k in keys):
        raise InputError(path, "holds an uncertainty_head of no known layout")
    return "deterministic"


def _rename(key: str) -> str | None:
    for source, target in _RENAMES:
        if key == source or (source.endswith(".") and key.startswith(source)):
            return target + key[len(source) :]
    return None


def _ignored_reason(key: str) -> str | None:
    for prefix, reason in _IGNORED:
        if key == prefix or (prefix.endswith((".", "_")) and key.startswith(prefix)):
            return reason
    return None


def expected_state_shapes(config: ArchitectureConfig, head: str) -> dict[str, torch.Tensor]:
    """The checkpointed tensors of a model of ``config`` and ``head``, on the meta device
    (names, shapes and dtypes only; nothing is allocated, even for the ``hamer`` preset)."""
    with torch.device("meta"):
        parts = nn.ModuleDict(
            {
                "backbone": build_backbone(config),
                "mano_head": build_mano_head(config),
                "uncertainty_head": build_uncertainty_head(config, head),
            }
        )
    return dict(parts.state_dict())


def map_state_dict(
    source: Mapping[str, torch.Tensor],
    config: ArchitectureConfig,
    head: str | None = None,
    path: str | PathLike[str] | None = None,
) -> tuple[dict[str, torch.Tensor], dict[str, torch.Tensor], ImportReport]:
    """Map a HaMeR / release ``source`` state dict onto handuq's names (no fresh values).

    Works on meta tensors too, so a name-and-shape check of the full ``hamer`` preset
    allocates nothing.

    Args:
        source: the source ``state_dict``.
        config: the sizes of the target model.
        head: target head kind; ``None`` takes the source's. A source with an uncertainty head
            must be imported as that kind; plain HaMeR takes any.
        path: named in errors.

    Returns:
        ``(state, discriminator, report)``: the mapped handuq tensors, the pose
        discriminator's tensors (prefix stripped) and the report. Keys to initialise fresh
        are listed in ``report.fresh`` and absent from ``state``.

    Raises:
        InputError: ``head`` differs from the source's head.
        ValueError: ``head`` is not a registered kind.
    """
    source_head = infer_head_kind(source.keys(), path)
    target_head = source_head if head is None else head
    if source_head != "deterministic" and target_head != source_head:
        raise InputError(
            path, f"holds a {source_head!r} uncertainty head, cannot import it as {target_head!r}"
        )
    expected = expected_state_shapes(config, target_head)
    report = ImportReport(str(path), source_head, target_head)
    state: dict[str, torch.Tensor] = {}
    discriminator: dict[str, torch.Tensor] = {}
    for key, tensor in source.items():
        if key.startswith(DISCRIMINATOR_PREFIX):
            discriminator[key[len(DISCRIMINATOR_PREFIX) :]] = tensor
            report.discriminator.append(key)
            continue
        reason = _ignored_reason(key)
        if reason is not None:
            report.ignored.setdefault(reason, []).append(key)
            continue
        target = _rename(key)
        if target is None or target not in expected:
            report.unexpected.append(key)
        elif tuple(tensor.shape) != tuple(expected[target].shape):
            report.mismatched.append(
                (key, target, tuple(tensor.shape), tuple(expected[target].shape))
            )
        else:
            state[target] = tensor.to(expected[target].dtype)
            report.mapped.append(target)
    mismatched_targets = {target for _, target, _, _ in report.mismatched}
    for key in expected:
        if key in state or key in mismatched_targets:
            continue
        fresh = source_head == "deterministic" and key.startswith("uncertainty_head.")
        (report.fresh if fresh else report.missing).append(key)
    return state, discriminator, report


def _fresh_values(
    config: ArchitectureConfig, head: str, keys: Iterable[str]
) -> dict[str, torch.Tensor]:
    """Freshly initialised values for ``keys``, building only the parts that hold them."""
    builders = {
        "backbone": lambda: build_backbone(config),
        "mano_head": lambda: build_mano_head(config),
        "uncertainty_head": lambda: build_uncertainty_head(config, head),
    }
    keys = list(keys)
    values: dict[str, torch.Tensor] = {}
    for part, builder in builders.items():
        if any(k.startswith(part + ".") for k in keys):
            built = {f"{part}.{k}": v for k, v in builder().state_dict().items()}
            values.update({k: built[k] for k in keys if k in built})
    return values


def import_checkpoint(
    src: str | PathLike[str],
    out: str | PathLike[str],
    preset: str = "hamer",
    head: str | None = None,
    strict: bool = True,
) -> ImportReport:
    """Convert a HaMeR or paper-release checkpoint into a handuq checkpoint at ``out``.

    Args:
        src: the ``.ckpt`` (a Lightning checkpoint with ``state_dict``, or a bare state dict).
        out: the handuq checkpoint to write (atomically).
        preset: target model sizes (``hamer`` for the released weights).
        head: target head kind; ``None`` keeps the source's (plain HaMeR: ``deterministic``).
        strict: refuse any missing, unexpected or shape-mismatched key. Without it, missing
            and mismatched tensors are freshly initialised and unexpected ones dropped, all
            listed in the report.

    Returns:
        The :class:`ImportReport` (also stored, as counts, in the output's ``handuq.import``).

    Raises:
        InputError: unreadable file, no state dict, a handuq checkpoint already, or a head
            of another kind than the one requested.
        CheckpointImportError: a strict import with missing / unexpected / mismatched keys.
    """
    config = get_preset(preset)
    if head is not None:
        lookup(HEADS, head, "head kind")  # before a multi-GB file is read
    checkpoint = read_checkpoint(resolve_checkpoint(src))
    if isinstance(checkpoint, Mapping) and "handuq" in checkpoint:
        raise InputError(src, "is already a handuq checkpoint; load it with load_model")
    source = checkpoint.get("state_dict", checkpoint) if isinstance(checkpoint, Mapping) else None
    if not isinstance(source, Mapping) or not all(
        isinstance(v, torch.Tensor) for v in source.values()
    ):
        raise InputError(src, "holds no state_dict of tensors")
    state, discriminator, report = map_state_dict(source, config, head, src)
    if strict and not report.ok:
        raise CheckpointImportError(src, report)
    to_initialise = report.fresh + report.missing + [t for _, t, _, _ in report.mismatched]
    state.update(_fresh_values(config, report.head, to_initialise))
    spec = {"preset": preset, "head": report.head, "mano": None}
    metadata = handuq_metadata(spec)
    metadata["import"] = report.to_dict()
    extra = {"discriminator_state_dict": discriminator} if discriminator else {}
    write_checkpoint(out, {k: v.contiguous() for k, v in state.items()}, metadata, **extra)
    return report
