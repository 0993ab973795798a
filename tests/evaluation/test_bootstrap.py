import numpy as np
import pytest

from handuq.evaluation.bootstrap import bootstrap_counts, bootstrap_intervals, percentile_interval
from handuq.evaluation.uncertainty import uncertainty_metrics


def test_counts_are_seeded_multinomial_draws():
    counts = bootstrap_counts(30, 7, seed=1)
    assert counts.shape == (7, 30) and np.all(counts.sum(axis=1) == 30)
    np.testing.assert_array_equal(counts, bootstrap_counts(30, 7, seed=1))
    assert not np.array_equal(counts, bootstrap_counts(30, 7, seed=2))


def test_intervals_match_resampling_the_hands_explicitly():
    rng = np.random.default_rng(0)
    n = 60
    error = rng.random((n, 21)) * 10
    unc = error + rng.random((n, 21)) * 5
    nll = rng.normal(size=n)
    covered = {0.5: rng.random((n, 20)) < 0.5, 0.9: rng.random((n, 20)) < 0.9}
    counts = bootstrap_counts(n, 25, seed=3)
    fast = bootstrap_intervals(counts, error, unc, nll, covered)
    naive = {"ausc": [], "ause": [], "pearson": [], "nll": [], 0.5: [], 0.9: [], "cal": []}
    for row in counts:
        idx = np.repeat(np.arange(n), row)  # the hands of this replicate, copies included
        m = uncertainty_metrics(error[idx], unc[idx])["metrics"]
        for key in ("ausc", "ause", "pearson"):
            naive[key].append(m[key])
        naive["nll"].append(nll[idx].mean())
        cov = {level: hits[idx].mean() for level, hits in covered.items()}
        naive[0.5].append(cov[0.5])
        naive[0.9].append(cov[0.9])
        naive["cal"].append((abs(cov[0.5] - 0.5) + abs(cov[0.9] - 0.9)) / 2)
    for key in ("ausc", "ause", "pearson", "nll"):
        np.testing.assert_allclose(fast[key], percentile_interval(naive[key]), rtol=1e-9)
    for level in (0.5, 0.9):
        np.testing.assert_allclose(fast["coverage"][level], percentile_interval(naive[level]))
    np.testing.assert_allclose(fast["calibration_error"], percentile_interval(naive["cal"]))


def test_percentile_interval():
    assert percentile_interval(np.arange(101.0)) == pytest.approx([2.5, 97.5])
