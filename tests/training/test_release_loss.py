"""The ``paper`` preset's loss equals the release's, term by term, on the release's own numbers.

``release_losses/`` holds the arrays the release's loss read and every term it returned
(float64; see its README). Each scenario and variant goes through
:meth:`handuq.training.module.HandPoseLightning.step` under the ``paper`` preset, with a stand-in
model returning the fixture's predictions and a stand-in discriminator returning its scores,
so every loss option the preset sets is exercised as training runs it.
"""

from __future__ import annotations

import json
import warnings
from dataclasses import replace
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest
import torch
from torch import Tensor, nn

from handuq.training.config import LossConfig, preset_config
from handuq.training.module import HandPoseLightning, step_seed
from handuq.uncertainty.heads.diagonal import DiagonalGaussian
from handuq.uncertainty.heads.full import FullGaussian
from handuq.uncertainty.heads.ours import SharedLinearGaussian

HERE = Path(__file__).parent / "release_losses"
INPUTS = dict(np.load(HERE / "inputs.npz", allow_pickle=False))
TERMS = json.loads((HERE / "terms.json").read_text())
RTOL = 1e-6  # the bound; the rotation conversions alone differ by about 3e-9

# handuq's head for each of the release's variants
HEAD = {"diag": "diagonal", "full": "full", "ours": "ours", "ours_wo_linear": "ours_wo_linear"}
# the release's term -> handuq's logged term and the LossConfig weight that multiplies it
TERM = {
    "loss_keypoints_3d_l1": ("deter/keypoints_3d", "keypoints_3d"),
    "loss_keypoints_2d": ("deter/keypoints_2d", "keypoints_2d"),
    "loss_global_orient": ("deter/global_orient", "global_orient"),
    "loss_hand_pose": ("deter/hand_pose", "hand_pose"),
    "loss_betas": ("deter/betas", "betas"),
    "loss_keypoints_3d": ("uncertainty/nll", "lambda_nll"),
    "loss_sample_mean_keypoints_3d": ("uncertainty/mse", "lambda_mse"),
}
ADVERSARIAL = {"loss_gen": "adv/adversarial", "loss_disc": "adv/discriminator"}


def _t(name: str) -> Tensor:
    return torch.from_numpy(INPUTS[name]).to(torch.float64)


def _distribution(head: str) -> object:
    mean = _t("pred_keypoints_3d")
    if head == "diagonal":
        return DiagonalGaussian(mean, _t("log_var"))
    if head == "full":
        return FullGaussian(mean, _t("full_precision_tril"))
    weight = _t("ours_W") if head == "ours" else None
    return SharedLinearGaussian(mean, _t("log_var"), weight)


class _Model(nn.Module):
    """Returns the fixture's predictions, whatever the image."""

    def __init__(self, head: str) -> None:
        super().__init__()
        self.head = head

    def forward(self, images: Tensor) -> SimpleNamespace:
        return SimpleNamespace(
            joints_m=_t("pred_keypoints_3d"),
            joints_2d_crop=_t("pred_keypoints_2d"),
            global_orient=_t("pred_mano_global_orient"),
            hand_pose=_t("pred_mano_hand_pose"),
            betas=_t("pred_mano_betas"),
            distribution=_distribution(self.head),
        )


class _Discriminator(nn.Module):
    """HaMeR's discriminator as the fixture saw it: its scores of the predicted hands (4) and
    of the mocap hands (8), checked to be asked about exactly those."""

    def forward(self, pose: Tensor, betas: Tensor) -> Tensor:
        if len(betas) == len(INPUTS["disc_scores_fake"]):
            assert torch.equal(betas, _t("pred_mano_betas"))
            return _t("disc_scores_fake")
        assert torch.equal(betas, _t("mocap_betas"))
        return _t("disc_scores_real")


def _batch(scenario: str) -> dict[str, Tensor]:
    gt_3d = _t(TERMS["scenarios"][scenario]["gt_keypoints_3d"])
    gt_2d = _t("gt_keypoints_2d")
    orient, pose, betas = (_t(f"gt_has_mano_{n}") for n in ("global_orient", "hand_pose", "betas"))
    assert torch.equal(orient, pose)  # handuq's has_mano is the flag of both rotation terms
    return {
        "img": torch.zeros(4, 3, 8, 8),
        "joints_m": gt_3d[..., :3],
        "mask_joints_3d": gt_3d[..., 3],
        "joints_2d_crop": gt_2d[..., :2],
        "mask_joints_2d": gt_2d[..., 2],
        "has_mano": pose,
        "has_betas": betas,
        "mano_global_orient": _t("gt_mano_global_orient"),
        "mano_hand_pose": _t("gt_mano_hand_pose"),
        "mano_betas": _t("gt_mano_betas"),
        "mocap_hand_pose": _t("mocap_hand_pose"),
        "mocap_betas": _t("mocap_betas"),
    }


def _step(variant: str, scenario: str, loss: LossConfig | None = None) -> dict[str, Tensor]:
    config = preset_config("paper")
    config = replace(config, model=replace(config.model, head=HEAD[variant]))
    if loss is not None:
        config = replace(config, loss=loss)
    module = HandPoseLightning(_Model(HEAD[variant]), config)
    if module.discriminator is not None:  # HaMeR's network, built when adversarial > 0
        module.discriminator = _Discriminator()
    with warnings.catch_warnings():  # self.log() outside a Trainer only warns
        warnings.simplefilter("ignore")
        loss_value, _, terms = module.step(_batch(scenario), "train")
    assert terms["loss"] is loss_value
    return {name: value.detach() for name, value in terms.items()}


def test_the_draws_are_the_fixtures():
    """The sample MSE is compared with the release's on its own ``mc_eps``: handuq's draws at
    step 0, seed 0 are those numbers (float64, ``(N, B, 63)``). Catches a change in how the
    training generator is seeded or drawn from, which would make the MSE test meaningless."""
    generator = torch.Generator().manual_seed(step_seed(0, 0, 0))
    draws = torch.randn((25, 4, 63), dtype=torch.float64, generator=generator)
    np.testing.assert_array_equal(draws.transpose(0, 1).numpy(), INPUTS["mc_eps"])


def test_the_preset_uses_the_releases_weights():
    """Every weight of the release's training config is the preset's (``UNCERTAINTY_REG`` is
    0 there, so handuq has no such term)."""
    weights, loss = TERMS["loss_weights"], preset_config("paper").loss
    for term, (_, field) in TERM.items():
        key = {"lambda_nll": "KEYPOINTS_3D_NLL", "lambda_mse": "KEYPOINTS_3D_SAMPLE_MEAN"}.get(
            field, field.upper()
        )
        assert getattr(loss, field) == weights[key], term
    assert loss.adversarial == weights["ADVERSARIAL"]
    assert loss.num_samples == weights["KEYPOINTS_3D_SAMPLE_NUM"] == TERMS["num_samples"]
    assert weights["UNCERTAINTY_REG"] == 0.0


@pytest.mark.parametrize("variant", list(HEAD))
@pytest.mark.parametrize("scenario", list(TERMS["scenarios"]))
def test_every_term_equals_the_releases(scenario, variant):
    """Each term of the release's loss, the adversarial pair and the total, to 1e-6 relative,
    for Diagonal, Full, ours and ours without W, in the three scenarios (a shared frame, a
    3 cm offset per hand, a fractional confidence). Catches any of the preset's release
    options changed or ignored: ``loss.uncertainty_target: none`` (the offset scenario moves
    the NLL by 24 % and the MSE by 39-50 % under ``centroid``), ``loss.nll: release`` (the
    1e-6 m^2 variance floor, Full's factor of 2 and its whole-hand weight),
    ``loss.discriminator_norm: batch``, the mocap hands as the discriminator's real samples,
    and the adversarial weight."""
    expected = TERMS["results"][scenario][variant]
    terms = _step(variant, scenario)
    for name, reference in expected["terms"].items():
        if name == "loss_uncertainty_reg":
            assert reference["weight"] == 0.0  # a term of weight 0: not part of handuq's loss
            continue
        ours, _ = TERM[name]
        assert terms[ours].item() == pytest.approx(reference["value"], rel=RTOL), name
    if variant in ("diag", "full"):
        assert terms["uncertainty/mse"].item() == 0.0
    for name, ours in ADVERSARIAL.items():
        value = expected["adversarial"][name]["value"]
        assert terms[ours].item() == pytest.approx(value, rel=RTOL), name
    combined = expected["total_with_generator_adversarial"] + expected["discriminator_objective"]
    assert terms["loss"].item() == pytest.approx(combined, rel=RTOL)
    weighted = terms["deter/loss"] + terms["uncertainty/loss"]
    assert weighted.item() == pytest.approx(expected["total"], rel=RTOL)


@pytest.mark.parametrize(
    "option, value, variant, scenario, term",
    [
        ("uncertainty_target", "centroid", "diag", "offset_3cm", "loss_keypoints_3d"),
        ("uncertainty_target", "centroid", "ours", "offset_3cm", "loss_sample_mean_keypoints_3d"),
        ("nll", "paper", "diag", "same_frame", "loss_keypoints_3d"),
        ("nll", "paper", "full", "fractional_conf3d", "loss_keypoints_3d"),
        ("discriminator_norm", "real", "diag", "same_frame", "loss_disc"),
        ("adversarial", 0.0, "diag", "same_frame", None),
    ],
)
def test_handuqs_own_choices_move_the_loss_away_from_the_releases(
    option, value, variant, scenario, term
):
    """Each of handuq's own settings, set over the preset, changes its term (the test above
    would fail if the preset held it): the check that each option reaches the loss."""
    expected = TERMS["results"][scenario][variant]
    terms = _step(variant, scenario, replace(preset_config("paper").loss, **{option: value}))
    if term is None:  # no discriminator at all
        assert "adv/adversarial" not in terms
        assert terms["loss"].item() == pytest.approx(expected["total"], rel=RTOL)
        return
    if term in ADVERSARIAL:
        ours, reference = ADVERSARIAL[term], expected["adversarial"][term]["value"]
    else:
        ours, reference = TERM[term][0], expected["terms"][term]["value"]
    assert abs(terms[ours].item() / reference - 1) > 100 * RTOL
