"""The backbone and decoder against naive float64 re-implementations of HaMeR's layers."""

import math

import torch

from handuq.models.decoder import TransformerDecoder
from handuq.models.vit import ViT, patch_grid


def _attention_naive(q, k, v, heads):
    """Per-head loop with an explicit softmax: HaMeR's ``b n (h d) -> b h n d`` split."""
    d = q.shape[-1] // heads
    outs = []
    for h in range(heads):
        qh, kh, vh = (t[..., h * d : (h + 1) * d] for t in (q, k, v))
        weights = torch.softmax(qh @ kh.transpose(-1, -2) / math.sqrt(d), dim=-1)
        outs.append(weights @ vh)
    return torch.cat(outs, dim=-1)


def _layer_norm(x, norm):
    mean = x.mean(-1, keepdim=True)
    var = ((x - mean) ** 2).mean(-1, keepdim=True)
    return (x - mean) / torch.sqrt(var + norm.eps) * norm.weight + norm.bias


def _gelu(x):
    return 0.5 * x * (1.0 + torch.erf(x / math.sqrt(2.0)))


def _vit_naive(vit, img, heads):
    conv = vit.patch_embed.proj
    tokens = torch.nn.functional.conv2d(img, conv.weight, conv.bias, stride=16, padding=2)
    grid = tokens.shape[-2:]
    x = tokens.flatten(2).transpose(1, 2)
    x = x + vit.pos_embed[:, 1:] + vit.pos_embed[:, :1]  # ViTPose's shared first row
    for block in vit.blocks:
        h = _layer_norm(x, block.norm1)
        q, k, v = (h @ block.attn.qkv.weight.T + block.attn.qkv.bias).chunk(3, dim=-1)
        x = x + _attention_naive(q, k, v, heads) @ block.attn.proj.weight.T + block.attn.proj.bias
        h = _layer_norm(x, block.norm2)
        h = _gelu(h @ block.mlp.fc1.weight.T + block.mlp.fc1.bias)
        x = x + h @ block.mlp.fc2.weight.T + block.mlp.fc2.bias
    x = _layer_norm(x, vit.last_norm)
    return x.transpose(1, 2).reshape(img.shape[0], -1, *grid)


def test_vit_matches_naive_reference():
    torch.manual_seed(0)
    vit = ViT((64, 48), patch_size=16, dim=32, depth=2, num_heads=4, mlp_dim=64).double().eval()
    torch.nn.init.normal_(vit.pos_embed)
    img = torch.randn(2, 3, 64, 48, dtype=torch.float64)
    got = vit(img)
    assert got.shape == (2, 32, 4, 3)
    torch.testing.assert_close(got, _vit_naive(vit, img, heads=4))


def test_patch_grid_is_hamer_16_by_12():
    assert patch_grid((256, 192), 16) == (16, 12)
    with torch.device("meta"):
        vit = ViT((256, 192), 16, 1280, depth=1, num_heads=16, mlp_dim=5120)
    assert tuple(vit.pos_embed.shape) == (1, 193, 1280)
    assert vit(torch.empty(1, 3, 256, 192, device="meta")).shape == (1, 1280, 16, 12)


def _decoder_naive(decoder, context, heads):
    x = decoder.to_token_embedding.bias + decoder.pos_embedding  # zero query token
    x = x.expand(context.shape[0], 1, -1)
    for self_attn, cross_attn, feed_forward in decoder.transformer.layers:
        h = _layer_norm(x, self_attn.norm)
        q, k, v = (h @ self_attn.fn.to_qkv.weight.T).chunk(3, dim=-1)
        out = self_attn.fn.to_out[0]
        x = x + _attention_naive(q, k, v, heads) @ out.weight.T + out.bias
        h = _layer_norm(x, cross_attn.norm)
        k, v = (context @ cross_attn.fn.to_kv.weight.T).chunk(2, dim=-1)
        q = h @ cross_attn.fn.to_q.weight.T
        out = cross_attn.fn.to_out[0]
        x = x + _attention_naive(q, k, v, heads) @ out.weight.T + out.bias
        h = _layer_norm(x, feed_forward.norm)
        first, second = feed_forward.fn.net[0], feed_forward.fn.net[3]
        x = x + _gelu(h @ first.weight.T + first.bias) @ second.weight.T + second.bias
    return x[:, 0]


def test_decoder_matches_naive_reference():
    torch.manual_seed(1)
    decoder = (
        TransformerDecoder(dim=24, depth=2, heads=3, dim_head=8, mlp_dim=40, context_dim=20)
        .double()
        .eval()
    )
    context = torch.randn(2, 12, 20, dtype=torch.float64)
    got = decoder(context)
    assert got.shape == (2, 24)
    torch.testing.assert_close(got, _decoder_naive(decoder, context, heads=3))


def test_decoder_dropout_only_in_training():
    decoder = TransformerDecoder(16, 1, 2, 8, 32, context_dim=16, dropout=0.5).double()
    context = torch.randn(3, 5, 16, dtype=torch.float64)
    decoder.eval()
    torch.testing.assert_close(decoder(context), decoder(context))
    decoder.train()
    assert not torch.allclose(decoder(context), decoder(context))
