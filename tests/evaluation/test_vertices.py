"""Mesh uncertainty metrics against dense float64 references (scipy) and drawn Gaussians."""

import numpy as np
import pytest
from scipy import stats

from handuq.evaluation.vertices import mesh_nll, vertex_blocks, vertex_metrics, vertex_residual_m


def _factor(rng, n, points, rank, scale=0.004):
    return scale * rng.standard_normal((n, 3 * points, rank))


def test_mesh_nll_is_the_dense_gaussians():
    rng = np.random.default_rng(0)
    factor, noise = _factor(rng, 3, 20, 5), np.array([1e-6, 4e-6, 2.5e-5])
    residual = 0.003 * rng.standard_normal((3, 20, 3))
    for i in range(3):
        cov = factor[i] @ factor[i].T + noise[i] * np.eye(60)
        expected = -stats.multivariate_normal(np.zeros(60), cov).logpdf(residual[i].ravel())
        assert mesh_nll(residual, factor, noise)[i] == pytest.approx(expected, rel=1e-10)


def test_vertex_blocks_are_the_dense_covariances_blocks():
    rng = np.random.default_rng(1)
    factor, noise = _factor(rng, 2, 7, 4), np.array([1e-6, 3e-6])
    blocks = vertex_blocks(factor, noise)
    for i in range(2):
        cov = factor[i] @ factor[i].T + noise[i] * np.eye(21)
        for v in range(7):
            np.testing.assert_allclose(blocks[i, v], cov[3 * v : 3 * v + 3, 3 * v : 3 * v + 3])


def test_residual_is_wrist_relative():
    gt_v, gt_j = np.ones((1, 778, 3)), np.zeros((1, 21, 3))
    pred_v, pred_j = np.full((1, 778, 3), 3.0), np.full((1, 21, 3), 2.0)
    pred_j[0, 1:] = 7.0  # only the wrist counts
    np.testing.assert_allclose(vertex_residual_m(gt_v, gt_j, pred_v, pred_j), 0.0)


def test_draws_of_the_predicted_gaussian_are_covered_at_each_level():
    rng = np.random.default_rng(2)
    n, rank = 60, 6
    factor = _factor(rng, n, 778, rank)
    noise = 1e-6 * np.exp(rng.standard_normal(n))
    draws = (factor @ rng.standard_normal((n, rank, 1)))[..., 0].reshape(n, 778, 3)
    draws += np.sqrt(noise)[:, None, None] * rng.standard_normal((n, 778, 3))
    blocks = vertex_blocks(factor, noise)
    metrics = vertex_metrics(draws, blocks, factor, noise)
    for level, observed in metrics["coverage"].items():
        assert observed == pytest.approx(float(level), abs=0.05), level
    assert metrics["calibration_error"] < 0.03
    wide = vertex_metrics(draws, 4 * blocks, 2 * factor, 4 * noise)
    assert wide["coverage"]["0.5"] > 0.85 and wide["nll_mesh"] > metrics["nll_mesh"]
    errors = np.linalg.norm(draws, axis=-1) * 1000
    assert metrics["mpvpe_mm"] == pytest.approx(errors.mean())
    assert metrics["pearson_within_vertex"] > 0.2  # the trace tracks each vertex's error
    with pytest.raises(ValueError, match="778"):
        vertex_metrics(draws[:, :21], blocks[:, :21])
