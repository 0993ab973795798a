import numpy as np
import pytest

from handuq.evaluation import as_uncertainty, evaluate, evaluate_method
from handuq.evaluation.calibration import joint_blocks
from handuq.evaluation.evaluate import root_relative

from .conftest import make_hands, random_full_cov, random_joint_cov
from .reference import nll_reference, pose_reference, uncertainty_reference

POSE_KEYS = {"n_samples", "mpjpe_mm", "pa_mpjpe_mm", "pa_mpvpe_mm", "auc_j", "auc_v",
             "f_at_5mm", "f_at_15mm"}  # fmt: skip
SORTING_KEYS = {"ausc", "ause", "pearson", "spearman", "pearson_within_joint"}
CALIBRATION_KEYS = {"nll", "coverage", "calibration_error", "correlation"}


@pytest.fixture(scope="module")
def data():
    gt_j, gt_v, pred_j, pred_v = make_hands(60, seed=1)
    return gt_j, gt_v, pred_j, pred_v, random_full_cov(60, seed=2)


def test_keys_follow_the_inputs(data):
    gt_j, gt_v, pred_j, pred_v, cov = data
    assert set(evaluate(gt_j, gt_v, pred_j, pred_v)) == POSE_KEYS
    scalar = evaluate(gt_j, gt_v, pred_j, pred_v, np.trace(joint_blocks(cov), axis1=2, axis2=3))
    assert set(scalar) == POSE_KEYS | SORTING_KEYS | {"ci"}
    assert set(scalar["ci"]) == {"ausc", "ause", "pearson"}
    full = evaluate(gt_j, gt_v, pred_j, pred_v, cov)
    assert set(full) == POSE_KEYS | SORTING_KEYS | CALIBRATION_KEYS | {"ci"}
    assert set(full["coverage"]) == {"0.5", "0.68", "0.9", "0.95", "0.99"}
    assert set(full["ci"]) == {"ausc", "ause", "pearson", "nll", "coverage", "calibration_error"}
    no_ci = evaluate(gt_j, gt_v, pred_j, pred_v, cov, bootstrap=0, dataset="ho3d")
    assert set(no_ci) == POSE_KEYS | SORTING_KEYS | CALIBRATION_KEYS | {"sc_tr_mpjpe_mm"}


def test_matches_the_per_sample_references(data):
    gt_j, gt_v, pred_j, pred_v, cov = data
    m = evaluate(gt_j, gt_v, pred_j, pred_v, cov, bootstrap=0)
    expected = pose_reference(gt_j, gt_v, pred_j, pred_v)
    error = np.zeros((60, 21))
    for i in range(60):
        for j in range(21):
            error[i, j] = np.linalg.norm((pred_j[i, j] - pred_j[i, 0]) - (gt_j[i, j] - gt_j[i, 0]))
    unc = np.array([[np.trace(cov[i, 3 * j : 3 * j + 3, 3 * j : 3 * j + 3]) for j in range(21)]
                    for i in range(60)])  # fmt: skip
    expected.update(uncertainty_reference(error * 1000, unc))
    residual = ((pred_j - pred_j[:, :1]) - (gt_j - gt_j[:, :1])) * 1000
    # the root-relative residual r_j - r_0 = A r has covariance A C A^T
    A = np.eye(63)
    for j in range(21):
        A[3 * j : 3 * j + 3, 0:3] -= np.eye(3)
    rel_cov = A @ cov @ A.T
    expected["nll"] = nll_reference(residual, rel_cov * 1e6, range(1, 21)).mean()
    for key, value in expected.items():
        assert m[key] == pytest.approx(value, rel=1e-9), key


def test_recalibration_changes_calibration_not_sorting(data):
    gt_j, gt_v, pred_j, pred_v, _ = data
    blocks = random_joint_cov(60, seed=3, scale_m2=1e-7)  # far too small: overconfident
    m = evaluate(gt_j, gt_v, pred_j, pred_v, blocks, recalibrate_fraction=0.5, bootstrap=0)
    r = m["recalibration"]
    assert r["n_calibration"] + r["n_test"] == 60 and r["scale"] > 1
    before, after = r["before"], r["after_global"]
    for key in SORTING_KEYS:
        assert after[key] == pytest.approx(before[key], rel=1e-12), key
    assert after["nll"] < before["nll"]
    assert after["calibration_error"] < before["calibration_error"]
    assert after["coverage"]["0.9"] > before["coverage"]["0.9"]


def test_alignment_option_and_curves(data):
    gt_j, gt_v, pred_j, pred_v, cov = data
    res = evaluate_method(gt_j, None, pred_j, None, cov, alignment="procrustes", bootstrap=0)
    assert "pa_mpvpe_mm" not in res.metrics and "f_at_5mm" not in res.metrics
    for key in ("sparsification", "oracle", "random", "calibration_observed", "pck_j"):
        assert key in res.curves
    assert np.all(np.diff(res.curves["calibration_observed"]) >= 0)
    root = evaluate(gt_j, None, pred_j, None, cov, bootstrap=0)
    assert res.metrics["ausc"] != root["ausc"]
    with pytest.raises(ValueError, match="alignment"):
        evaluate(gt_j, None, pred_j, None, cov, alignment="rigid")


def test_root_relative_covariance_is_a_c_a_transpose(data):
    cov = data[4]
    a = np.eye(63)
    a[:, :3] -= np.tile(np.eye(3), (21, 1))
    expected = a @ cov @ a.T
    expected[:, :3, :3] = cov[:, :3, :3]  # the wrist keeps its own block (never scored)
    rel = root_relative(as_uncertainty(cov))
    np.testing.assert_allclose(rel.cov, expected, rtol=1e-12, atol=1e-20)
    assert (rel.cov[:, :3, 3:] == 0).all() and (rel.cov[:, 3:, :3] == 0).all()
    np.testing.assert_array_equal(rel.joint_cov, joint_blocks(rel.cov))


def test_as_uncertainty_dispatches_on_shape(data):
    cov = data[4]
    assert as_uncertainty(cov).cov is not None
    assert as_uncertainty(joint_blocks(cov)).cov is None
    assert not as_uncertainty(np.ones((60, 21))).has_distribution
    with pytest.raises(ValueError, match="uncertainty"):
        as_uncertainty(np.ones((60, 20)))


@pytest.mark.parametrize("alignment", ["root", "none"])
@pytest.mark.parametrize("full", [True, False])
def test_samples_from_the_prediction_are_calibrated_through_evaluate(alignment, full):
    """Ground truth drawn from the predicted Gaussians is covered at the nominal rates, with
    the default root alignment too (the root-relative residual has its own covariance)."""
    rng = np.random.default_rng(5)
    n = 1500
    pred = rng.normal(scale=0.05, size=(n, 21, 3))
    a = rng.normal(scale=2e-3, size=(n, 63, 63)) / np.sqrt(63)
    cov = a @ a.transpose(0, 2, 1) + 1e-6 * np.eye(63)
    draws = np.einsum("nij,nj->ni", np.linalg.cholesky(cov), rng.standard_normal((n, 63)))
    gt = pred - draws.reshape(n, 21, 3)
    if full:
        uncertainty = cov
    else:
        # independent joints: a block-diagonal covariance, drawn again from its blocks only
        blocks = np.stack([cov[:, 3 * j : 3 * j + 3, 3 * j : 3 * j + 3] for j in range(21)], 1)
        noise = np.einsum(
            "njab,njb->nja", np.linalg.cholesky(blocks), rng.standard_normal((n, 21, 3))
        )
        gt = pred - noise
        uncertainty = blocks
    metrics = evaluate(gt, None, pred, None, uncertainty, alignment=alignment, bootstrap=0)
    for level, observed in metrics["coverage"].items():
        p = float(level)
        sigma = np.sqrt(p * (1 - p) / (n * 20))
        assert abs(observed - p) < 5 * sigma + 0.01, (level, observed)
