import numpy as np
import pytest
from scipy import stats

from handuq.evaluation.calibration import (
    COVERAGE_LEVELS,
    apply_scale,
    calibration_error,
    coverage,
    fit_joint_scales,
    fit_scale,
    gaussian_nll,
    joint_blocks,
    joint_mahalanobis_sq,
)

from .conftest import random_full_cov, random_joint_cov
from .reference import joint_m2_reference, nll_reference

ALL = tuple(range(21))
NO_WRIST = tuple(range(1, 21))


def _sample(cov_blocks: np.ndarray, seed: int) -> np.ndarray:
    """One residual per hand and joint drawn from N(0, C_j)."""
    rng = np.random.default_rng(seed)
    chol = np.linalg.cholesky(cov_blocks)
    return (chol @ rng.normal(size=cov_blocks.shape[:-1] + (1,)))[..., 0]


@pytest.mark.parametrize("joints", [ALL, NO_WRIST])
def test_full_nll_matches_torch(joints):
    cov = random_full_cov(6, seed=1)
    residual = np.random.default_rng(2).normal(size=(6, 21, 3)) * 0.004
    fast = gaussian_nll(residual, cov=cov, joints=joints)
    np.testing.assert_allclose(fast, nll_reference(residual, cov, joints), rtol=1e-9)


def test_full_nll_refuses_a_covariance_that_is_not_positive_definite():
    cov = random_full_cov(4, seed=1)
    cov[2, 10, 10] = -1.0
    with pytest.raises(np.linalg.LinAlgError, match="hand 2"):
        gaussian_nll(np.zeros((4, 21, 3)), cov=cov)


def test_block_nll_is_the_full_nll_of_the_block_diagonal_matrix():
    blocks = random_joint_cov(5, seed=3)
    full = np.zeros((5, 63, 63))
    for j in range(21):
        full[:, 3 * j : 3 * j + 3, 3 * j : 3 * j + 3] = blocks[:, j]
    residual = np.random.default_rng(4).normal(size=(5, 21, 3)) * 0.004
    np.testing.assert_allclose(
        gaussian_nll(residual, joint_cov=blocks), nll_reference(residual, full, ALL), rtol=1e-9
    )
    np.testing.assert_array_equal(joint_blocks(full), blocks)


def test_joint_mahalanobis_matches_the_loop():
    blocks = random_joint_cov(4, seed=5)
    residual = np.random.default_rng(6).normal(size=(4, 21, 3)) * 0.004
    np.testing.assert_allclose(
        joint_mahalanobis_sq(residual, blocks), joint_m2_reference(residual, blocks), rtol=1e-9
    )


def test_samples_from_the_prediction_are_covered_at_the_nominal_rate():
    n = 2000
    blocks = random_joint_cov(n, seed=7)
    residual = _sample(blocks, seed=8)
    observed = coverage(joint_mahalanobis_sq(residual, blocks), joints=NO_WRIST)
    m = n * len(NO_WRIST)
    for level in COVERAGE_LEVELS:
        assert abs(observed[level] - level) < 4 * np.sqrt(level * (1 - level) / m)
    assert calibration_error(observed) < 0.01


def test_doubling_covariances_moves_coverage_predictably():
    n = 2000
    blocks = random_joint_cov(n, seed=9)
    residual = _sample(blocks, seed=10)
    doubled = coverage(joint_mahalanobis_sq(residual, 2.0 * blocks))
    m = n * 21
    for level in COVERAGE_LEVELS:
        # m^2 halves: covered iff m^2 <= 2 q(level), probability F(2 q(level)) for chi2(3)
        expected = stats.chi2.cdf(2 * stats.chi2.ppf(level, 3), 3)
        assert expected > level
        assert abs(doubled[level] - expected) < 4 * np.sqrt(expected * (1 - expected) / m)


def test_calibration_error_by_hand():
    assert calibration_error({0.5: 0.4, 0.9: 0.95}) == pytest.approx((0.1 + 0.05) / 2)


@pytest.mark.parametrize("full", [False, True])
def test_recalibration_recovers_a_known_scale(full):
    n, true_scale = 3000, 3.7
    blocks = random_joint_cov(n, seed=11)
    residual = _sample(true_scale * blocks, seed=12)
    if full:
        cov = np.zeros((n, 63, 63))
        for j in range(21):
            cov[:, 3 * j : 3 * j + 3, 3 * j : 3 * j + 3] = blocks[:, j]
        fitted = fit_scale(residual, cov=cov)
    else:
        fitted = fit_scale(residual, joint_cov=blocks)
    # the ML estimate has relative standard deviation sqrt(2 / (n d))
    assert fitted == pytest.approx(true_scale, rel=4 * np.sqrt(2 / (n * 63)))
    before = gaussian_nll(residual, joint_cov=blocks).mean()
    after = gaussian_nll(residual, joint_cov=apply_scale(blocks, fitted)).mean()
    assert after < before


def test_per_joint_scales_are_recovered_and_applied_blockwise():
    n = 3000
    true = np.linspace(0.5, 4.0, 21)
    blocks = random_joint_cov(n, seed=13)
    residual = _sample(blocks * true[None, :, None, None], seed=14)
    fitted = fit_joint_scales(residual, blocks, NO_WRIST, fallback=-1.0)
    assert fitted[0] == -1.0
    np.testing.assert_allclose(fitted[1:], true[1:], rtol=4 * np.sqrt(2 / (n * 3)))
    cov = random_full_cov(2, seed=15)
    scaled = apply_scale(cov, true)
    np.testing.assert_allclose(joint_blocks(scaled), joint_blocks(cov) * true[None, :, None, None])
    np.testing.assert_allclose(scaled[:, 0:3, 3:6], cov[:, 0:3, 3:6] * np.sqrt(true[0] * true[1]))
