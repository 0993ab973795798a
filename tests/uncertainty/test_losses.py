"""Losses against naive per-hand loops, torch.distributions and their expectations."""

import math

import pytest
import torch
from head_helpers import read_out
from torch.distributions import MultivariateNormal

from handuq.uncertainty.heads import HEAD_KINDS, make_head
from handuq.uncertainty.heads.diagonal import DiagonalGaussian
from handuq.uncertainty.heads.full import FullGaussian
from handuq.uncertainty.heads.ours import SharedLinearGaussian
from handuq.uncertainty.losses import (
    LAMBDA_MSE,
    LAMBDA_NLL,
    NUM_SAMPLES,
    UncertaintyLoss,
    diagonal_nll,
    exact_nll,
    full_nll,
    paper_nll,
    sample_mse_closed_form,
    sample_mse_mc,
)

F64 = torch.float64


def _data(gen, b=4, k=21, dtype=F64):
    d = 3 * k
    mean = 0.1 * torch.randn(b, k, 3, generator=gen, dtype=dtype)
    target = mean + 0.02 * torch.randn(b, k, 3, generator=gen, dtype=dtype)
    log_var = -7.0 + torch.randn(b, d, generator=gen, dtype=dtype)
    weight = torch.eye(d, dtype=dtype) + 0.2 * torch.randn(d, d, generator=gen, dtype=dtype)
    mask = (torch.rand(b, k, generator=gen) > 0.3).to(dtype)
    return mean, target, log_var, weight, mask


def _naive_diagonal_nll(mean, log_var, target, mask):
    b, k, _ = mean.shape
    out = []
    for i in range(b):
        total = 0.0
        for j in range(k):
            for c in range(3):
                lv = log_var[i, 3 * j + c].item()
                r = (target[i, j, c] - mean[i, j, c]).item()
                total += mask[i, j].item() * (r * r / (2 * math.exp(lv)) + lv / 2)
        out.append(total)
    return torch.tensor(out, dtype=F64)


def test_diagonal_nll_matches_a_naive_loop_with_masks():
    mean, target, log_var, _, mask = _data(torch.Generator().manual_seed(0), b=3, k=5)
    torch.testing.assert_close(
        diagonal_nll(mean, log_var, target, mask), _naive_diagonal_nll(mean, log_var, target, mask)
    )


def test_diagonal_nll_is_minus_log_prob_up_to_the_constant_without_mask():
    mean, target, log_var, _, _ = _data(torch.Generator().manual_seed(1))
    ref = MultivariateNormal(mean.reshape(4, 63), covariance_matrix=torch.diag_embed(log_var.exp()))
    expected = -ref.log_prob(target.reshape(4, 63)) - 0.5 * 63 * math.log(2 * math.pi)
    torch.testing.assert_close(diagonal_nll(mean, log_var, target), expected)


def test_full_nll_is_paper_eq4_and_masks_whole_hands():
    gen = torch.Generator().manual_seed(2)
    mean, target, _, _, mask = _data(gen)
    tril = torch.tril(0.1 * torch.randn(4, 63, 63, generator=gen, dtype=F64), -1)
    tril = tril + torch.diag_embed(
        torch.exp(3.0 + 0.2 * torch.randn(4, 63, generator=gen, dtype=F64))
    )
    precision = tril @ tril.mT
    ref = MultivariateNormal(mean.reshape(4, 63), precision_matrix=precision)
    eq4 = -ref.log_prob(target.reshape(4, 63)) - 0.5 * 63 * math.log(2 * math.pi)
    torch.testing.assert_close(full_nll(mean, tril, target), eq4)
    mask[0] = 1.0
    mask[1, 3] = 0.0
    weight = torch.tensor([1.0 if bool((mask[i] > 0).all()) else 0.0 for i in range(4)], dtype=F64)
    torch.testing.assert_close(full_nll(mean, tril, target, mask), weight * eq4)


@pytest.mark.parametrize("with_weight", [True, False])
def test_exact_nll_matches_torch(with_weight):
    mean, target, log_var, weight, _ = _data(torch.Generator().manual_seed(3))
    w = weight if with_weight else torch.eye(63, dtype=F64)
    dist = SharedLinearGaussian(mean, log_var, weight if with_weight else None)
    cov = torch.stack([w @ torch.diag(log_var[i].exp()) @ w.T for i in range(4)])
    ref = MultivariateNormal(mean.reshape(4, 63), covariance_matrix=cov)
    torch.testing.assert_close(exact_nll(dist, target), -ref.log_prob(target.reshape(4, 63)))


def test_paper_nll_of_ours_ignores_w():
    mean, target, log_var, weight, mask = _data(torch.Generator().manual_seed(4))
    a = paper_nll(SharedLinearGaussian(mean, log_var, weight), target, mask)
    b = paper_nll(SharedLinearGaussian(mean, log_var, 3.0 * weight), target, mask)
    torch.testing.assert_close(a, b)
    torch.testing.assert_close(a, diagonal_nll(mean, log_var, target, mask))


def test_sample_mse_mc_matches_a_naive_loop_over_the_same_draws():
    gen_seed = 5
    mean, target, log_var, weight, mask = _data(torch.Generator().manual_seed(6), b=2, k=4)
    dist = SharedLinearGaussian(mean, log_var, weight[:12, :12])
    got = sample_mse_mc(dist, target, mask, 3, torch.Generator().manual_seed(gen_seed))
    draws = dist.rsample((3,), generator=torch.Generator().manual_seed(gen_seed))
    expected = torch.zeros(2, dtype=F64)
    for i in range(2):
        for n in range(3):
            for j in range(4):
                err = ((target[i, j] - draws[n, i, j]) ** 2).sum()
                expected[i] += mask[i, j] * err / 3
    torch.testing.assert_close(got, expected)


def test_closed_form_mse_by_hand():
    mean, target, log_var, weight, _ = _data(torch.Generator().manual_seed(7), b=2)
    dist = SharedLinearGaussian(mean, log_var, weight)
    expected = torch.stack(
        [
            ((target[i] - mean[i]) ** 2).sum()
            + torch.trace(weight @ torch.diag(log_var[i].exp()) @ weight.T)
            for i in range(2)
        ]
    )
    torch.testing.assert_close(sample_mse_closed_form(dist, target), expected)


@pytest.mark.parametrize("with_weight", [True, False])
def test_mc_mse_converges_to_closed_form_in_value_and_gradient(with_weight):
    """Gradients of the N-sample MC MSE are unbiased: their mean is the closed form's."""
    gen = torch.Generator().manual_seed(8)
    mean, target, log_var, weight, mask = _data(gen, b=3, k=4)
    log_var = log_var + 4.0  # variances comparable to the squared error
    weight = weight[:12, :12]
    params = [t.clone().requires_grad_(True) for t in (mean, log_var, weight)]

    def dist():
        return SharedLinearGaussian(params[0], params[1], params[2] if with_weight else None)

    closed = sample_mse_closed_form(dist(), target, mask).sum()
    closed_grads = torch.autograd.grad(closed, params, allow_unused=True)
    n = 200_000
    mc = sample_mse_mc(dist(), target, mask, num_samples=n, generator=gen).sum()
    mc_grads = torch.autograd.grad(mc, params, allow_unused=True)
    torch.testing.assert_close(mc, closed, rtol=1e-2, atol=0)
    for name, a, b in zip(("mean", "log_var", "weight"), mc_grads, closed_grads, strict=True):
        if b is None:
            assert a is None
            continue
        scale = b.abs().max()
        assert (a - b).abs().max() <= 0.03 * scale, name


def test_shrinkage_gradient_of_the_trace_term_is_2wd():
    """With a perfect mean, d/dW of the closed-form MSE is sum_b 2 W D_b."""
    mean, _, log_var, weight, _ = _data(torch.Generator().manual_seed(9), b=3)
    w = weight.clone().requires_grad_(True)
    sample_mse_closed_form(SharedLinearGaussian(mean, log_var, w), mean).sum().backward()
    expected = sum(2 * weight @ torch.diag(log_var[i].exp()) for i in range(3))
    torch.testing.assert_close(w.grad, expected)


def test_uncertainty_loss_defaults_and_sum_reduction():
    loss_fn = UncertaintyLoss()
    assert (loss_fn.lambda_nll, loss_fn.lambda_mse) == (LAMBDA_NLL, LAMBDA_MSE) == (5e-4, 5e-4)
    assert (
        (loss_fn.mse, loss_fn.nll, loss_fn.num_samples)
        == ("mc", "paper", NUM_SAMPLES)
        == (
            "mc",
            "paper",
            25,
        )
    )
    mean, target, log_var, weight, mask = _data(torch.Generator().manual_seed(10))
    closed = UncertaintyLoss(mse="closed_form")
    batch = closed(SharedLinearGaussian(mean, log_var, weight), target, mask)
    per_hand = [
        closed(
            SharedLinearGaussian(mean[i : i + 1], log_var[i : i + 1], weight),
            target[i : i + 1],
            mask[i : i + 1],
        )
        for i in range(4)
    ]
    for key in ("nll", "mse", "loss"):
        torch.testing.assert_close(batch[key], sum(h[key] for h in per_hand))
    torch.testing.assert_close(batch["loss"], 5e-4 * batch["nll"] + 5e-4 * batch["mse"])


def test_uncertainty_loss_mc_draws_its_num_samples():
    mean, target, log_var, weight, _ = _data(torch.Generator().manual_seed(11))
    dist = SharedLinearGaussian(mean, log_var, weight)
    loss_fn = UncertaintyLoss(num_samples=5)
    got = loss_fn(dist, target, generator=torch.Generator().manual_seed(0))["mse"]
    expected = sample_mse_mc(
        dist, target, num_samples=5, generator=torch.Generator().manual_seed(0)
    )
    torch.testing.assert_close(got, expected.sum())


@pytest.mark.parametrize("num_samples", [0, -1, 2.5, True])
def test_uncertainty_loss_refuses_a_bad_num_samples(num_samples):
    with pytest.raises(ValueError, match="num_samples: expected a positive integer"):
        UncertaintyLoss(num_samples=num_samples)


def test_uncertainty_loss_kinds_without_mse_and_deterministic():
    mean, target, log_var, _, _ = _data(torch.Generator().manual_seed(12))
    out = UncertaintyLoss()(DiagonalGaussian(mean, log_var), target)
    assert out["mse"].item() == 0.0 and out["nll"].item() != 0.0
    zero = UncertaintyLoss()(None, target)
    assert all(v.item() == 0.0 and v.shape == () for v in zero.values())


def test_uncertainty_loss_rejects_bad_options_and_shapes():
    with pytest.raises(ValueError, match="mse"):
        UncertaintyLoss(mse="analytic")
    with pytest.raises(ValueError, match="nll"):
        UncertaintyLoss(nll="full")
    mean, target, log_var, _, _ = _data(torch.Generator().manual_seed(13))
    dist = DiagonalGaussian(mean, log_var)
    with pytest.raises(ValueError, match=r"target.*\(4, 21, 3\).*\(4, 20, 3\)"):
        UncertaintyLoss()(dist, target[:, :20])
    with pytest.raises(ValueError, match=r"joint_mask.*\(4, 21\).*\(4, 20\)"):
        UncertaintyLoss()(dist, target, torch.ones(4, 20))


def _extreme_head(kind, w_scale):
    torch.manual_seed(0)
    head = make_head(kind, 16)
    with torch.no_grad():
        for name in ("log_var", "precision_diag"):
            readout = getattr(head, name, None)
            if readout is not None:
                readout.weight.mul_(1e-3)
                readout.bias.copy_(torch.linspace(-30, 30, 63))
        if getattr(head, "weight", None) is not None:
            head.weight.mul_(w_scale)
    return head


@pytest.mark.parametrize("kind", HEAD_KINDS)
@pytest.mark.parametrize("w_scale", [1e-3, 1e3])
@pytest.mark.parametrize("autocast", [False, True])
@pytest.mark.parametrize(("mse", "nll"), [("mc", "paper"), ("closed_form", "exact")])
def test_no_nan_or_inf_for_extreme_log_var_and_weight(kind, w_scale, autocast, mse, nll):
    head = _extreme_head(kind, w_scale)
    features = torch.randn(3, 16)
    target = 0.1 * torch.randn(3, 21, 3)
    with torch.autocast("cpu", dtype=torch.bfloat16, enabled=autocast):
        mean, dist = read_out(head, features)
        out = UncertaintyLoss(mse=mse, nll=nll)(dist, target)
        total = (mean.float() - target).abs().sum() + out["loss"]
    assert all(torch.isfinite(v) for v in out.values())
    total.backward()
    for name, p in head.named_parameters():
        assert torch.isfinite(p.grad).all(), name


def test_paper_nll_dispatches_full_to_eq4():
    gen = torch.Generator().manual_seed(14)
    mean, target, _, _, mask = _data(gen)
    tril = torch.diag_embed(torch.exp(2.0 + torch.randn(4, 63, generator=gen, dtype=F64)))
    tril = tril + torch.tril(0.1 * torch.randn(4, 63, 63, generator=gen, dtype=F64), -1)
    torch.testing.assert_close(
        paper_nll(FullGaussian(mean, tril), target, mask), full_nll(mean, tril, target, mask)
    )


def test_exact_nll_of_an_unannotated_hand_is_zero_even_for_singular_w():
    mean, target, log_var, weight, _ = _data(torch.Generator().manual_seed(15), b=2)
    weight[0] = 0.0
    mask = torch.ones(2, 21, dtype=F64)
    mask[1, 0] = 0.0
    nll = exact_nll(SharedLinearGaussian(mean, log_var, weight), target, mask)
    assert torch.isposinf(nll[0]) and nll[1].item() == 0.0


def test_mc_sample_mse_shrinks_w_even_when_errors_are_correlated():
    """The documented shrinkage: training W by the MC sample MSE alone drives it toward 0.

    The errors here are perfectly correlated (every coordinate moves together), which a
    correlation-aware covariance should capture; W still decays, because the expected
    gradient 2 W D does not depend on the data.
    """
    gen = torch.Generator().manual_seed(16)
    b, k = 256, 2
    mean = torch.zeros(b, k, 3, dtype=F64)
    shared = torch.randn(b, 1, 1, generator=gen, dtype=F64)
    target = mean + shared.expand(b, k, 3)  # error fully correlated across coordinates
    log_var = torch.zeros(b, 3 * k, dtype=F64)
    w = torch.eye(3 * k, dtype=F64) + 0.1 * torch.randn(6, 6, generator=gen, dtype=F64)
    w.requires_grad_(True)
    start = w.detach().norm().item()
    optimiser = torch.optim.SGD([w], lr=0.05)
    for _ in range(100):
        optimiser.zero_grad()
        dist = SharedLinearGaussian(mean, log_var, w)
        (sample_mse_mc(dist, target, generator=gen).mean()).backward()
        optimiser.step()
    assert w.detach().norm().item() < 0.01 * start


def test_the_release_nll_of_each_release_head_against_its_definition():
    """``nll="release"``: Diagonal and ours (latent, W ignored) are the naive loop with 1e-6 m^2
    added to each variance of the squared error; Full is twice Eq. 4 (from torch's
    log-density) with weight 1 only for hands whose confidences sum to 21 (a fractional one
    drops the hand, where the paper's form would weight it by its minimum). Catches the floor
    dropped or applied to the log part, the factor of 2, and the whole-hand weight."""
    gen = torch.Generator().manual_seed(11)
    mean, target, log_var, weight, _ = _data(gen)
    mask = torch.ones(4, 21, dtype=F64)
    mask[1, 3] = 0.5  # fractional: dropped by the release, 0.5 by the paper's form
    mask[2, 7] = 0.0
    floor = 1e-6
    expected = _naive_diagonal_nll(mean, torch.log(log_var.exp() + floor), target, mask)
    expected += 0.5 * (
        mask.repeat_interleave(3, dim=1) * (log_var - (log_var.exp() + floor).log())
    ).sum(-1)
    loss = UncertaintyLoss(nll="release", lambda_mse=0.0)
    for dist in (DiagonalGaussian(mean, log_var), SharedLinearGaussian(mean, log_var, weight)):
        torch.testing.assert_close(loss(dist, target, mask)["nll"], expected.sum())
    tril = torch.tril(0.1 * torch.randn(4, 63, 63, generator=gen, dtype=F64), -1)
    tril = tril + torch.diag_embed(
        torch.exp(3.0 + 0.2 * torch.randn(4, 63, generator=gen, dtype=F64))
    )
    ref = MultivariateNormal(mean.reshape(4, 63), precision_matrix=tril @ tril.mT)
    twice_eq4 = 2 * (-ref.log_prob(target.reshape(4, 63)) - 0.5 * 63 * math.log(2 * math.pi))
    whole = torch.tensor([1.0, 0.0, 0.0, 1.0], dtype=F64)
    full = FullGaussian(mean, tril)
    torch.testing.assert_close(full.release_nll(target, mask), whole * twice_eq4)
    torch.testing.assert_close(loss(full, target, mask)["nll"], (whole * twice_eq4).sum())
    paper = UncertaintyLoss(nll="paper")(full, target, mask)["nll"]  # Eq. 4 x min confidence
    minimum = torch.tensor([1.0, 0.5, 0.0, 1.0], dtype=F64)
    torch.testing.assert_close(paper, (minimum * 0.5 * twice_eq4).sum())


def test_the_release_nll_refuses_a_head_the_release_has_not():
    """``nll="release"`` with a parameterisation beyond the paper is a one-line ValueError, not
    a silent stand-in (the config refuses it earlier, naming the release's heads)."""
    head = make_head("low_rank", 16)
    mean, target, *_ = _data(torch.Generator().manual_seed(12))
    _, dist = head(torch.randn(4, 16, dtype=torch.float32), None)
    with pytest.raises(ValueError, match="the paper's release has no such head"):
        UncertaintyLoss(nll="release")(dist, target.float())


def test_energy_score_is_proper_lowest_at_the_true_spread():
    """Targets drawn from N(mu, s^2 I): the mean energy score is lowest for the prediction
    with the true s (the score is proper), and it is the loss nll='energy' sums."""
    gen = torch.Generator().manual_seed(30)
    mean = torch.zeros(400, 21, 3, dtype=F64)
    target = 0.004 * torch.randn(400, 21, 3, generator=gen, dtype=F64)
    scores = {}
    for factor in (0.5, 1.0, 2.0):
        log_var = torch.full((400, 63), 2 * math.log(0.004 * factor), dtype=F64)
        dist = DiagonalGaussian(mean, log_var)
        scores[factor] = dist.energy_score(target, None, 16, torch.Generator().manual_seed(1))
    assert scores[1.0].mean() < scores[0.5].mean() and scores[1.0].mean() < scores[2.0].mean()
    loss = UncertaintyLoss(nll="energy", num_samples=16, lambda_nll=1.0)
    dist = DiagonalGaussian(mean, torch.full((400, 63), 2 * math.log(0.004), dtype=F64))
    out = loss(dist, target, generator=torch.Generator().manual_seed(1))
    torch.testing.assert_close(out["nll"], scores[1.0].sum())
    mask = torch.ones(400, 21, dtype=F64)
    mask[0, 3] = 0.0  # a hand with an unannotated joint does not count
    masked = dist.energy_score(target, mask, 16, torch.Generator().manual_seed(1))
    assert masked[0] == 0 and torch.equal(masked[1:], scores[1.0][1:])
    with pytest.raises(ValueError, match="2 draws"):
        dist.energy_score(target, None, 1)
