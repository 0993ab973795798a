"""A small convolutional backbone for CPU training: the ViT's place, the same output.

``img (B, 3, H, W)`` -> ``features (B, embed_dim, H / 16, W / 16)`` like the ViT's patch
grid, so the pose and uncertainty decoders read it unchanged. A 4 x 4 stride-4 stem (each
4 x 4 patch to ``width`` channels), a 3 x 3 convolution at that resolution, two stages that
each halve the side (a strided 3 x 3 convolution and a 3 x 3 one), batch norm and ReLU after
every convolution, then a 1 x 1 projection to ``embed_dim``. Widths: ``width * (1, 2, 4)``.
"""

from __future__ import annotations

import torch
from torch import nn

__all__ = ["ConvNet"]


def _conv(c_in: int, c_out: int, kernel: int, stride: int, padding: int) -> list[nn.Module]:
    return [
        nn.Conv2d(c_in, c_out, kernel, stride, padding, bias=False),
        nn.BatchNorm2d(c_out),
        nn.ReLU(inplace=True),
    ]


class ConvNet(nn.Module):
    """The convolutional backbone (``embed_dim`` output channels, stride 16)."""

    def __init__(self, embed_dim: int, width: int = 32) -> None:
        super().__init__()
        w1, w2, w3 = width, 2 * width, 4 * width
        layers = _conv(3, w1, 4, 4, 0) + _conv(w1, w1, 3, 1, 1)
        layers += _conv(w1, w2, 3, 2, 1) + _conv(w2, w2, 3, 1, 1)
        layers += _conv(w2, w3, 3, 2, 1) + _conv(w3, w3, 3, 1, 1)
        self.features = nn.Sequential(*layers)
        self.proj = nn.Conv2d(w3, embed_dim, 1)

    def forward(self, img: torch.Tensor) -> torch.Tensor:
        """``img (B, 3, H, W)`` -> ``(B, embed_dim, ceil(H / 16), ceil(W / 16))`` (H, W
        multiples of 4)."""
        return self.proj(self.features(img))
