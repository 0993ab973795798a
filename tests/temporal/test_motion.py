"""The model's parameters (validation, JSON), the wrist-relative observation, and the fits:
the acceleration noise recovered on trajectories drawn from the model, the observation model
as accurate as its own generating parameters and calibrated by its one scale."""

from __future__ import annotations

import json
from dataclasses import replace

import numpy as np
import pytest
from scipy import stats

from handuq.temporal.kalman import kalman_filter, rts_smoother
from handuq.temporal.motion import (
    MotionModel,
    fit_acceleration_noise,
    fit_observation_model,
    wrist_relative,
)
from handuq.topology import NUM_JOINTS, ROOT_JOINT

from . import random_spd, simulate_tracks

# simulate_tracks' obs_cov has the mean 1e-5 E[U(0.3, 3)] (I + 0.3 I): the fit's Rbar
MEAN_OBS_COV_M2 = 1e-5 * 1.65 * 1.3


def make_model(d: int = 3, beta: float = 0.8, seed: int = 0) -> MotionModel:
    rng = np.random.default_rng(seed)
    return MotionModel(rng.uniform(0.5, 2.0, d), 1.3, beta, 0.15, MEAN_OBS_COV_M2 * np.eye(d), 0.2)


def test_json_round_trip():
    model = make_model()
    data = json.loads(json.dumps(model.to_dict()))
    assert isinstance(data["rbar_m2"][0][0], float) and isinstance(data["s"], float)
    again = MotionModel.from_dict(data)
    np.testing.assert_array_equal(again.q_m2_s3, model.q_m2_s3)
    np.testing.assert_array_equal(again.rbar_m2, model.rbar_m2)
    assert again.to_dict() == model.to_dict()
    assert again.dim == 3 and not again.q_m2_s3.flags.writeable
    np.testing.assert_array_equal(again.cov_scale, np.ones(3))  # the default
    del data["cov_scale"]
    np.testing.assert_array_equal(MotionModel.from_dict(data).cov_scale, np.ones(3))


@pytest.mark.parametrize(
    "change, message",
    [
        ({"q_m2_s3": [[1.0, 1.0, 1.0]]}, "q_m2_s3: expected a non-empty 1-d array"),
        ({"q_m2_s3": [1.0, -1.0, 1.0]}, "q_m2_s3: expected positive"),
        ({"q_m2_s3": [1.0, float("nan"), 1.0]}, "q_m2_s3: expected finite"),
        ({"q_m2_s3": "1 2 3"}, "q_m2_s3: expected numbers"),
        ({"s": 0.0}, "s: expected a finite number > 0"),
        ({"s": "1.0"}, "s: expected a number, got str"),
        ({"beta": -0.1}, "beta: expected a finite number >= 0"),
        ({"tau_s": float("inf")}, "tau_s: expected a finite number > 0"),
        ({"sigma_v0_m_s": True}, "sigma_v0_m_s: expected a number, got bool"),
        ({"rbar_m2": np.eye(2).tolist()}, r"rbar_m2: expected shape \(3, 3\)"),
        ({"rbar_m2": [[1, 2, 0], [0, 1, 0], [0, 0, 1]]}, "rbar_m2: expected a symmetric"),
        ({"rbar_m2": (-np.eye(3)).tolist()}, "rbar_m2: expected a positive definite"),
        ({"rbar_m2": [[1, 0], [0, 1, 0]]}, "rbar_m2: expected a 2-d array"),
        ({"extra": 1.0}, r"unknown fields \['extra'\]"),
        ({"cov_scale": [1.0, 0.0, 1.0]}, r"cov_scale: expected 3 positive values"),
        ({"cov_scale": [1.0, 1.0]}, r"cov_scale: expected 3 positive values, got shape \(2,\)"),
    ],
)
def test_from_dict_names_the_broken_field(change, message):
    data = {**make_model().to_dict(), **change}
    with pytest.raises(ValueError, match=message):
        MotionModel.from_dict(data)


def test_from_dict_refuses_a_missing_field_and_a_non_mapping():
    data = make_model().to_dict()
    del data["tau_s"]
    with pytest.raises(ValueError, match=r"missing fields \['tau_s'\]"):
        MotionModel.from_dict(data)
    with pytest.raises(ValueError, match="expected a mapping, got list"):
        MotionModel.from_dict([1, 2])


def test_wrist_relative_is_the_linear_map_of_the_joints():
    rng = np.random.default_rng(0)
    joints = rng.normal(size=(4, NUM_JOINTS, 3))
    cov = np.stack([random_spd(rng, 3 * NUM_JOINTS, 1e-5) for _ in range(4)])
    observations, obs_cov = wrist_relative(joints, cov)
    others = [k for k in range(NUM_JOINTS) if k != ROOT_JOINT]
    np.testing.assert_allclose(
        observations, (joints[:, others] - joints[:, [ROOT_JOINT]]).reshape(4, -1), atol=1e-15
    )
    # covariance by blocks: Cov(x_i - x_0, x_j - x_0) = C_ij - C_i0 - C_0j + C_00
    blocks = cov.reshape(4, NUM_JOINTS, 3, NUM_JOINTS, 3)
    root = ROOT_JOINT
    expected = (
        blocks[:, others][:, :, :, others]
        - blocks[:, others][:, :, :, [root]]
        - blocks[:, [root]][:, :, :, others]
        + blocks[:, [root]][:, :, :, [root]]
    )
    np.testing.assert_allclose(obs_cov, expected.reshape(4, 60, 60), rtol=1e-12, atol=1e-18)
    with pytest.raises(ValueError, match="joints_m: expected shape"):
        wrist_relative(joints[:, :20], cov)


def test_acceleration_noise_is_recovered_within_sampling_error():
    """``n q_hat / q ~ chi^2_n`` exactly for trajectories from the model (variable steps)."""
    model = make_model(d=4)
    tracks = simulate_tracks(model, n_tracks=20, n_frames=100, seed=5)
    q_hat = fit_acceleration_noise([(time_s, truth) for time_s, _, _, truth in tracks])
    n = sum(len(truth) - 2 for *_, truth in tracks)
    statistic = n * q_hat / model.q_m2_s3
    p_values = 2 * np.minimum(stats.chi2(n).cdf(statistic), stats.chi2(n).sf(statistic))
    assert (p_values > 1e-3).all(), (q_hat / model.q_m2_s3, p_values)
    assert np.abs(q_hat / model.q_m2_s3 - 1).max() < 4 * np.sqrt(2 / n)


def integrated_brownian(q_m2_s3: float, n_coords: int, n_frames: int, rng) -> tuple:
    """``(time_s (T,), truth (T, n_coords))``: white-noise acceleration of density ``q`` in every
    coordinate, exact steps of 1/60 to 1/20 s (the model's (p, v) part, vectorised)."""
    time_s = np.cumsum(rng.uniform(1 / 60, 1 / 20, n_frames))
    p, v = np.zeros(n_coords), rng.normal(size=n_coords)
    truth = np.empty((n_frames, n_coords))
    for t, dt in enumerate(np.diff(time_s, prepend=time_s[0])):
        n1, n2 = rng.normal(size=(2, n_coords)) * np.sqrt(q_m2_s3)
        p = p + dt * v + np.sqrt(dt**3 / 3) * n1
        v = v + np.sqrt(dt) * (np.sqrt(3) / 2 * n1 + 0.5 * n2)
        truth[t] = p
    return time_s, truth


def test_acceleration_noise_estimate_has_the_maximum_likelihood_spread():
    """Over many coordinates of equal ``q`` (each one replication), ``n q_hat / q`` has the
    variance ``2 n`` of chi^2_n: the Cramer-Rao bound. Unbiased but less efficient estimators
    (the second differences' correlation or the steps' lengths ignored) spread more."""
    rng = np.random.default_rng(8)
    tracks = [integrated_brownian(1.5, 8000, 60, rng) for _ in range(4)]
    n = sum(len(t) - 2 for t, _ in tracks)
    scaled = n * fit_acceleration_noise(tracks) / 1.5
    assert abs(scaled.mean() / n - 1) < 4 * np.sqrt(2 / n / scaled.size)
    assert abs(scaled.var() / (2 * n) - 1) < 4 * np.sqrt(2 / scaled.size)


def test_acceleration_noise_refuses_short_or_unordered_tracks():
    with pytest.raises(ValueError, match="at least 3 frames"):
        fit_acceleration_noise([(np.array([0.0, 0.1]), np.zeros((2, 3)))])
    with pytest.raises(ValueError, match="strictly increasing"):
        fit_acceleration_noise([(np.array([0.0, 0.2, 0.1]), np.zeros((3, 3)))])
    with pytest.raises(ValueError, match="expected at least one"):
        fit_acceleration_noise([])


def mean_point_error(model, tracks, fuse):
    """The fused mean's mean Euclidean error over all frames (one 3-d point a frame)."""
    errors = [np.linalg.norm(fuse(t, y, c, model).mean - x, axis=1) for t, y, c, x in tracks]
    return np.nanmean(np.concatenate(errors))


def point_coverage(model, tracks, fuse, mass=0.95):
    """The share of frames whose true 3-d point lies in the posterior's ``mass`` ellipsoid."""
    inside = []
    for t, y, c, x in tracks:
        fused = fuse(t, y, c, model)
        for k in np.flatnonzero(~np.isnan(fused.mean).any(axis=1)):
            r = x[k] - fused.mean[k]
            inside.append(r @ np.linalg.solve(fused.cov[k], r) <= stats.chi2.ppf(mass, len(r)))
    return np.mean(inside)


@pytest.mark.parametrize("mode, fuse", [("causal", kalman_filter), ("offline", rts_smoother)])
def test_observation_model_fit_finds_the_best_mean_and_calibrates_the_scale(mode, fuse):
    """On tracks drawn from a model with an offset, given a q ten times too large, the fit's
    fused mean is as close to the truth as the generating model's (the optimal one, up to the
    search's tolerance), closer than the observations, and its one scale brings q back to the
    generating one (within sampling error) and the 95 % coverage to 0.95 on the validation
    tracks (exactly, up to one point) and on fresh ones (within sampling error)."""
    model = make_model(d=3)
    tracks = simulate_tracks(model, n_tracks=20, n_frames=60, seed=6, missing=0.05)
    fitted = fit_observation_model(tracks, 10 * model.q_m2_s3, mode=mode, sigma_v0_m_s=0.2)
    best = mean_point_error(fitted, tracks, fuse)
    assert best <= mean_point_error(model, tracks, fuse) * 1.005
    observed = np.nanmean(np.concatenate([np.linalg.norm(y - x, axis=1) for _, y, _, x in tracks]))
    assert best < 0.95 * observed
    ratio = fitted.q_m2_s3 / model.q_m2_s3
    np.testing.assert_allclose(ratio, ratio[0], rtol=1e-12)  # one scale for every noise
    assert 0.6 < ratio[0] < 1.6
    assert point_coverage(fitted, tracks, fuse) == pytest.approx(0.95, abs=1.5 / 1140)
    fresh = simulate_tracks(model, n_tracks=40, n_frames=60, seed=8)
    assert 0.92 <= point_coverage(fitted, fresh, fuse) <= 0.98
    seen = np.concatenate([c[~np.isnan(y).any(axis=1)] for _, y, c, _ in tracks])
    np.testing.assert_allclose(fitted.rbar_m2, seen.mean(axis=0), rtol=1e-12)


def test_cov_scale_calibrates_each_point():
    """Two 3-d points whose stated covariance is right for the first and 4x too small for the
    second: one scale cannot cover both; the fit's ``cov_scale`` brings each point's 95 %
    coverage on fresh tracks within sampling error of 0.95 (without it the first point's is
    above 0.99 and the second's below 0.93), and scales the second point about 4x more."""
    model = make_model(d=6, beta=0.0)

    def understated(tracks):
        out = []
        for t, y, c, x in tracks:
            c = c.copy()
            c[:, 3:, :] /= 2.0
            c[:, :, 3:] /= 2.0  # the second point's variances 4x too small
            out.append((t, y, c, x))
        return out

    tracks = understated(simulate_tracks(model, n_tracks=30, n_frames=60, seed=11))
    fitted = fit_observation_model(tracks, model.q_m2_s3, mode="offline")
    assert 2.0 < fitted.cov_scale[3] / fitted.cov_scale[0] < 8.0
    np.testing.assert_array_equal(fitted.cov_scale[:3], fitted.cov_scale[0])
    fresh = understated(simulate_tracks(model, n_tracks=40, n_frames=60, seed=12))

    def per_point(model):
        inside = []
        for t, y, c, x in fresh:
            fused = rts_smoother(t, y, c, model)
            for k in range(len(t)):
                r = (x[k] - fused.mean[k]).reshape(2, 3)
                blocks = (fused.cov[k][:3, :3], fused.cov[k][3:, 3:])
                inside.append([ri @ np.linalg.solve(b, ri) <= stats.chi2.ppf(0.95, 3)
                               for ri, b in zip(r, blocks, strict=True)])  # fmt: skip
        return np.mean(inside, axis=0)

    for share in per_point(fitted):
        assert 0.92 <= share <= 0.98
    first, second = per_point(replace(fitted, cov_scale=None))
    assert first > 0.99 and second < 0.93


def test_observation_model_fit_defaults_and_errors():
    model = make_model(d=2, beta=0.0)
    tracks = simulate_tracks(model, n_tracks=4, n_frames=30, seed=7)
    fitted = fit_observation_model(tracks, model.q_m2_s3, mode="causal", point_dim=1)
    speeds = np.concatenate([np.diff(x, axis=0) / np.diff(t)[:, None] for t, _, _, x in tracks])
    scale = fitted.q_m2_s3[0] / model.q_m2_s3[0]  # the calibration's one factor
    assert fitted.sigma_v0_m_s == pytest.approx(np.sqrt(scale * np.mean(speeds**2)))
    with pytest.raises(ValueError, match="unknown fusion mode 'live'; valid: causal, offline"):
        fit_observation_model(tracks, model.q_m2_s3, mode="live")
    with pytest.raises(ValueError, match=r"sequences\[0\]: expected observations"):
        fit_observation_model([(t, y[:, :1], c, x) for t, y, c, x in tracks], model.q_m2_s3)
    with pytest.raises(ValueError, match="point_dim: 2 coordinates do not split into points of 3"):
        fit_observation_model(tracks, model.q_m2_s3)
    with pytest.raises(ValueError, match=r"coverage: expected a share in \(0, 1\), got 1.0"):
        fit_observation_model(tracks, model.q_m2_s3, point_dim=1, coverage=1.0)
