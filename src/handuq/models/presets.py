"""Model presets and :func:`build_model`: one model class, sizes chosen by name.

==========  =====  =====  ====  =====  =====  ======  ========================  ============
preset      crop   patch  dim   depth  heads  mlp     decoder (depth/dim/heads)  purpose
==========  =====  =====  ====  =====  =====  ======  ========================  ============
hamer       256    16     1280  32     16     5120    6 / 1024 / 8 x 64, 1024   HaMeR, import
small       128    8      192   6      3      768     3 / 256 / 4 x 32, 512     CPU studies
tiny        128    16     96    3      3      384     2 / 128 / 4 x 32, 256     CPU demo, tests
tiny-cnn    128    -      96    -      -      -       2 / 128 / 4 x 32, 256     CPU pre-training
wide-cnn    128    -      96    -      -      -       2 / 128 / 4 x 32, 256     CPU pre-training
==========  =====  =====  ====  =====  =====  ======  ========================  ============

``tiny-cnn`` is ``tiny`` with the convolutional backbone (:mod:`handuq.models.convnet`,
stage widths 32 / 64 / 128) in the ViT's place: the same decoders, heads and output.
``wide-cnn`` doubles the ConvNet's widths (64 / 128 / 256).

Parameter counts and step times are in ``docs/model.md``.
"""

from __future__ import annotations

import dataclasses
from os import PathLike
from typing import TYPE_CHECKING

from handuq.models.config import ArchitectureConfig
from handuq.registry import lookup

if TYPE_CHECKING:  # the model imports torch: only build_model needs it
    from handuq.models.hamer import HandPoseModel

__all__ = ["MODEL_PRESETS", "build_model", "get_preset"]

# The ViT presets of the module docstring's table: one row a preset, values of these fields.
_SIZE_FIELDS = (
    "crop_size", "patch_size", "embed_dim", "depth", "num_heads", "mlp_dim", "drop_path_rate",
    "decoder_dim", "decoder_depth", "decoder_heads", "decoder_dim_head", "decoder_mlp_dim",
)  # fmt: skip
_VIT_PRESETS: dict[str, tuple[int | float, ...]] = {
    "hamer": (256, 16, 1280, 32, 16, 5120, 0.55, 1024, 6, 8, 64, 1024),
    "small": (128, 8, 192, 6, 3, 768, 0.0, 256, 3, 4, 32, 512),
    "tiny": (128, 16, 96, 3, 3, 384, 0.0, 128, 2, 4, 32, 256),
}

MODEL_PRESETS: dict[str, ArchitectureConfig] = {
    name: ArchitectureConfig(**dict(zip(_SIZE_FIELDS, row, strict=True)))  # type: ignore[arg-type]
    for name, row in _VIT_PRESETS.items()
}
MODEL_PRESETS["tiny-cnn"] = dataclasses.replace(MODEL_PRESETS["tiny"], backbone="cnn")
MODEL_PRESETS["wide-cnn"] = dataclasses.replace(MODEL_PRESETS["tiny-cnn"], cnn_width=64)


def get_preset(name: str) -> ArchitectureConfig:
    """The :class:`ArchitectureConfig` registered as ``name``; ``ValueError`` lists the valid
    names."""
    return lookup(MODEL_PRESETS, name, "model preset")


def build_model(
    preset: str = "tiny",
    head: str | None = None,
    hand_layer: object | str | PathLike[str] | None = None,
) -> HandPoseModel:
    """Build a freshly initialised :class:`HandPoseModel` of size ``preset`` with ``head``.

    Args:
        preset: one of :data:`MODEL_PRESETS`.
        head: an uncertainty head kind (:data:`handuq.uncertainty.heads.HEAD_KINDS`);
            ``None``: the recommended one.
        hand_layer: a :class:`handuq.hand.HandLayer`, a path to a MANO file (recorded in saved
            checkpoints), or ``None`` for the procedural hand.
    """
    from handuq.models.hamer import HandPoseModel

    return HandPoseModel(get_preset(preset), head=head, hand_layer=hand_layer, preset=preset)
