import numpy as np
import pytest
from scipy import stats

from handuq.evaluation.uncertainty import (
    SPARSIFICATION_PERCENT,
    area_under,
    joint_errors_mm,
    keep_counts,
    pearson,
    pearson_within_joint,
    random_curve,
    sparsification_curve,
    uncertainty_metrics,
)

from .conftest import make_hands
from .reference import uncertainty_reference


def test_keep_counts_follow_the_release_rounding():
    keep = keep_counts(83160)
    assert keep[70 // 2 - 1] == 58211  # not the exact floor 58212
    assert keep[-1] == 83160 and keep[0] == int(83160 * 0.02)
    assert list(keep_counts(50)[:3]) == [1, 2, 3]


def test_simpson_by_hand():
    x = SPARSIFICATION_PERCENT
    assert area_under(np.full(50, 6.5)) == pytest.approx(6.5 * 98)  # 637: "AUSC near 640"
    # Simpson's rule (with the Cartwright end correction) is exact for quadratics
    assert area_under(3.0 + 2.0 * x) == pytest.approx(3 * 98 + (100**2 - 2**2))
    assert area_under(x**2) == pytest.approx((100**3 - 2**3) / 3)


def test_oracle_gives_zero_ause_and_perfect_sorting():
    rng = np.random.default_rng(0)
    error = rng.random((30, 21)) * 10
    m = uncertainty_metrics(error, error)["metrics"]
    assert m["ause"] == pytest.approx(0.0, abs=1e-12)
    assert m["spearman"] == pytest.approx(1.0)


def test_ties_keep_the_pooled_order():
    # 50 values, all uncertainties equal: the stable sort keeps the given order
    error = np.arange(50, dtype=float)[::-1].copy()
    curve = sparsification_curve(error, np.zeros(50))
    keep = keep_counts(50)
    np.testing.assert_allclose(curve, [error[:k].mean() for k in keep])
    # two tied groups: the lower uncertainty group comes first, in its own order
    unc = np.where(np.arange(50) % 2 == 0, 1.0, 0.0)  # odd positions first
    order = np.r_[np.arange(1, 50, 2), np.arange(0, 50, 2)]
    np.testing.assert_allclose(
        sparsification_curve(error, unc), [error[order][:k].mean() for k in keep]
    )


def test_fast_matches_the_release_loop():
    gt_j, _, pred_j, _ = make_hands(40, seed=2)
    error = joint_errors_mm(gt_j, pred_j)
    rng = np.random.default_rng(1)
    unc = error * rng.uniform(0.5, 1.5, error.shape) + rng.random(error.shape)
    fast = uncertainty_metrics(error, unc)["metrics"]
    slow = uncertainty_reference(error, unc)
    for key, value in slow.items():
        assert fast[key] == pytest.approx(value, rel=1e-9), key


def test_pearson_leaves_out_the_wrist():
    rng = np.random.default_rng(4)
    error = rng.random((20, 21))
    unc = error + 0.1 * rng.random((20, 21))
    unc_wild = unc.copy()
    unc_wild[:, 0] = rng.random(20) * 1e6  # the wrist must not matter
    assert pearson(error, unc) == pearson(error, unc_wild)


def test_root_alignment_zeroes_the_wrist():
    gt_j, _, pred_j, _ = make_hands(5)
    error = joint_errors_mm(gt_j, pred_j, "root")
    assert np.all(error[:, 0] == 0)
    assert np.all(joint_errors_mm(gt_j, pred_j, "none")[:, 0] > 0)
    assert joint_errors_mm(gt_j, pred_j, "procrustes").mean() <= error.mean()


def test_random_curve_is_seeded():
    error = np.random.default_rng(0).random(500)
    np.testing.assert_array_equal(random_curve(error, 3), random_curve(error, 3))
    assert not np.array_equal(random_curve(error, 3), random_curve(error, 4))
    assert random_curve(error, 3)[-1] == pytest.approx(error.mean())


def test_pearson_within_joint_takes_out_the_per_joint_levels():
    rng = np.random.default_rng(5)
    level = np.linspace(1.0, 20.0, 21)  # per-joint error levels, as fingertips vs knuckles
    error = level * rng.uniform(0.5, 1.5, (200, 21))
    per_joint_constant = np.broadcast_to(level, error.shape)
    assert pearson(error, per_joint_constant) > 0.5  # the pooled rho rewards the levels
    assert np.isnan(pearson_within_joint(error, per_joint_constant))  # undefined at each joint
    noisy = per_joint_constant + 1e-3 * rng.random(error.shape)  # levels and nothing else
    assert abs(pearson_within_joint(error, noisy)) < 0.1
    # by hand: one scipy Pearson per joint 1-20, then their mean; constant joints left out
    unc = error * rng.uniform(0.2, 1.8, error.shape)
    unc[:, 7] = 3.0
    expected = np.mean(
        [stats.pearsonr(error[:, j], unc[:, j]).statistic for j in range(1, 21) if j != 7]
    )
    assert pearson_within_joint(error, unc) == pytest.approx(expected, rel=1e-12)
    assert uncertainty_metrics(error, unc)["metrics"]["pearson_within_joint"] == pytest.approx(
        expected, rel=1e-12
    )
    unc_wild = unc.copy()
    unc_wild[:, 0] = rng.random(200) * 1e6  # the wrist must not matter
    assert pearson_within_joint(error, unc_wild) == pearson_within_joint(error, unc)
