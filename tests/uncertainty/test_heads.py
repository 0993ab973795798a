"""Heads: the registry, release-compatible readouts, and that every parameter trains."""

import numpy as np
import pytest
import torch
from head_helpers import read_out
from torch import nn

from handuq.uncertainty.gaussian import JointGaussian
from handuq.uncertainty.heads import (
    HEAD_KINDS,
    HEADS,
    UncertaintyHead,
    make_head,
    parameter_count,
    recommended_kind,
    trainable_parameters,
)
from handuq.uncertainty.heads.diagonal import DiagonalGaussian
from handuq.uncertainty.heads.full import FullGaussian, FullHead
from handuq.uncertainty.heads.kinematic_tree import KinematicTreeGaussian
from handuq.uncertainty.heads.low_rank import LowRankGaussian
from handuq.uncertainty.heads.ours import SharedLinearGaussian
from handuq.uncertainty.losses import UncertaintyLoss

IN_FEATURES = 32

# Readout shapes of the paper's public release (uncertainty_head.* keys; dec3dkeypoint is
# nn.Sequential(Linear) in the diagonal variant, hence its ``.0``).
RELEASE_READOUTS = {
    "diagonal": {"log_var": ("dec3dkeypoint.0", (63, 1024))},
    "full": {
        "precision_diag": ("dec3dkeypoint_diag", (63, 1024)),
        "precision_offdiag": ("dec3dkeypoint_cov", (1953, 1024)),
    },
    "ours": {"log_var": ("dec3dkeypoint", (63, 1024))},
}


def test_registry_lists_the_kinds_and_rejects_unknown_ones():
    shipped = ("deterministic", "diagonal", "full", "ours", "ours_wo_linear", "kinematic_tree",
               "low_rank", "low_rank_16")  # fmt: skip
    assert [kind for kind in HEAD_KINDS if kind in shipped] == list(shipped)
    in_release = [HEADS[kind].in_release for kind in HEAD_KINDS]
    assert in_release == sorted(in_release, reverse=True)  # the release's heads first
    assert recommended_kind() == "kinematic_tree"
    with pytest.raises(ValueError) as info:
        make_head("diag", IN_FEATURES)
    for kind in HEAD_KINDS:
        assert kind in str(info.value)


@pytest.mark.parametrize("kind", HEAD_KINDS)
@pytest.mark.parametrize("out_dim", [63, 9])
def test_forward_shapes_and_distribution_type(kind, out_dim):
    if HEADS[kind].joints_only and out_dim != 63:
        with pytest.raises(ValueError, match="needs the 21 joints"):
            make_head(kind, IN_FEATURES, out_dim=out_dim)
        return
    head = make_head(kind, IN_FEATURES, out_dim=out_dim)
    assert isinstance(head, UncertaintyHead) and type(head) is HEADS[kind] and head.kind == kind
    mean, dist = read_out(head, torch.randn(5, IN_FEATURES))
    assert head.predicts_uncertainty == (dist is not None)
    k = out_dim // 3
    assert mean.shape == (5, k, 3)
    expected = {
        "deterministic": type(None),
        "diagonal": DiagonalGaussian,
        "full": FullGaussian,
        "ours": SharedLinearGaussian,
        "ours_wo_linear": SharedLinearGaussian,
        "kinematic_tree": KinematicTreeGaussian,
        "low_rank": LowRankGaussian,
        "low_rank_16": LowRankGaussian,
    }.get(kind, JointGaussian)  # a head added later: any Gaussian of the family
    assert isinstance(dist, expected if head.predicts_uncertainty else type(None))
    if dist is not None:
        assert dist.covariance.shape == (5, out_dim, out_dim)
        assert dist.uncertainty.shape == (5, k)
        assert dist.mean is mean or torch.equal(dist.mean, mean)


@pytest.mark.parametrize("kind", HEAD_KINDS)
def test_supplied_mean_is_used_and_required(kind):
    head = make_head(kind, IN_FEATURES, regress_mean=False)
    assert head.mean_readout is None
    supplied = torch.randn(3, 21, 3)
    mean, dist = read_out(head, torch.randn(3, IN_FEATURES), supplied)
    assert mean is supplied
    if dist is not None:
        torch.testing.assert_close(dist.mean, supplied)
    with pytest.raises(ValueError, match="mean"):
        head(torch.randn(3, IN_FEATURES))
    with pytest.raises(ValueError, match=r"\(3, 21, 3\).*\(3, 20, 3\)"):
        head(torch.randn(3, IN_FEATURES), torch.randn(3, 20, 3))


@pytest.mark.parametrize("kind", HEAD_KINDS)
def test_wrong_feature_shape_names_expected_and_received(kind):
    head = make_head(kind, IN_FEATURES)
    with pytest.raises(ValueError, match=r"\(B, 32\).*\(4, 31\)"):
        head(torch.randn(4, IN_FEATURES - 1))
    with pytest.raises(ValueError, match="regress_mean"):
        head(torch.randn(4, IN_FEATURES), torch.randn(4, 21, 3))


def test_invalid_constructor_arguments():
    with pytest.raises(ValueError, match="out_dim"):
        make_head("ours", IN_FEATURES, out_dim=64)
    with pytest.raises(ValueError, match="in_features"):
        make_head("ours", 0)


@pytest.mark.parametrize("kind", ["diagonal", "full", "ours"])
def test_readouts_map_onto_the_release_checkpoint_shapes(kind):
    head = make_head(kind, 1024, regress_mean=False)
    state = head.state_dict()
    for ours, (_, shape) in RELEASE_READOUTS[kind].items():
        assert tuple(state[f"{ours}.weight"].shape) == shape
        assert tuple(state[f"{ours}.bias"].shape) == (shape[0],)
    if kind == "ours":
        assert tuple(state["weight"].shape) == (63, 63)  # out_layer_keypoints_3d.weight
    extra = {k for k in state if k.split(".")[0] not in RELEASE_READOUTS[kind]} - {"weight"}
    assert not extra, extra


def test_ours_wo_linear_has_no_weight():
    head = make_head("ours_wo_linear", IN_FEATURES)
    assert head.weight is None and "weight" not in head.state_dict()
    _, dist = head(torch.randn(2, IN_FEATURES))
    assert dist.weight is None


def test_ours_weight_initialised_like_nn_linear():
    head = make_head("ours", IN_FEATURES)
    bound = 1.0 / np.sqrt(63)
    assert head.weight.abs().max() <= bound
    assert head.weight.std() > 0.5 * bound / np.sqrt(3)


def test_full_head_builds_the_release_precision_factor():
    """L_ii = exp(-a), strictly-lower entries in numpy ``tril_indices(d, -1)`` order."""
    d = 9
    head = FullHead(IN_FEATURES, out_dim=d, regress_mean=False).double()
    features = torch.randn(2, IN_FEATURES, dtype=torch.float64)
    a = head.precision_diag(features).detach().numpy()
    offdiag = head.precision_offdiag(features).detach().numpy()
    expected = np.zeros((2, d, d))
    rows, cols = np.tril_indices(d, -1)
    for i in range(2):
        expected[i][rows, cols] = offdiag[i]
        expected[i][np.diag_indices(d)] = 1.0 / np.exp(a[i])
    got = head.precision_tril(features).detach().numpy()
    np.testing.assert_allclose(got, expected, rtol=1e-12)
    _, dist = head(features, torch.zeros(2, 3, 3, dtype=torch.float64))
    np.testing.assert_allclose(dist.precision_tril.detach().numpy(), expected, rtol=1e-12)


class _ToyModel(nn.Module):
    """Backbone + deterministic pose readout + uncertainty head, like the HaMeR model."""

    def __init__(self, kind: str, regress_mean: bool) -> None:
        super().__init__()
        self.backbone = nn.Sequential(nn.Linear(8, IN_FEATURES), nn.Tanh())
        self.pose_head = nn.Linear(IN_FEATURES, 63)
        self.uncertainty_head = make_head(kind, IN_FEATURES, regress_mean=regress_mean)

    def forward(self, x):
        features = self.backbone(x)
        supplied = None
        if not self.uncertainty_head.regress_mean:
            supplied = self.pose_head(features).reshape(-1, 21, 3)
        return read_out(self.uncertainty_head, features, supplied)


def _total_loss(model, loss_fn, gen):
    x = torch.randn(6, 8, generator=gen)
    target = 0.1 * torch.randn(6, 21, 3, generator=gen)
    mean, dist = model(x)
    deter = (mean - target).abs().sum()  # stands in for L_DETER
    unc = loss_fn(dist, target, generator=gen)
    return deter + unc["loss"]


@pytest.mark.parametrize("kind", HEAD_KINDS)
@pytest.mark.parametrize("regress_mean", [True, False])
@pytest.mark.parametrize("mse", ["mc", "closed_form"])
@pytest.mark.parametrize("nll", ["paper", "exact"])
def test_every_parameter_gets_a_gradient_and_is_in_the_optimiser(kind, regress_mean, mse, nll):
    torch.manual_seed(0)
    model = _ToyModel(kind, regress_mean)
    gen = torch.Generator().manual_seed(1)
    loss = _total_loss(
        model, UncertaintyLoss(lambda_nll=1.0, lambda_mse=1.0, mse=mse, nll=nll), gen
    )
    loss.backward()
    used = dict(model.named_parameters())
    if regress_mean:  # the pose readout is used only when the head takes the mean
        used = {n: p for n, p in used.items() if not n.startswith("pose_head")}
    for name, p in used.items():
        assert p.grad is not None, f"{name} got no gradient"
        assert torch.isfinite(p.grad).all(), f"{name} has a non-finite gradient"
        assert p.grad.abs().sum() > 0, f"{name} has a zero gradient"

    optimiser = torch.optim.AdamW(trainable_parameters(model), lr=1e-3)
    in_optimiser = {id(p) for group in optimiser.param_groups for p in group["params"]}
    missing = [n for n, p in model.named_parameters() if id(p) not in in_optimiser]
    assert not missing, f"optimiser misses {missing}"
    before = {n: p.detach().clone() for n, p in used.items()}
    optimiser.step()
    unchanged = [n for n, p in used.items() if torch.equal(p.detach(), before[n])]
    assert not unchanged, f"one optimiser step left {unchanged} unchanged"


def test_trainable_parameters_skips_frozen_ones():
    model = _ToyModel("ours", True)
    model.backbone.requires_grad_(False)
    params = {id(p) for p in trainable_parameters(model)}
    assert id(model.uncertainty_head.weight) in params
    assert all(id(p) not in params for p in model.backbone.parameters())


D_F, D_O = 1024, 63
# the shipped heads' parameter counts by hand (weights and biases)
PARAMETER_COUNTS = {
    "deterministic": D_F * D_O + D_O,
    "diagonal": 2 * (D_F * D_O + D_O),
    "full": (D_F + 1) * (D_O + D_O + D_O * (D_O - 1) // 2),
    "ours": 2 * (D_F * D_O + D_O) + D_O * D_O,
    "ours_wo_linear": 2 * (D_F * D_O + D_O),
    "kinematic_tree": (D_F + 1) * (3 * D_O + 9 * 15),
    "low_rank": (D_F + 1) * (D_O * 6),
    "low_rank_16": (D_F + 1) * (D_O * 18),
    # the mean readout, log_var, and the state's scale (247 outputs for the tree, 1891 dense)
    "mano_tangent": (D_F + 1) * (2 * D_O + 48 + 48 + 9 * 15 + 10 + 6),
    "mano_tangent_full": (D_F + 1) * (2 * D_O + 61 * 62 // 2),
}


@pytest.mark.parametrize("kind", PARAMETER_COUNTS)
def test_parameter_count(kind):
    head = make_head(kind, D_F)
    assert parameter_count(head.parameters()) == PARAMETER_COUNTS[kind]


def test_fresh_full_head_is_well_conditioned():
    torch.manual_seed(0)
    head = make_head("full", 64, regress_mean=True)
    _, dist = head(torch.randn(8, 64))
    eigenvalues = torch.linalg.eigvalsh(dist.to(torch.float64).covariance)
    assert (eigenvalues > 0).all()
    assert (eigenvalues.amax(-1) / eigenvalues.amin(-1)).max() < 1e3


def test_fresh_kinematic_tree_head_is_the_diagonal_model_relative_to_the_wrist():
    """A fresh head: root-relative coordinates independent, each joint carrying the wrist's."""
    torch.manual_seed(0)
    head = make_head("kinematic_tree", 32, regress_mean=True)
    _, dist = head(torch.randn(3, 32))
    wrist_column = torch.zeros(21, 21)
    wrist_column[:, 0] = 1.0
    to_relative = torch.eye(63) - torch.kron(wrist_column, torch.eye(3))  # r_j - r_wrist
    relative = to_relative @ dist.covariance @ to_relative.T
    torch.testing.assert_close(
        relative, torch.diag_embed(torch.diagonal(relative, dim1=-2, dim2=-1))
    )


def test_pose_gradient_false_keeps_the_pose_out_of_the_uncertainty_loss():
    torch.manual_seed(0)
    head = make_head("full", 16, regress_mean=False)
    features = torch.randn(4, 16)
    mean = (0.01 * torch.randn(4, 21, 3)).requires_grad_(True)
    target = mean.detach() + 0.01 * torch.randn(4, 21, 3)
    for pose_gradient in (True, False):
        mean.grad = None
        head.zero_grad()
        _, dist = head(features, mean=mean)
        loss = UncertaintyLoss(nll="exact", pose_gradient=pose_gradient)(dist, target)["loss"]
        loss.backward()
        assert (mean.grad is not None and mean.grad.abs().sum() > 0) == pose_gradient
        assert head.precision_offdiag.weight.grad.abs().sum() > 0


def test_kinematic_tree_factor_is_float32_under_bfloat16_autocast():
    """The noise factor is exponentiated in float32 even when the readouts run in bfloat16."""
    torch.manual_seed(0)
    head = make_head("kinematic_tree", 16, regress_mean=True)
    features = torch.randn(3, 16)
    with torch.autocast("cpu", dtype=torch.bfloat16):
        _, dist = head(features)
        log_std = head.noise_log_std(features)
    assert log_std.dtype == torch.bfloat16
    assert dist.noise_tril.dtype == torch.float32
    expected = torch.exp(-log_std.float()).reshape(3, 21, 3)
    torch.testing.assert_close(torch.diagonal(dist.noise_tril, dim1=-2, dim2=-1), expected)
