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
stage widths 32 / 64 / 128) in the ViT's place: the same decoders, heads and output, about 3x
the ViT's step time on a CPU. ``wide-cnn`` doubles the ConvNet's widths (64 / 128 / 256).

Parameter counts are in ``docs/model.md``.
"""

from __future__ import annotations

import dataclasses
from os import PathLike

from handuq.models.config import ArchitectureConfig
from handuq.models.hamer import HandPoseModel
from handuq.registry import lookup

__all__ = ["MODEL_PRESETS", "build_model", "get_preset"]

MODEL_PRESETS: dict[str, ArchitectureConfig] = {
    "hamer": ArchitectureConfig(
        crop_size=256,
        patch_size=16,
        embed_dim=1280,
        depth=32,
        num_heads=16,
        mlp_dim=5120,
        drop_path_rate=0.55,
        decoder_dim=1024,
        decoder_depth=6,
        decoder_heads=8,
        decoder_dim_head=64,
        decoder_mlp_dim=1024,
    ),
    "small": ArchitectureConfig(
        crop_size=128,
        patch_size=8,
        embed_dim=192,
        depth=6,
        num_heads=3,
        mlp_dim=768,
        drop_path_rate=0.0,
        decoder_dim=256,
        decoder_depth=3,
        decoder_heads=4,
        decoder_dim_head=32,
        decoder_mlp_dim=512,
    ),
    "tiny": ArchitectureConfig(
        crop_size=128,
        patch_size=16,
        embed_dim=96,
        depth=3,
        num_heads=3,
        mlp_dim=384,
        drop_path_rate=0.0,
        decoder_dim=128,
        decoder_depth=2,
        decoder_heads=4,
        decoder_dim_head=32,
        decoder_mlp_dim=256,
    ),
}
MODEL_PRESETS["tiny-cnn"] = dataclasses.replace(MODEL_PRESETS["tiny"], backbone="cnn")
MODEL_PRESETS["wide-cnn"] = dataclasses.replace(MODEL_PRESETS["tiny-cnn"], cnn_width=64)


def get_preset(name: str) -> ArchitectureConfig:
    """The :class:`ArchitectureConfig` registered as ``name``; ``ValueError`` lists the valid
    names."""
    return lookup(MODEL_PRESETS, name, "model preset")


def build_model(
    preset: str = "tiny",
    head: str = "ours",
    hand_layer: object | str | PathLike[str] | None = None,
) -> HandPoseModel:
    """Build a freshly initialised :class:`HandPoseModel` of size ``preset`` with ``head``.

    Args:
        preset: one of :data:`MODEL_PRESETS`.
        head: an uncertainty head kind (:data:`handuq.uncertainty.heads.HEAD_KINDS`).
        hand_layer: a :class:`handuq.hand.HandLayer`, a path to a MANO file (recorded in saved
            checkpoints), or ``None`` for the procedural hand.
    """
    return HandPoseModel(get_preset(preset), head=head, hand_layer=hand_layer, preset=preset)
