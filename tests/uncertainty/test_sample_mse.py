"""The fused MC sample MSE against the squared error of the draws themselves, same draws."""

import pytest
import torch

from handuq.uncertainty.heads.ours import SharedLinearGaussian
from handuq.uncertainty.losses import _sample_mse_of_draws, sample_mse_mc
from handuq.uncertainty.sample_mse import _use_gram, shared_linear_sample_mse

F64 = torch.float64

# (name, joints K, hands B, samples N, with W, with mask): every path of the fused function
PATHS = [
    ("identity", 4, 5, 3, False, False),
    ("identity masked", 4, 5, 3, False, True),
    ("gram", 4, 8, 4, True, False),
    ("draws (masked)", 4, 8, 4, True, True),
    ("draws (2 d >= N B)", 4, 4, 2, True, False),
]


def _inputs(k, b, with_weight, with_mask, dtype=F64, seed=0):
    gen = torch.Generator().manual_seed(seed)
    d = 3 * k
    mean = 0.1 * torch.randn(b, k, 3, generator=gen, dtype=dtype)
    target = mean + 0.05 * torch.randn(b, k, 3, generator=gen, dtype=dtype)
    log_var = -5.0 + torch.randn(b, d, generator=gen, dtype=dtype)
    weight = torch.eye(d, dtype=dtype) + 0.3 * torch.randn(d, d, generator=gen, dtype=dtype)
    mask = torch.rand(b, k, generator=gen, dtype=dtype) if with_mask else None
    params = [mean.requires_grad_(), log_var.requires_grad_()]
    if with_weight:
        params.append(weight.requires_grad_())
    dist = SharedLinearGaussian(mean, log_var, weight if with_weight else None)
    return dist, target, mask, params


@pytest.mark.parametrize(("name", "k", "b", "n", "with_weight", "with_mask"), PATHS)
def test_fused_matches_the_draws_in_value_and_gradient(name, k, b, n, with_weight, with_mask):
    dist, target, mask, params = _inputs(k, b, with_weight, with_mask)
    expects_gram = name == "gram"
    assert _use_gram(3 * k, n * b, None if mask is None else mask) == expects_gram
    fused = sample_mse_mc(dist, target, mask, n, torch.Generator().manual_seed(1))
    full_mask = torch.ones(b, k, dtype=F64) if mask is None else mask
    direct = _sample_mse_of_draws(dist, target, full_mask, n, torch.Generator().manual_seed(1))
    torch.testing.assert_close(fused, direct, rtol=1e-12, atol=1e-15)
    upstream = torch.randn(b, generator=torch.Generator().manual_seed(2), dtype=F64)
    for reduce in (torch.sum, lambda loss: (upstream * loss).sum()):  # one a; a per hand
        fused_grads = torch.autograd.grad(reduce(fused), params, retain_graph=True)
        direct_grads = torch.autograd.grad(reduce(direct), params, retain_graph=True)
        for got, expected in zip(fused_grads, direct_grads, strict=True):
            torch.testing.assert_close(got, expected, rtol=1e-10, atol=1e-14)


@pytest.mark.parametrize(("name", "k", "b", "n", "with_weight", "with_mask"), PATHS)
def test_gradcheck(name, k, b, n, with_weight, with_mask):
    dist, target, mask, _ = _inputs(k, b, with_weight, with_mask)
    residual = (target - dist.mean.detach()).reshape(b, 3 * k).requires_grad_()
    log_var = dist.log_var.detach().requires_grad_()
    weight = None if dist.weight is None else dist.weight.detach().requires_grad_()
    coord_mask = None if mask is None else mask.repeat_interleave(3, dim=-1)

    def loss(residual, log_var, weight):  # the same draws on every call
        generator = torch.Generator().manual_seed(3)
        return shared_linear_sample_mse(residual, log_var, weight, n, coord_mask, generator)

    assert torch.autograd.gradcheck(loss, (residual, log_var, weight))


@pytest.mark.parametrize("with_mask", [False, True])
def test_float32_agrees_with_float64_at_the_benchmark_shape(with_mask):
    """B 64, 21 joints, N 25 (the paper's default): float32 value and gradients to 1e-4."""
    dist, target, mask, _ = _inputs(21, 64, True, with_mask)
    leaves = [
        (target - dist.mean.detach()).reshape(64, 63),
        dist.log_var.detach(),
        dist.weight.detach(),
    ]
    leaves64 = [t.clone().requires_grad_() for t in leaves]
    leaves32 = [t.float().requires_grad_() for t in leaves]
    eps = torch.randn(25, 64, 63, generator=torch.Generator().manual_seed(4))
    coord_mask = torch.ones(64, 63, dtype=F64) if mask is None else mask.repeat_interleave(3, -1)
    residual, log_var, weight = leaves64
    draws = (eps.double() * torch.exp(0.5 * log_var)) @ weight.mT  # (N, B, d): W z_n
    expected = (coord_mask * (residual - draws).square()).sum(-1).mean(0)
    mask32 = None if mask is None else coord_mask.float()
    got = shared_linear_sample_mse(*leaves32, 25, mask32, torch.Generator().manual_seed(4))
    torch.testing.assert_close(got.double(), expected.detach(), rtol=1e-5, atol=0)
    got.sum().backward()
    expected.sum().backward()
    for a, b in zip(leaves32, leaves64, strict=True):
        torch.testing.assert_close(
            a.grad.double(), b.grad, rtol=1e-4, atol=1e-4 * b.grad.abs().max()
        )


def test_global_seed_gives_the_draws_rsample_takes():
    """Without a generator, ``torch.manual_seed`` fixes the same draws for both paths."""
    dist, target, _, _ = _inputs(4, 8, True, False)
    torch.manual_seed(5)
    fused = sample_mse_mc(dist, target, num_samples=4)
    torch.manual_seed(5)
    direct = _sample_mse_of_draws(dist, target, torch.ones(8, 4, dtype=F64), 4, None)
    torch.testing.assert_close(fused, direct, rtol=1e-12, atol=1e-15)


def test_double_backward_raises_instead_of_dropping_the_second_order_terms():
    dist, target, _, params = _inputs(4, 8, True, False)
    loss = sample_mse_mc(dist, target, generator=torch.Generator().manual_seed(1)).sum()
    with pytest.raises(RuntimeError, match="double backward"):
        torch.autograd.grad(loss, params, create_graph=True)
