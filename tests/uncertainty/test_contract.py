"""Every registered head keeps the family's contract, whatever its parameterisation.

Parametrised from the registry, so a new head module is tested here without an edit: its
distribution's density is the Gaussian of its own covariance (``torch.distributions``, float64),
its derived statistics are that covariance's, its draws have that covariance, and its export,
``detach_mean``, ``linear_map``, dtype casts and losses agree. The covariances themselves are
checked against independent per-kind references in ``tests/uncertainty/test_distributions.py``.
"""

import pytest
import torch
from head_helpers import read_out
from torch.distributions import MultivariateNormal

from handuq.uncertainty.gaussian import JointGaussian
from handuq.uncertainty.heads import HEAD_KINDS, HEADS, make_head

F64 = torch.float64
UNCERTAIN = [kind for kind in HEAD_KINDS if HEADS[kind].predicts_uncertainty]
BATCH, FEATURES = 3, 8


def _distribution(kind: str, seed: int = 0) -> JointGaussian:
    """A float64 head of ``kind`` with every readout moved off its initialisation (so that
    zero-initialised links and off-diagonals act), read out on random features."""
    gen = torch.Generator().manual_seed(seed)
    head = make_head(kind, FEATURES).double()
    with torch.no_grad():
        for name, parameter in head.named_parameters():
            parameter.copy_(0.02 * torch.randn(parameter.shape, generator=gen, dtype=F64))
            if name.endswith("bias") and "log" in name:
                parameter.add_(-6.0)  # variances of a few mm^2
    features = torch.randn(BATCH, FEATURES, generator=gen, dtype=F64)
    _, dist = read_out(head, features)
    return dist


def _residual(dist: JointGaussian, seed: int = 1) -> torch.Tensor:
    gen = torch.Generator().manual_seed(seed)
    return dist.mean + 0.005 * torch.randn(dist.mean.shape, generator=gen, dtype=F64)


def test_the_registry_has_heads_with_uncertainty():
    assert "kinematic_tree" in UNCERTAIN and "deterministic" not in UNCERTAIN


@pytest.mark.parametrize("kind", UNCERTAIN)
def test_density_and_statistics_are_those_of_its_covariance(kind):
    dist = _distribution(kind)
    cov = dist.covariance
    assert cov.dtype == F64 and cov.shape == (BATCH, 63, 63)
    torch.testing.assert_close(cov, cov.mT)
    assert (torch.linalg.eigvalsh(cov) > 0).all()
    y = _residual(dist)
    reference = MultivariateNormal(dist.flat_mean, covariance_matrix=cov)
    torch.testing.assert_close(dist.log_prob(y), reference.log_prob(y.reshape(BATCH, 63)))
    torch.testing.assert_close(dist.to_torch().log_prob(y.reshape(BATCH, 63)), dist.log_prob(y))
    torch.testing.assert_close(dist.variance, torch.diagonal(cov, dim1=-2, dim2=-1))
    blocks = torch.stack([cov[:, 3 * j : 3 * j + 3, 3 * j : 3 * j + 3] for j in range(21)], 1)
    torch.testing.assert_close(dist.joint_covariance, blocks)
    torch.testing.assert_close(dist.uncertainty, torch.diagonal(blocks, dim1=-2, dim2=-1).sum(-1))
    torch.testing.assert_close(dist.exact_nll(y), -dist.log_prob(y))
    assert torch.isfinite(dist.paper_nll(y)).all()


@pytest.mark.parametrize("kind", UNCERTAIN)
def test_draws_have_its_covariance(kind):
    dist = _distribution(kind, seed=2)
    n = 20_000
    draws = dist.rsample((n,), generator=torch.Generator().manual_seed(5)).reshape(n, BATCH, 63)
    again = dist.rsample((n,), generator=torch.Generator().manual_seed(5)).reshape(n, BATCH, 63)
    torch.testing.assert_close(draws, again)
    centred = draws - draws.mean(0)
    empirical = torch.einsum("nbi,nbj->bij", centred, centred) / (n - 1)
    cov = dist.covariance
    var = torch.diagonal(cov, dim1=-2, dim2=-1)
    # the standard error of a sample covariance entry: sqrt((S_ii S_jj + S_ij^2) / n)
    stderr = torch.sqrt((var.unsqueeze(-1) * var.unsqueeze(-2) + cov.square()) / n)
    assert ((empirical - cov).abs() <= 5 * stderr).all()
    assert ((draws.mean(0) - dist.flat_mean).abs() <= 5 * torch.sqrt(var / n)).all()


@pytest.mark.parametrize("kind", UNCERTAIN)
def test_export_linear_map_and_casts_agree(kind):
    dist = _distribution(kind, seed=3)
    joint_cov, uncertainty, cov = dist.export_terms(full_covariance=True)
    torch.testing.assert_close(cov, dist.covariance)
    torch.testing.assert_close(joint_cov, dist.joint_covariance)
    torch.testing.assert_close(uncertainty, dist.uncertainty)
    assert len(dist.export_terms(full_covariance=False)) == 2
    matrix = torch.randn(5, 63, generator=torch.Generator().manual_seed(0), dtype=F64)
    mean, mapped = dist.linear_map(matrix)
    torch.testing.assert_close(mean, dist.flat_mean @ matrix.T)
    torch.testing.assert_close(mapped, matrix @ dist.covariance @ matrix.T)
    narrow = dist.to(torch.float32)
    assert type(narrow) is type(dist) and narrow.dtype == torch.float32
    torch.testing.assert_close(narrow.to(F64).covariance, dist.covariance, rtol=1e-3, atol=1e-9)


@pytest.mark.parametrize("kind", UNCERTAIN)
def test_detach_mean_stops_only_the_mean_gradient(kind):
    dist = _distribution(kind, seed=4)
    params = [None if p is None else p.detach().clone().requires_grad_(True)
              for p in dist._parameters()]  # fmt: skip
    rebuilt = type(dist)(*params, **dist._options()).detach_mean()
    rebuilt.log_prob(params[0].detach() + 0.001).sum().backward()
    assert params[0].grad is None
    assert all(p.grad is not None and p.grad.abs().sum() > 0 for p in params[1:] if p is not None)
