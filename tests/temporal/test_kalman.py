"""The structured filter and smoother against dense references (filterpy, pykalman), a
closed-form two-frame case, missing frames, the streaming form, and calibration on tracks drawn
from the model."""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
import pytest
from filterpy.kalman import KalmanFilter as FilterpyKalman
from pykalman import KalmanFilter as PykalmanKalman
from scipy import stats

from handuq.temporal.kalman import CausalFilter, kalman_filter, rts_smoother
from handuq.temporal.motion import MotionModel

from . import random_spd, simulate_tracks

RTOL = 1e-9


def make_model(d: int, beta: float = 0.6, seed: int = 0) -> MotionModel:
    rng = np.random.default_rng(seed)
    return MotionModel(
        q_m2_s3=rng.uniform(0.5, 3.0, d),
        s=1.4,
        beta=beta,
        tau_s=0.15,
        rbar_m2=random_spd(rng, d, 1e-5),
        sigma_v0_m_s=0.2,
    )


def dense_step(model: MotionModel, dt: float) -> tuple[np.ndarray, np.ndarray]:
    """The dense ``F (3d, 3d)`` and ``Q (3d, 3d)`` of one step of ``dt`` seconds."""
    d = model.dim
    eye, zero = np.eye(d), np.zeros((d, d))
    a = math.exp(-dt / model.tau_s)
    transition = np.block([[eye, dt * eye, zero], [zero, eye, zero], [zero, zero, a * eye]])
    q = np.diag(model.q_m2_s3)
    noise = np.block(
        [
            [q * dt**3 / 3, q * dt**2 / 2, zero],
            [q * dt**2 / 2, q * dt, zero],
            [zero, zero, (1 - a**2) * model.beta * model.rbar_m2],
        ]
    )
    return transition, noise


def observation_matrix(d: int) -> np.ndarray:
    return np.hstack([np.eye(d), np.zeros((d, d)), np.eye(d)])


def initial_state(model: MotionModel, y0: np.ndarray, r0: np.ndarray):
    """The posterior at the first observed frame, as the kalman module docstring writes it."""
    d = model.dim
    shared = model.beta * model.rbar_m2
    zero = np.zeros((d, d))
    cov = np.block(
        [
            [model.s * r0 + shared, zero, -shared],
            [zero, model.sigma_v0_m_s**2 * np.eye(d), zero],
            [-shared, zero, shared],
        ]
    )
    return np.concatenate([y0, np.zeros(2 * d)]), cov


def assert_rel(actual: np.ndarray, expected: np.ndarray, rtol: float = RTOL) -> None:
    """Every frame within ``rtol`` of the reference's largest entry at that frame."""
    assert actual.shape == expected.shape
    for a, e in zip(actual, expected, strict=True):
        scale = np.abs(e).max()
        assert np.abs(a - e).max() <= rtol * scale, (np.abs(a - e).max(), scale)


def track(d: int = 4, n: int = 25, seed: int = 1, missing: tuple[int, ...] = (5, 6, 13, 24)):
    """A track with variable steps, a random covariance per frame and a few missing frames."""
    model = make_model(d)
    time_s, y, cov, _ = simulate_tracks(model, 1, n, seed=seed)[0]
    y[list(missing)] = np.nan
    return model, time_s, y, cov


def filterpy_reference(model, time_s, y, cov):
    """filterpy's dense filter (per-step F, Q, R) and RTS smoother: means, covs, log-lik."""
    d = model.dim
    kf = FilterpyKalman(dim_x=3 * d, dim_z=d)
    kf.H = observation_matrix(d)
    kf.x, kf.P = initial_state(model, y[0], cov[0])
    means, covs, fs, qs = [kf.x.copy()], [kf.P.copy()], [np.eye(3 * d)], [np.zeros((3 * d,) * 2)]
    log_lik = 0.0
    for t in range(1, len(y)):
        f, q = dense_step(model, time_s[t] - time_s[t - 1])
        kf.predict(F=f, Q=q)
        if not np.isnan(y[t]).any():
            kf.update(y[t], R=model.s * cov[t])
            log_lik += kf.log_likelihood
        means.append(kf.x.copy())
        covs.append(kf.P.copy())
        fs.append(f)
        qs.append(q)
    smoothed, smoothed_cov, _, _ = kf.rts_smoother(np.array(means), np.array(covs), fs, qs)
    return np.array(means), np.array(covs), smoothed, smoothed_cov, log_lik


def pykalman_reference(model, time_s, y, cov):
    """pykalman's dense filter and smoother, the first frame already in the initial state."""
    d = model.dim
    steps = [dense_step(model, dt) for dt in np.diff(time_s)]
    x0, p0 = initial_state(model, y[0], cov[0])
    observations = np.ma.masked_invalid(y.copy())
    observations[0] = np.ma.masked
    kf = PykalmanKalman(
        transition_matrices=np.array([f for f, _ in steps]),
        observation_matrices=observation_matrix(d),
        transition_covariance=np.array([q for _, q in steps]),
        observation_covariance=model.s * cov,
        initial_state_mean=x0,
        initial_state_covariance=p0,
    )
    return (*kf.filter(observations), *kf.smooth(observations))


def test_filter_and_smoother_match_filterpy():
    model, time_s, y, cov = track()
    means, covs, smoothed, smoothed_cov, log_lik = filterpy_reference(model, time_s, y, cov)
    d = model.dim
    filtered = kalman_filter(time_s, y, cov, model)
    assert_rel(filtered.mean, means[:, :d])
    assert_rel(filtered.cov, covs[:, :d, :d])
    assert filtered.log_likelihood == pytest.approx(log_lik, rel=RTOL)
    offline = rts_smoother(time_s, y, cov, model)
    assert_rel(offline.mean, smoothed[:, :d])
    assert_rel(offline.cov, smoothed_cov[:, :d, :d])
    assert offline.log_likelihood == filtered.log_likelihood
    # the smoother used the future: it differs from the filter except at the last frame
    assert np.abs(offline.mean[:-1] - filtered.mean[:-1]).max() > 1e-4
    np.testing.assert_array_equal(offline.mean[-1], filtered.mean[-1])


@pytest.mark.parametrize("beta", [0.6, 0.0])
def test_filter_and_smoother_match_pykalman(beta):
    model, time_s, y, cov = track(d=3, n=30, seed=2, missing=(1, 10, 11, 12))
    model = MotionModel(**{**model.to_dict(), "beta": beta})  # beta = 0: a singular b block
    filt_mean, filt_cov, smooth_mean, smooth_cov = pykalman_reference(model, time_s, y, cov)
    d = model.dim
    filtered = kalman_filter(time_s, y, cov, model)
    assert_rel(filtered.mean, filt_mean[:, :d])
    assert_rel(filtered.cov, filt_cov[:, :d, :d])
    offline = rts_smoother(time_s, y, cov, model)
    assert_rel(offline.mean, smooth_mean[:, :d])
    assert_rel(offline.cov, smooth_cov[:, :d, :d])


def test_two_frames_in_closed_form():
    """Two frames ``dt`` apart, ``d = 1``, ``a = exp(-dt / tau)``. The difference of the two
    observations is ``r = y1 - y0 = (p1 - p0) + (b1 - b0) + (e1 - e0)``, of variance
    ``S = A + B + C`` with::

        A = s R0 + (1 - a) beta Rbar      (y0's share: its noise, half of Var(b1 - b0))
        B = s R1 + (1 - a) beta Rbar      (y1's share)
        C = dt^2 sigma_v0^2 + q dt^3 / 3  (the motion)

    Conditioning the joint Gaussian of ``(p0, p1, r)`` given ``y0`` (flat prior on ``p``):

        filter   t0: mean y0,                var s R0 + beta Rbar
        filter   t1: mean y1 - (B / S) r,    var a beta Rbar + B (A + C) / S   (= smoother t1)
        smoother t0: mean y0 + (A / S) r,    var a beta Rbar + A (B + C) / S
        log-likelihood: log N(r; 0, S)
    """
    q, s, beta, tau, rbar, sigma_v0 = 2.0, 1.3, 0.5, 0.2, 5e-6, 0.3
    y0, y1, r0, r1, dt = 0.010, 0.013, 4e-6, 9e-6, 0.04
    model = MotionModel(np.array([q]), s, beta, tau, np.array([[rbar]]), sigma_v0)
    a = math.exp(-dt / tau)
    big_a = s * r0 + (1 - a) * beta * rbar
    big_b = s * r1 + (1 - a) * beta * rbar
    big_c = dt**2 * sigma_v0**2 + q * dt**3 / 3
    big_s = big_a + big_b + big_c
    r = y1 - y0
    args = (np.array([0.5, 0.5 + dt]), np.array([[y0], [y1]]), np.array([[[r0]], [[r1]]]), model)
    filtered, offline = kalman_filter(*args), rts_smoother(*args)
    np.testing.assert_allclose(filtered.mean[:, 0], [y0, y1 - big_b / big_s * r], rtol=1e-12)
    expected_var = [s * r0 + beta * rbar, a * beta * rbar + big_b * (big_a + big_c) / big_s]
    np.testing.assert_allclose(filtered.cov[:, 0, 0], expected_var, rtol=1e-12)
    np.testing.assert_allclose(offline.mean[:, 0], [y0 + big_a / big_s * r, filtered.mean[1, 0]])
    smoothed_var = a * beta * rbar + big_a * (big_b + big_c) / big_s
    np.testing.assert_allclose(offline.cov[:, 0, 0], [smoothed_var, expected_var[1]], rtol=1e-12)
    expected_log_lik = -0.5 * (math.log(2 * math.pi * big_s) + r**2 / big_s)
    assert filtered.log_likelihood == pytest.approx(expected_log_lik, rel=1e-12)


@pytest.mark.parametrize("fuse", [kalman_filter, rts_smoother])
def test_a_missing_frame_is_no_frame(fuse):
    """Predicting across a gap in one step or in several gives the same posterior (the model
    is a discretised continuous-time one); the steps come from the time stamps."""
    model, time_s, y, cov = track(d=3, n=20, missing=())
    gaps = [4, 5, 9, 15]
    with_gaps = y.copy()
    with_gaps[gaps] = np.nan
    keep = np.setdiff1d(np.arange(len(y)), gaps)
    full = fuse(time_s, with_gaps, cov, model)
    dropped = fuse(time_s[keep], y[keep], cov[keep], model)
    np.testing.assert_allclose(full.mean[keep], dropped.mean, rtol=1e-10, atol=1e-14)
    np.testing.assert_allclose(full.cov[keep], dropped.cov, rtol=1e-8, atol=1e-18)
    assert full.log_likelihood == pytest.approx(dropped.log_likelihood, rel=1e-10)
    assert np.isfinite(full.mean[gaps]).all()
    # the gap's posterior is wider than its observed neighbours'
    assert np.trace(full.cov[5]) > np.trace(full.cov[3])


def test_frames_before_the_first_observation_have_no_posterior():
    model, time_s, y, cov = track(d=3, n=12, missing=())
    y[:3] = np.nan
    for fuse in (kalman_filter, rts_smoother):
        result = fuse(time_s, y, cov, model)
        assert np.isnan(result.mean[:3]).all() and np.isnan(result.cov[:3]).all()
        later = fuse(time_s[3:], y[3:], cov[3:], model)
        np.testing.assert_array_equal(result.mean[3:], later.mean)
        assert np.isnan(result.log_prob(np.zeros_like(y))[:3]).all()
    empty = kalman_filter(time_s, np.full_like(y, np.nan), cov, model)
    assert np.isnan(empty.mean).all() and empty.log_likelihood == 0.0


def test_streaming_filter_gives_the_batch_numbers():
    model, time_s, y, cov = track(d=4, n=30, missing=(0, 1, 7, 8, 29))
    batch = kalman_filter(time_s, y, cov, model)
    live = CausalFilter(model, model.dim)
    for t in range(len(y)):
        frame = (None, None) if np.isnan(y[t]).any() else (y[t], cov[t])
        mean, post = live.update(time_s[t], *frame)
        np.testing.assert_array_equal(mean, batch.mean[t])
        np.testing.assert_array_equal(post, batch.cov[t])
    assert live.log_likelihood == batch.log_likelihood


@pytest.mark.parametrize("fuse", [kalman_filter, rts_smoother])
def test_cov_scale_rescales_the_posterior_covariance_only(fuse):
    """``cov_scale = g`` returns ``diag(sqrt(g)) P diag(sqrt(g))`` with the mean and the
    likelihood unchanged, in the batch functions and the streaming filter alike."""
    model, time_s, y, cov = track(d=4, n=20, missing=(0, 5))
    g = np.array([0.5, 2.0, 1.0, 4.0])
    plain, scaled = fuse(time_s, y, cov, model), fuse(time_s, y, cov, replace(model, cov_scale=g))
    np.testing.assert_array_equal(scaled.mean, plain.mean)
    assert scaled.log_likelihood == plain.log_likelihood
    root = np.sqrt(g)
    np.testing.assert_allclose(scaled.cov, root[:, None] * plain.cov * root[None, :], rtol=1e-15)
    live = CausalFilter(replace(model, cov_scale=g), model.dim)
    filtered = kalman_filter(time_s, y, cov, replace(model, cov_scale=g))
    for t in range(len(y)):
        frame = (None, None) if np.isnan(y[t]).any() else (y[t], cov[t])
        np.testing.assert_array_equal(live.update(time_s[t], *frame)[1], filtered.cov[t])


def test_log_prob_is_the_gaussian_log_density():
    model, time_s, y, cov = track(d=3, n=10, missing=())
    result = rts_smoother(time_s, y, cov, model)
    truth = y + 1e-3
    expected = [
        stats.multivariate_normal(m, c).logpdf(x)
        for m, c, x in zip(result.mean, result.cov, truth, strict=True)
    ]
    np.testing.assert_allclose(result.log_prob(truth), expected, rtol=1e-10)


def test_the_offset_widens_the_posterior_and_keeps_it_calibrated():
    """Tracks drawn from a model with an offset (beta > 0): the true position's squared
    Mahalanobis distance under the posterior is chi^2_d at any frame, so over independent
    tracks (one frame each) the 95 % ellipsoid covers 95 % within binomial error and a KS test
    accepts chi^2_d. The same data fused without the offset term is overconfident."""
    model = make_model(d=3, beta=1.0, seed=3)
    tracks = simulate_tracks(model, n_tracks=300, n_frames=30, seed=4, missing=0.1)
    no_offset = MotionModel(**{**model.to_dict(), "beta": 0.0})

    def distances(fuse, fused_model, frame):
        out = []
        for time_s, y, cov, truth in tracks:
            result = fuse(time_s, y, cov, fused_model)
            r = truth[frame] - result.mean[frame]
            out.append(r @ np.linalg.solve(result.cov[frame], r))
        return np.array(out)

    limit = stats.chi2(model.dim).ppf(0.95)
    half_width = 3.5 * math.sqrt(0.95 * 0.05 / len(tracks))
    for fuse, frame in ((kalman_filter, -1), (rts_smoother, 15)):
        calibrated = distances(fuse, model, frame)
        assert abs(np.mean(calibrated <= limit) - 0.95) < half_width
        assert stats.kstest(calibrated, stats.chi2(model.dim).cdf).pvalue > 1e-3
        assert np.mean(distances(fuse, no_offset, frame) <= limit) < 0.95 - half_width
    time_s, y, cov, _ = tracks[0]
    with_offset = kalman_filter(time_s, y, cov, model).cov
    without = kalman_filter(time_s, y, cov, no_offset).cov
    assert (
        np.diagonal(with_offset, axis1=1, axis2=2) > np.diagonal(without, axis1=1, axis2=2)
    ).all()


def test_bad_tracks_are_refused_with_the_argument_named():
    model, time_s, y, cov = track(d=3, n=6, missing=())
    partial = y.copy()
    partial[2, 1] = np.nan
    with pytest.raises(ValueError, match="row 2 is partly NaN"):
        kalman_filter(time_s, partial, cov, model)
    with pytest.raises(ValueError, match="time_s"):
        kalman_filter(time_s[::-1], y, cov, model)
    with pytest.raises(ValueError, match=r"observations: expected shape \(6, 3\)"):
        rts_smoother(time_s, y[:, :2], cov, model)
    with pytest.raises(ValueError, match="not positive definite"):
        kalman_filter(time_s, y, -cov * 1e3, model)
    live = CausalFilter(model, 3)
    with pytest.raises(ValueError, match="both or neither"):
        live.update(0.0, y[0])
    live.update(1.0)
    with pytest.raises(ValueError, match="increase strictly"):
        live.update(1.0)
    with pytest.raises(ValueError, match="d: the model has 3"):
        CausalFilter(model, 4)
