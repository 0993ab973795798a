"""Linear algebra in operations every backend exports (ONNX has no triangular solve)."""

from __future__ import annotations

import torch
from torch import Tensor

__all__ = ["lower_inverse", "symmetrised", "tril_inverse_blocked"]


def tril_inverse_blocked(tril: Tensor) -> Tensor:
    """Inverse of lower-triangular ``tril (B, d, d)`` by recursive 2x2 block inversion.

    With ``L = [[A, 0], [C, B]]``, ``L^-1 = [[A^-1, 0], [-B^-1 C A^-1, B^-1]]``. Starting from
    the reciprocal diagonal, each level doubles the block size for all blocks at once, so the
    graph holds ``ceil(log2 d)`` levels of batched matmuls (ONNX has no triangular solve).
    ``d`` is padded to a power of two with an identity block.
    """
    batch, d = tril.shape[0], tril.shape[-1]
    size = 1 << max(d - 1, 0).bit_length()
    padded = torch.zeros(batch, size, size, dtype=tril.dtype, device=tril.device)
    padded[:, :d, :d] = torch.tril(tril)
    if size > d:
        padded[:, d:, d:] = torch.eye(size - d, dtype=tril.dtype, device=tril.device)
    inverse = (1.0 / torch.diagonal(padded, dim1=-2, dim2=-1)).reshape(batch, size, 1, 1)
    block = 1
    while block < size:
        count = size // (2 * block)
        blocks = padded.reshape(batch, count, 2 * block, count, 2 * block)
        blocks = torch.diagonal(blocks, dim1=1, dim2=3).permute(0, 3, 1, 2)  # (B, n, 2b, 2b)
        pairs = inverse.reshape(batch, count, 2, block, block)
        upper_inv, lower_inv = pairs[:, :, 0], pairs[:, :, 1]
        coupling = -lower_inv @ blocks[:, :, block:, :block] @ upper_inv
        zeros = torch.zeros_like(coupling)
        inverse = torch.cat(
            [torch.cat([upper_inv, zeros], dim=-1), torch.cat([coupling, lower_inv], dim=-1)],
            dim=-2,
        )
        block *= 2
    return inverse.reshape(batch, size, size)[:, :d, :d]


def lower_inverse(tril: Tensor) -> Tensor:
    """``L^-1 (B, d, d)`` of lower-triangular ``tril (B, d, d)`` by a triangular solve."""
    eye = torch.eye(tril.shape[-1], device=tril.device, dtype=tril.dtype)
    return torch.linalg.solve_triangular(tril, eye, upper=False)


def symmetrised(matrix: Tensor) -> Tensor:
    """``(M + M^T) / 2``: a product meant to be symmetric, rid of its round-off asymmetry."""
    return 0.5 * (matrix + matrix.mT)
