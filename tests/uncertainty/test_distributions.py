"""Distributions against independent float64 references (torch.distributions, naive loops)."""

import math

import pytest
import torch
from head_helpers import read_out
from hypothesis import given, settings
from hypothesis import strategies as st
from torch.distributions import MultivariateNormal

from handuq.topology import JOINT_PARENTS
from handuq.uncertainty.gaussian import JointGaussian
from handuq.uncertainty.heads import HEAD_KINDS, HEADS, make_head
from handuq.uncertainty.heads.diagonal import DiagonalGaussian
from handuq.uncertainty.heads.full import FullGaussian
from handuq.uncertainty.heads.kinematic_tree import KinematicTreeGaussian, tree_levels
from handuq.uncertainty.heads.low_rank import LowRankGaussian
from handuq.uncertainty.heads.mano_tangent import ManoTangentGaussian
from handuq.uncertainty.heads.ours import SharedLinearGaussian

F64 = torch.float64


def _random_tril(gen, b, d, dtype=F64):
    """A well-conditioned precision Cholesky factor: positive diagonal, small off-diagonal."""
    tril = 0.3 * torch.randn(b, d, d, generator=gen, dtype=dtype) / math.sqrt(d)
    tril = torch.tril(tril, diagonal=-1)
    diag = torch.exp(0.3 * torch.randn(b, d, generator=gen, dtype=dtype)) * 10.0
    return tril + torch.diag_embed(diag)


def _make(kind, b, k, gen, dtype=F64):
    """A distribution of ``kind`` and its reference covariance built by a per-hand loop."""
    d = 3 * k
    mean = 0.1 * torch.randn(b, k, 3, generator=gen, dtype=dtype)
    log_var = -4.0 + torch.randn(b, d, generator=gen, dtype=dtype)
    if kind == "diagonal":
        dist = DiagonalGaussian(mean, log_var)
        cov = torch.stack([torch.diag(log_var[i].exp()) for i in range(b)])
    elif kind == "full":
        tril = _random_tril(gen, b, d, dtype)
        dist = FullGaussian(mean, tril)
        cov = torch.stack([torch.linalg.inv(tril[i] @ tril[i].T) for i in range(b)])
    elif kind == "ours":
        weight = torch.randn(d, d, generator=gen, dtype=dtype) / math.sqrt(d) + torch.eye(d)
        dist = SharedLinearGaussian(mean, log_var, weight)
        cov = torch.stack([weight @ torch.diag(log_var[i].exp()) @ weight.T for i in range(b)])
    elif kind == "ours_wo_linear":
        dist = SharedLinearGaussian(mean, log_var, None)
        cov = torch.stack([torch.diag(log_var[i].exp()) for i in range(b)])
    elif kind == "kinematic_tree":
        parents = _parents(k)
        noise = torch.tril(_random_tril(gen, b * k, 3, dtype).reshape(b, k, 3, 3))
        link = 0.8 * torch.randn(b, k, 3, 3, generator=gen, dtype=dtype)
        dist = KinematicTreeGaussian(mean, noise, link, parents)
        cov = torch.stack([_tree_covariance_loop(noise[i], link[i], parents) for i in range(b)])
    elif kind in ("low_rank", "low_rank_wide"):  # wide: more columns than coordinates
        rank = 3 if kind == "low_rank" else d + 5
        factor = torch.randn(b, d, rank, generator=gen, dtype=dtype)
        dist = LowRankGaussian(mean, log_var, factor)
        cov = torch.stack(
            [
                torch.diag(log_var[i].exp().sqrt())
                @ (factor[i] @ factor[i].T + torch.eye(d))
                @ torch.diag(log_var[i].exp().sqrt())
                for i in range(b)
            ]
        )
    else:
        raise AssertionError(kind)
    return dist, cov


def _parents(k):
    """The hand's tree for 21 joints, else a small binary tree (parents before children)."""
    return JOINT_PARENTS if k == 21 else tuple([-1] + [(j - 1) // 2 for j in range(1, k)])


def _tree_covariance_loop(noise, link, parents):
    """Covariance of ``r = r_root + s``, ``s_j = A_j s_p + e_j`` (``s_root = 0``, ``A_j``
    acting below the root's children), propagated joint by joint (no factor)."""
    k = len(parents)
    relative = torch.zeros(3 * k, 3 * k, dtype=noise.dtype)  # Cov(s)
    roots = []
    for j, p in enumerate(parents):
        roots.append(j if p < 0 else roots[p])
        if p < 0:
            continue
        e_cov = torch.linalg.inv(noise[j].T @ noise[j])
        rows, prow = slice(3 * j, 3 * j + 3), slice(3 * p, 3 * p + 3)
        a = link[j] if parents[p] >= 0 else torch.zeros(3, 3, dtype=noise.dtype)
        # Cov(s_j, s_i) = A_j Cov(s_p, s_i) for every earlier joint i (e_j independent of them)
        relative[rows, : 3 * j] = a @ relative[prow, : 3 * j]
        relative[: 3 * j, rows] = relative[rows, : 3 * j].T
        relative[rows, rows] = a @ relative[prow, prow] @ a.T + e_cov
    cov = relative.clone()
    for i in range(k):
        for j in range(k):
            if roots[i] == roots[j]:  # both carry the same root's translation
                root = roots[i]
                cov[3 * i : 3 * i + 3, 3 * j : 3 * j + 3] += torch.linalg.inv(
                    noise[root].T @ noise[root]
                )
    return cov


# the kinds with an independent reference in _make: every distribution class of the registry
KINDS = ("diagonal", "full", "ours", "ours_wo_linear", "kinematic_tree", "low_rank",
         "low_rank_wide")  # fmt: skip


def test_every_registered_distribution_has_an_independent_reference():
    """A head whose Gaussian is a new class needs its reference here (its contract is checked
    for every registered head in ``tests/uncertainty/test_contract.py``)."""
    gen = torch.Generator().manual_seed(0)
    referenced = {type(_make(kind, 1, 21, gen)[0]) for kind in KINDS}
    referenced.add(ManoTangentGaussian)  # its reference: tests/uncertainty/test_mano_tangent.py
    for kind in HEAD_KINDS:
        if HEADS[kind].predicts_uncertainty:
            _, dist = read_out(make_head(kind, 4), torch.randn(1, 4))
            assert type(dist) in referenced, kind


@pytest.mark.parametrize("kind", KINDS)
@pytest.mark.parametrize("batch", [1, 3, 6])
@pytest.mark.parametrize("num_joints", [21, 4])
def test_matches_torch_multivariate_normal_float64(kind, batch, num_joints):
    gen = torch.Generator().manual_seed(batch * 100 + num_joints)
    dist, cov_ref = _make(kind, batch, num_joints, gen)
    d = 3 * num_joints
    reference = MultivariateNormal(dist.mean.reshape(batch, d), covariance_matrix=cov_ref)
    y = dist.mean + 0.05 * torch.randn(batch, num_joints, 3, generator=gen, dtype=F64)

    torch.testing.assert_close(dist.log_prob(y), reference.log_prob(y.reshape(batch, d)))
    torch.testing.assert_close(dist.covariance, cov_ref)
    torch.testing.assert_close(dist.variance, torch.diagonal(cov_ref, dim1=-2, dim2=-1))
    blocks = torch.empty(batch, num_joints, 3, 3, dtype=F64)
    for i in range(batch):
        for j in range(num_joints):
            blocks[i, j] = cov_ref[i, 3 * j : 3 * j + 3, 3 * j : 3 * j + 3]
    torch.testing.assert_close(dist.joint_covariance, blocks)
    torch.testing.assert_close(dist.uncertainty, torch.diagonal(blocks, dim1=-2, dim2=-1).sum(-1))
    as_torch = dist.to_torch()
    torch.testing.assert_close(as_torch.log_prob(y.reshape(batch, d)), dist.log_prob(y))
    torch.testing.assert_close(as_torch.covariance_matrix, cov_ref)


def test_diagonal_log_prob_by_hand():
    mean = torch.zeros(1, 1, 3, dtype=F64)
    log_var = torch.log(torch.tensor([[1.0, 4.0, 0.25]], dtype=F64))
    y = torch.tensor([[[1.0, 2.0, 0.5]]], dtype=F64)
    # each coordinate is one standard deviation away: -1/2 (3 + log(1*4*0.25) + 3 log 2 pi)
    expected = -0.5 * (3.0 + 0.0 + 3.0 * math.log(2 * math.pi))
    assert DiagonalGaussian(mean, log_var).log_prob(y).item() == pytest.approx(expected)


@pytest.mark.parametrize("kind", KINDS)
def test_rsample_shape_generator_and_reparameterisation(kind):
    gen = torch.Generator().manual_seed(3)
    dist, _ = _make(kind, 2, 21, gen)
    a = dist.rsample((4, 5), generator=torch.Generator().manual_seed(1))
    b = dist.rsample((4, 5), generator=torch.Generator().manual_seed(1))
    assert a.shape == (4, 5, 2, 21, 3)
    torch.testing.assert_close(a, b)
    assert dist.rsample().shape == (2, 21, 3)

    mean = torch.zeros(2, 21, 3, requires_grad=True)
    log_var = torch.zeros(2, 63, requires_grad=True)
    weight = torch.eye(63, requires_grad=True)
    SharedLinearGaussian(mean, log_var, weight).rsample((3,)).square().sum().backward()
    for p in (mean, log_var, weight):
        assert p.grad is not None and p.grad.abs().sum() > 0


def test_shared_linear_singular_weight_gives_minus_inf_log_prob():
    gen = torch.Generator().manual_seed(0)
    weight = torch.randn(63, 63, generator=gen, dtype=F64)
    weight[5] = 0.0  # rank 62: the covariance has no density on R^63
    dist = SharedLinearGaussian(
        torch.zeros(2, 21, 3, dtype=F64), torch.zeros(2, 63, dtype=F64), weight
    )
    log_prob = dist.log_prob(torch.full((2, 21, 3), 0.1, dtype=F64))
    assert torch.isneginf(log_prob).all()
    assert torch.isfinite(dist.covariance).all() and torch.isfinite(dist.uncertainty).all()
    assert torch.isfinite(dist.rsample((2,))).all()


def test_shared_linear_ill_conditioned_but_regular_weight_is_exact():
    d = 9
    weight = torch.diag(torch.logspace(-3, 3, d, dtype=F64))  # condition number 1e6
    mean, log_var = torch.zeros(1, 3, 3, dtype=F64), torch.zeros(1, d, dtype=F64)
    y = torch.full((1, 3, 3), 0.01, dtype=F64)
    dist = SharedLinearGaussian(mean, log_var, weight)
    ref = MultivariateNormal(torch.zeros(1, d, dtype=F64), covariance_matrix=weight @ weight.T)
    torch.testing.assert_close(dist.log_prob(y), ref.log_prob(y.reshape(1, d)))


def test_weight_none_equals_diagonal():
    gen = torch.Generator().manual_seed(2)
    mean = torch.randn(3, 21, 3, generator=gen, dtype=F64)
    log_var = torch.randn(3, 63, generator=gen, dtype=F64)
    y = torch.randn(3, 21, 3, generator=gen, dtype=F64)
    ours = SharedLinearGaussian(mean, log_var, None)
    diag = DiagonalGaussian(mean, log_var)
    torch.testing.assert_close(ours.log_prob(y), diag.log_prob(y))
    torch.testing.assert_close(ours.covariance, diag.covariance)
    torch.testing.assert_close(ours.joint_covariance, diag.joint_covariance)


@pytest.mark.parametrize("dtype", [torch.bfloat16, torch.float16])
def test_low_precision_parameters_are_promoted(dtype):
    dist = SharedLinearGaussian(
        torch.zeros(2, 21, 3, dtype=dtype),
        torch.zeros(2, 63, dtype=dtype),
        torch.eye(63, dtype=dtype),
    )
    assert dist.dtype == torch.float32 and dist.weight.dtype == torch.float32
    assert dist.log_prob(torch.zeros(2, 21, 3, dtype=dtype)).dtype == torch.float32


def test_extreme_log_var_float32_stays_finite():
    log_var = torch.linspace(-30, 30, 63).repeat(2, 1)
    mean = torch.zeros(2, 21, 3)
    y = torch.full((2, 21, 3), 0.01)
    for dist in (
        DiagonalGaussian(mean, log_var),
        SharedLinearGaussian(mean, log_var, torch.eye(63) * 10.0),
        SharedLinearGaussian(mean, log_var, None),
    ):
        assert torch.isfinite(dist.log_prob(y)).all()
        assert torch.isfinite(dist.covariance).all()
        assert torch.isfinite(dist.rsample((3,))).all()


def test_full_gaussian_reads_only_the_lower_triangle():
    gen = torch.Generator().manual_seed(4)
    tril = _random_tril(gen, 2, 9)
    noisy = tril + torch.triu(torch.randn(2, 9, 9, generator=gen, dtype=F64), diagonal=1)
    a = FullGaussian(torch.zeros(2, 3, 3, dtype=F64), tril)
    b = FullGaussian(torch.zeros(2, 3, 3, dtype=F64), noisy)
    torch.testing.assert_close(a.covariance, b.covariance)


def _zeros(*shape):
    return torch.zeros(*shape)


def _diag(mean_shape, log_var_shape):
    return DiagonalGaussian(_zeros(*mean_shape), _zeros(*log_var_shape))


@pytest.mark.parametrize(
    ("build", "name", "expected", "got"),
    [
        (lambda: _diag((2, 21, 2), (2, 42)), "mean", "(B, K, 3)", "(2, 21, 2)"),
        (lambda: _diag((2, 21, 3), (2, 62)), "log_var", "(2, 63)", "(2, 62)"),
        (lambda: _diag((2, 21, 3), (3, 63)), "log_var", "(2, 63)", "(3, 63)"),
        (
            lambda: FullGaussian(_zeros(2, 21, 3), _zeros(2, 63, 62)),
            "precision_tril", "(2, 63, 63)", "(2, 63, 62)",
        ),
        (
            lambda: SharedLinearGaussian(_zeros(2, 21, 3), _zeros(2, 63), _zeros(62, 63)),
            "weight", "(63, 63)", "(62, 63)",
        ),
        (
            lambda: _diag((2, 21, 3), (2, 63)).log_prob(_zeros(2, 20, 3)),
            "value", "(2, 21, 3)", "(2, 20, 3)",
        ),
    ],
)  # fmt: skip
def test_wrong_shapes_raise_value_error_naming_both_shapes(build, name, expected, got):
    with pytest.raises(ValueError) as info:
        build()
    message = str(info.value)
    assert name in message and expected in message and got in message


def _is_symmetric_psd(matrix: torch.Tensor) -> bool:
    symmetric = torch.allclose(matrix, matrix.mT, rtol=1e-10, atol=1e-12)
    eig = torch.linalg.eigvalsh(matrix)
    scale = eig.abs().amax(-1, keepdim=True).clamp_min(1e-300)
    return symmetric and bool((eig >= -1e-9 * scale).all())


@settings(max_examples=40, deadline=None)
@given(
    kind=st.sampled_from(KINDS),
    seed=st.integers(0, 2**31 - 1),
    num_joints=st.integers(1, 6),
    batch=st.integers(1, 3),
    log_var_shift=st.floats(-12.0, 4.0),
    weight_scale=st.floats(1e-3, 1e3),
)
def test_property_covariances_are_symmetric_psd(
    kind, seed, num_joints, batch, log_var_shift, weight_scale
):
    gen = torch.Generator().manual_seed(seed)
    d = 3 * num_joints
    mean = torch.randn(batch, num_joints, 3, generator=gen, dtype=F64)
    log_var = log_var_shift + torch.randn(batch, d, generator=gen, dtype=F64)
    if kind == "full":
        dist: JointGaussian = FullGaussian(mean, _random_tril(gen, batch, d))
    elif kind == "diagonal":
        dist = DiagonalGaussian(mean, log_var)
    elif kind == "kinematic_tree":  # any links, noise scaled like the log-variances
        noise = math.exp(-0.5 * log_var_shift) * _random_tril(gen, batch * num_joints, 3)
        link = weight_scale**0.5 * torch.randn(batch, num_joints, 3, 3, generator=gen, dtype=F64)
        dist = KinematicTreeGaussian(
            mean, noise.reshape(batch, num_joints, 3, 3), link, _parents(num_joints)
        )
    elif kind in ("low_rank", "low_rank_wide"):
        rank = 2 if kind == "low_rank" else d + 2
        factor = weight_scale * torch.randn(batch, d, rank, generator=gen, dtype=F64)
        dist = LowRankGaussian(mean, log_var, factor)
    else:
        # any W, including rank-deficient ones: the covariance must still be PSD
        weight = weight_scale * torch.randn(d, d, generator=gen, dtype=F64)
        if seed % 3 == 0:
            weight[0] = 0.0
        dist = SharedLinearGaussian(mean, log_var, weight if kind == "ours" else None)
    assert _is_symmetric_psd(dist.covariance)
    assert _is_symmetric_psd(dist.joint_covariance)
    assert (dist.uncertainty >= 0).all()
    torch.testing.assert_close(
        dist.uncertainty.sum(-1), torch.diagonal(dist.covariance, dim1=-2, dim2=-1).sum(-1)
    )


@pytest.mark.parametrize("kind", KINDS)
def test_log_prob_gradcheck(kind):
    gen = torch.Generator().manual_seed(21)
    k = 4 if kind == "kinematic_tree" else 2  # joint 3 sits below the root's children: linked
    dist, _ = _make(kind, 2, k, gen)
    y = dist.mean + 0.05 * torch.randn(2, k, 3, generator=gen, dtype=F64)
    given = dist._parameters()

    def fn(*params):
        it = iter(params)
        args = [None if p is None else next(it) for p in given]
        return type(dist)(*args, **dist._options()).log_prob(y)

    inputs = tuple(p.detach().clone().requires_grad_(True) for p in given if p is not None)
    assert torch.autograd.gradcheck(fn, inputs)


def test_kinematic_tree_precision_is_sparse_on_the_tree_and_draws_solve_the_factor():
    gen = torch.Generator().manual_seed(5)
    dist, _ = _make("kinematic_tree", 2, 21, gen)
    precision = torch.linalg.inv(dist.covariance).reshape(2, 21, 3, 21, 3)
    edges = {(j, p) for j, p in enumerate(JOINT_PARENTS) if p >= 0}
    for a in range(21):
        for b in range(21):
            block = precision[:, a, :, b, :]
            linked = (a, b) in edges or (b, a) in edges or 0 in (a, b)  # 0: the wrist, the root
            if a != b and not linked:
                assert block.abs().max() < 1e-6 * precision.abs().max(), (a, b)
    eps = torch.randn(4, 2, 63, generator=gen, dtype=F64)
    draws = dist._noise(eps)  # U x = eps, tree level by level
    torch.testing.assert_close(torch.einsum("bij,sbj->sbi", dist.precision_factor, draws), eps)


def test_kinematic_tree_child_that_follows_its_parent_has_tight_bones():
    """A_j = I and a small own noise: each bone vector r_j - r_p is just e_j, and the
    root-relative residuals do not see the root's 20 mm."""
    mean = torch.zeros(1, 21, 3, dtype=F64)
    noise = torch.diag_embed(torch.full((1, 21, 3), 1 / 0.001, dtype=F64))  # e_j: 1 mm
    noise[0, 0] = torch.eye(3, dtype=F64) / 0.02  # the root: 20 mm
    link = torch.eye(3, dtype=F64).expand(1, 21, 3, 3)
    cov = KinematicTreeGaussian(mean, noise, link).covariance[0].reshape(21, 3, 21, 3)
    for child, parent in enumerate(JOINT_PARENTS):
        if parent < 0:
            continue
        bone = cov[child, :, child] - cov[child, :, parent] - cov[parent, :, child]
        bone = bone + cov[parent, :, parent]
        torch.testing.assert_close(bone, 1e-6 * torch.eye(3, dtype=F64))
        assert cov[child, 0, child, 0] > 4e-4  # the joint itself moves by >= 20 mm
    tip = cov[8, :, 8] - cov[8, :, 0] - cov[0, :, 8] + cov[0, :, 0]  # index tip - wrist
    torch.testing.assert_close(tip, 4e-6 * torch.eye(3, dtype=F64))  # four bones of 1 mm


def test_tree_levels_and_bad_parents():
    assert tree_levels(JOINT_PARENTS)[:2] == [[0], [1, 5, 9, 13, 17]]
    assert len(tree_levels(JOINT_PARENTS)) == 5
    with pytest.raises(ValueError, match="joint 1 has parent 2"):
        tree_levels((-1, 2, 0))
    mean = torch.zeros(1, 3, 3)
    with pytest.raises(ValueError, match="parents: expected 3 entries"):
        KinematicTreeGaussian(mean, torch.eye(3).expand(1, 3, 3, 3), torch.zeros(1, 3, 3, 3))


def test_low_rank_matches_torch_low_rank_multivariate_normal():
    gen = torch.Generator().manual_seed(9)
    dist, _ = _make("low_rank", 3, 21, gen)
    std = dist.log_var.exp().sqrt()
    reference = torch.distributions.LowRankMultivariateNormal(
        dist.mean.reshape(3, 63), std.unsqueeze(-1) * dist.factor, std.square()
    )
    y = dist.mean + 0.05 * torch.randn(3, 21, 3, generator=gen, dtype=F64)
    torch.testing.assert_close(dist.log_prob(y), reference.log_prob(y.reshape(3, 63)))
    torch.testing.assert_close(dist.covariance, reference.covariance_matrix)


@pytest.mark.parametrize("kind", KINDS)
def test_linear_map_is_the_gaussian_of_the_mapped_vector(kind):
    """``M y`` of draws has the mean and covariance ``linear_map`` gives (bone and fingertip
    vectors here), and it equals the per-hand loop ``M Sigma M^T``."""
    gen = torch.Generator().manual_seed(11)
    dist, cov = _make(kind, 2, 21, gen)
    rows = []
    for child, parent in ((8, 7), (4, 8)):  # a bone, and the thumb-to-index-tip aperture
        for axis in range(3):
            row = torch.zeros(63, dtype=F64)
            row[3 * child + axis], row[3 * parent + axis] = 1.0, -1.0
            rows.append(row)
    matrix = torch.stack(rows)
    mean, mapped = dist.linear_map(matrix)
    for b in range(2):
        torch.testing.assert_close(mapped[b], matrix @ cov[b] @ matrix.T)
        torch.testing.assert_close(mean[b], matrix @ dist.flat_mean[b])
    draws = dist.rsample((20_000,), generator=gen).reshape(20_000, 2, 63) @ matrix.T
    centred = draws - draws.mean(0)
    empirical = torch.einsum("nbi,nbj->bij", centred, centred) / (20_000 - 1)
    torch.testing.assert_close(empirical, mapped, rtol=0.1, atol=0.05 * mapped.abs().max())
    with pytest.raises(ValueError, match="matrix: expected shape"):
        dist.linear_map(torch.zeros(3, 62, dtype=F64))


@pytest.mark.parametrize("kind", ["kinematic_tree", "low_rank"])
def test_float32_matches_float64(kind):
    """The structured Gaussians in float32 against their float64 selves."""
    gen = torch.Generator().manual_seed(13)
    wide, _ = _make(kind, 3, 21, gen)
    narrow = wide.to(torch.float32)
    y = wide.mean + 0.02 * torch.randn(3, 21, 3, generator=gen, dtype=F64)
    torch.testing.assert_close(narrow.log_prob(y.float()).double(), wide.log_prob(y),
                               rtol=1e-4, atol=1e-3)  # fmt: skip
    scale = wide.covariance.abs().max()
    assert (narrow.covariance.double() - wide.covariance).abs().max() <= 1e-5 * scale
