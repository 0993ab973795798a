"""HaMeR's transformer decoder: one query token cross-attending to the image features.

Parameter names follow HaMeR's ``TransformerDecoder`` so checkpoints load by name:
``to_token_embedding``, ``pos_embedding``, and ``transformer.layers.{i}.{0, 1, 2}`` for the
pre-norm self-attention (``norm``, ``fn.to_qkv``, ``fn.to_out.0``), cross-attention (``norm``,
``fn.to_kv``, ``fn.to_q``, ``fn.to_out.0``) and feed-forward (``norm``, ``fn.net.0``,
``fn.net.3``) of each layer.

Convention:
    The query is HaMeR's constant zero token ``(B, 1, 1)`` (``TRANSFORMER_INPUT: zero``); its
    embedding is therefore the bias of ``to_token_embedding`` plus ``pos_embedding``. Each
    sub-layer is residual, ``x + fn(norm(x))``. Dropout sits where HaMeR has it (attention
    weights, after each output projection, after the GELU and at the end of the feed-forward);
    HaMeR trains with all of it at 0. HaMeR's token-embedding dropout (``emb_dropout``, 0 in
    HaMeR, and meaningless for a single query token) is not offered.
"""

from __future__ import annotations

from collections.abc import Iterable

import torch
import torch.nn.functional as F
from torch import nn

__all__ = ["TransformerDecoder"]


class PreNorm(nn.Module):
    """``fn(norm(x), ...)``: a LayerNorm before the wrapped sub-layer."""

    def __init__(self, dim: int, fn: nn.Module) -> None:
        super().__init__()
        self.norm = nn.LayerNorm(dim)
        self.fn = fn

    def forward(self, x: torch.Tensor, **kwargs: torch.Tensor) -> torch.Tensor:
        return self.fn(self.norm(x), **kwargs)


def _attend(
    q: torch.Tensor, k: torch.Tensor, v: torch.Tensor, heads: int, dropout: float
) -> torch.Tensor:
    """Attention over ``heads``: ``q (B, Nq, h*d)``, ``k, v (B, Nk, h*d)`` -> ``(B, Nq, h*d)``."""

    def split(t: torch.Tensor) -> torch.Tensor:
        return t.unflatten(-1, (heads, -1)).transpose(1, 2)

    out = F.scaled_dot_product_attention(split(q), split(k), split(v), dropout_p=dropout)
    return out.transpose(1, 2).flatten(2)


class SelfAttention(nn.Module):
    """Multi-head self-attention; ``to_qkv`` has no bias, as in HaMeR."""

    def __init__(self, dim: int, heads: int, dim_head: int, dropout: float) -> None:
        super().__init__()
        inner = heads * dim_head
        self.heads = heads
        self.dropout = dropout
        self.to_qkv = nn.Linear(dim, 3 * inner, bias=False)
        self.to_out = nn.Sequential(nn.Linear(inner, dim), nn.Dropout(dropout))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        q, k, v = self.to_qkv(x).chunk(3, dim=-1)
        p = self.dropout if self.training else 0.0
        return self.to_out(_attend(q, k, v, self.heads, p))


class CrossAttention(nn.Module):
    """Multi-head attention of the query tokens to ``context (B, N, context_dim)``."""

    def __init__(
        self, dim: int, context_dim: int, heads: int, dim_head: int, dropout: float
    ) -> None:
        super().__init__()
        inner = heads * dim_head
        self.heads = heads
        self.dropout = dropout
        self.to_kv = nn.Linear(context_dim, 2 * inner, bias=False)
        self.to_q = nn.Linear(dim, inner, bias=False)
        self.to_out = nn.Sequential(nn.Linear(inner, dim), nn.Dropout(dropout))

    def forward(self, x: torch.Tensor, context: torch.Tensor) -> torch.Tensor:
        k, v = self.to_kv(context).chunk(2, dim=-1)
        p = self.dropout if self.training else 0.0
        return self.to_out(_attend(self.to_q(x), k, v, self.heads, p))


class FeedForward(nn.Module):
    """``Linear -> GELU -> Dropout -> Linear -> Dropout`` (indices 0 and 3 hold the weights)."""

    def __init__(self, dim: int, hidden_dim: int, dropout: float) -> None:
        super().__init__()
        self.net = nn.Sequential(
            nn.Linear(dim, hidden_dim),
            nn.GELU(),
            nn.Dropout(dropout),
            nn.Linear(hidden_dim, dim),
            nn.Dropout(dropout),
        )

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.net(x)


def _decoder_layer(
    dim: int, context_dim: int, heads: int, dim_head: int, mlp_dim: int, dropout: float
) -> nn.ModuleList:
    """One layer of the decoder: [self-attention, cross-attention, feed-forward], each pre-norm."""
    return nn.ModuleList(
        [
            PreNorm(dim, SelfAttention(dim, heads, dim_head, dropout)),
            PreNorm(dim, CrossAttention(dim, context_dim, heads, dim_head, dropout)),
            PreNorm(dim, FeedForward(dim, mlp_dim, dropout)),
        ]
    )


class CrossAttentionStack(nn.Module):
    """``layers`` (each of :func:`_decoder_layer`) in turn, every sub-layer residual."""

    def __init__(self, layers: Iterable[nn.ModuleList]) -> None:
        super().__init__()
        self.layers = nn.ModuleList(layers)

    def forward(self, x: torch.Tensor, context: torch.Tensor) -> torch.Tensor:
        for self_attn, cross_attn, feed_forward in self.layers:
            x = self_attn(x) + x
            x = cross_attn(x, context=context) + x
            x = feed_forward(x) + x
        return x


class TransformerDecoder(nn.Module):
    """``context (B, N, context_dim)`` -> ``token (B, dim)``: the decoded query token.

    Args:
        dim: token width; ``depth`` layers of ``heads`` heads of ``dim_head`` each.
        mlp_dim: hidden width of the feed-forward.
        context_dim: width of the image feature tokens (the backbone's ``dim``).
        dropout: dropout probability at HaMeR's places (0 in HaMeR).
    """

    def __init__(
        self,
        dim: int,
        depth: int,
        heads: int,
        dim_head: int,
        mlp_dim: int,
        context_dim: int,
        dropout: float = 0.0,
    ) -> None:
        super().__init__()
        self.to_token_embedding = nn.Linear(1, dim)
        self.pos_embedding = nn.Parameter(torch.randn(1, 1, dim))
        self.transformer = CrossAttentionStack(
            _decoder_layer(dim, context_dim, heads, dim_head, mlp_dim, dropout)
            for _ in range(depth)
        )

    def forward(self, context: torch.Tensor) -> torch.Tensor:
        query = context.new_zeros(context.shape[0], 1, 1)
        token = self.to_token_embedding(query) + self.pos_embedding
        return self.transformer(token, context=context)[:, 0]
