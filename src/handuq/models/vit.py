"""ViTPose-style Vision Transformer backbone, as HaMeR uses it (ViT-H/16 at 256 x 192).

Parameter names follow HaMeR's checkpoint (``backbone.*`` there), so its weights load by name:
``patch_embed.proj``, ``pos_embed``, ``blocks.{i}.{norm1, attn.qkv, attn.proj, norm2, mlp.fc1,
mlp.fc2}``, ``last_norm``.

Convention:
    ``pos_embed`` has one row more than there are patches: ViTPose was initialised from a
    classifier ViT whose first row belonged to the class token. There is no class token;
    ViTPose (and so HaMeR) adds that first row to every patch as a shared bias:
    ``tokens + pos_embed[:, 1:] + pos_embed[:, :1]``.
    The patch convolution pads each side by ``PATCH_PADDING_PX`` (ViTPose's
    ``4 + 2 * (ratio // 2 - 1)`` at ratio 1), which at 256 x 192 with 16-px patches still gives
    a 16 x 12 grid.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

__all__ = ["PATCH_PADDING_PX", "ViT", "patch_grid"]

PATCH_PADDING_PX = 2
LAYER_NORM_EPS = 1e-6  # ViTPose's norm layers


def patch_grid(image_hw: tuple[int, int], patch_size: int) -> tuple[int, int]:
    """Number of patch rows and columns for an ``image_hw`` input (padding included)."""
    return tuple((size + 2 * PATCH_PADDING_PX - patch_size) // patch_size + 1 for size in image_hw)


class PatchEmbed(nn.Module):
    """``img (B, 3, H, W)`` -> ``tokens (B, Hp * Wp, dim)``, row-major over the patch grid."""

    def __init__(self, patch_size: int, dim: int, in_channels: int = 3) -> None:
        super().__init__()
        self.proj = nn.Conv2d(
            in_channels, dim, kernel_size=patch_size, stride=patch_size, padding=PATCH_PADDING_PX
        )

    def forward(self, img: torch.Tensor) -> torch.Tensor:
        return self.proj(img).flatten(2).transpose(1, 2)


class Attention(nn.Module):
    """Multi-head self-attention with a fused ``qkv`` projection (biases on) and ``proj``."""

    def __init__(self, dim: int, num_heads: int, dropout: float = 0.0) -> None:
        super().__init__()
        self.num_heads = num_heads
        self.dropout = dropout
        self.qkv = nn.Linear(dim, 3 * dim)
        self.proj = nn.Linear(dim, dim)

    def forward(self, tokens: torch.Tensor) -> torch.Tensor:
        batch, length, dim = tokens.shape
        qkv = self.qkv(tokens).reshape(batch, length, 3, self.num_heads, dim // self.num_heads)
        q, k, v = qkv.permute(2, 0, 3, 1, 4)  # each (B, heads, N, head_dim)
        out = F.scaled_dot_product_attention(
            q, k, v, dropout_p=self.dropout if self.training else 0.0
        )
        return self.proj(out.transpose(1, 2).reshape(batch, length, dim))


class Mlp(nn.Module):
    """``fc1 -> GELU -> fc2``."""

    def __init__(self, dim: int, hidden_dim: int) -> None:
        super().__init__()
        self.fc1 = nn.Linear(dim, hidden_dim)
        self.fc2 = nn.Linear(hidden_dim, dim)

    def forward(self, tokens: torch.Tensor) -> torch.Tensor:
        return self.fc2(F.gelu(self.fc1(tokens)))


def drop_path(x: torch.Tensor, rate: float, training: bool) -> torch.Tensor:
    """Stochastic depth: zero a residual branch per sample with probability ``rate``."""
    if rate == 0.0 or not training:
        return x
    keep = 1.0 - rate
    mask = x.new_empty((x.shape[0],) + (1,) * (x.ndim - 1)).bernoulli_(keep)
    return x * mask / keep


class Block(nn.Module):
    """Pre-norm transformer block: ``x + attn(norm1(x))``, then ``x + mlp(norm2(x))``."""

    def __init__(self, dim: int, num_heads: int, mlp_dim: int, drop_path_rate: float) -> None:
        super().__init__()
        self.drop_path_rate = drop_path_rate
        self.norm1 = nn.LayerNorm(dim, eps=LAYER_NORM_EPS)
        self.attn = Attention(dim, num_heads)
        self.norm2 = nn.LayerNorm(dim, eps=LAYER_NORM_EPS)
        self.mlp = Mlp(dim, mlp_dim)

    def forward(self, tokens: torch.Tensor) -> torch.Tensor:
        rate, training = self.drop_path_rate, self.training
        tokens = tokens + drop_path(self.attn(self.norm1(tokens)), rate, training)
        return tokens + drop_path(self.mlp(self.norm2(tokens)), rate, training)


class ViT(nn.Module):
    """ViTPose backbone: ``img (B, 3, H, W)`` -> ``features (B, dim, Hp, Wp)``.

    Args:
        image_hw: input height and width in pixels (HaMeR: 256 x 192).
        patch_size: square patch side in pixels.
        dim: token width; ``depth`` blocks of ``num_heads`` heads and an ``mlp_dim`` MLP.
        drop_path_rate: stochastic depth of the last block, rising linearly from 0 at the first.
    """

    def __init__(
        self,
        image_hw: tuple[int, int],
        patch_size: int,
        dim: int,
        depth: int,
        num_heads: int,
        mlp_dim: int,
        drop_path_rate: float = 0.0,
    ) -> None:
        super().__init__()
        self.image_hw = tuple(image_hw)
        self.grid_hw = patch_grid(self.image_hw, patch_size)
        self.patch_embed = PatchEmbed(patch_size, dim)
        num_patches = self.grid_hw[0] * self.grid_hw[1]
        self.pos_embed = nn.Parameter(torch.zeros(1, num_patches + 1, dim))
        rates = [drop_path_rate * i / max(depth - 1, 1) for i in range(depth)]
        self.blocks = nn.ModuleList(Block(dim, num_heads, mlp_dim, rate) for rate in rates)
        self.last_norm = nn.LayerNorm(dim, eps=LAYER_NORM_EPS)
        self.reset_parameters()

    def reset_parameters(self) -> None:
        """ViTPose's initialisation: truncated normal (std 0.02) weights, zero biases."""
        nn.init.trunc_normal_(self.pos_embed, std=0.02)
        for module in self.modules():
            if isinstance(module, nn.Linear):
                nn.init.trunc_normal_(module.weight, std=0.02)
                nn.init.zeros_(module.bias)
            elif isinstance(module, nn.LayerNorm):
                nn.init.ones_(module.weight)
                nn.init.zeros_(module.bias)

    def forward(self, img: torch.Tensor) -> torch.Tensor:
        tokens = self.patch_embed(img)
        tokens = tokens + self.pos_embed[:, 1:] + self.pos_embed[:, :1]
        for block in self.blocks:
            tokens = block(tokens)
        tokens = self.last_norm(tokens)
        return tokens.transpose(1, 2).reshape(img.shape[0], -1, *self.grid_hw)
