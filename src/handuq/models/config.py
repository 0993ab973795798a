"""Model sizes: one frozen dataclass, the only thing a preset changes."""

from __future__ import annotations

from dataclasses import asdict, dataclass

__all__ = ["BACKBONES", "ArchitectureConfig"]

BACKBONES = ("vit", "cnn")


@dataclass(frozen=True)
class ArchitectureConfig:
    """Sizes of a :class:`~handuq.models.hamer.HandPoseModel`.

    Attributes:
        crop_size: side of the square input crop, px; the ViT sees its centre
            ``crop_size x crop_size * 3/4`` columns (HaMeR: 256 -> 256 x 192).
        patch_size: ViT patch side, px.
        embed_dim, depth, num_heads, mlp_dim: ViT width, blocks, heads and MLP width.
        drop_path_rate: ViT stochastic depth at the last block (HaMeR's ViT-H: 0.55).
        decoder_dim, decoder_depth, decoder_heads, decoder_dim_head, decoder_mlp_dim: the
            pose and uncertainty decoders (same shape); their context width is ``embed_dim``.
        decoder_dropout: dropout inside the decoders (HaMeR: 0).
        backbone: ``"vit"`` (HaMeR's ViT) or ``"cnn"`` (:class:`~handuq.models.convnet.ConvNet`,
            ``embed_dim`` channels on the same stride-16 grid; ``depth``, ``num_heads``,
            ``mlp_dim`` and ``patch_size`` are the ViT's and unused by it).
        cnn_width: the ConvNet's first stage width (its stages: ``cnn_width * (1, 2, 4)``).
    """

    crop_size: int
    patch_size: int
    embed_dim: int
    depth: int
    num_heads: int
    mlp_dim: int
    drop_path_rate: float
    decoder_dim: int
    decoder_depth: int
    decoder_heads: int
    decoder_dim_head: int
    decoder_mlp_dim: int
    decoder_dropout: float = 0.0
    backbone: str = "vit"
    cnn_width: int = 32

    def __post_init__(self) -> None:
        if self.backbone not in BACKBONES:
            raise ValueError(
                f"backbone: expected one of {', '.join(BACKBONES)}, got {self.backbone!r}"
            )
        if self.cnn_width < 1:
            raise ValueError(f"cnn_width: expected a positive integer, got {self.cnn_width}")
        if self.crop_size % 8:
            raise ValueError(f"crop_size: expected a multiple of 8, got {self.crop_size}")
        if self.embed_dim % self.num_heads:
            raise ValueError(
                f"embed_dim ({self.embed_dim}) must be divisible by num_heads ({self.num_heads})"
            )

    @property
    def image_hw(self) -> tuple[int, int]:
        """``(height, width)`` the ViT sees: the crop's centre 3/4 of the columns."""
        return self.crop_size, self.crop_size - 2 * self.column_margin

    @property
    def column_margin(self) -> int:
        """Columns cut from each side of the crop (HaMeR: 32 of 256)."""
        return self.crop_size // 8

    def to_dict(self) -> dict[str, int | float]:
        return asdict(self)
