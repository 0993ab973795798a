"""The covariance-free baselines: the 1 euro filter against the reference ``OneEuroFilter``
package, Savitzky-Golay against scipy (and on short tracks), and the grid tuning."""

from __future__ import annotations

import numpy as np
import pytest
from OneEuroFilter import OneEuroFilter
from scipy.signal import savgol_filter

from handuq.temporal.baselines import (
    MEDIAPIPE_ONE_EURO,
    mean_joint_error_m,
    one_euro_filter,
    savgol_smooth,
    tune_one_euro,
    tune_savgol,
)


def noisy_tracks(n_tracks: int = 3, n_frames: int = 80, d: int = 6, seed: int = 0):
    """``(time_s, observations, truth)``: smooth sinusoids (m) sampled at a variable rate
    (1/60 to 1/20 s, from 0.5 s: the reference package ignores a first stamp of 0) + noise."""
    rng = np.random.default_rng(seed)
    tracks = []
    for _ in range(n_tracks):
        time_s = 0.5 + np.cumsum(rng.uniform(1 / 60, 1 / 20, n_frames))
        phase, freq = rng.uniform(0, 2 * np.pi, d), rng.uniform(0.1, 0.5, d)
        truth = 0.05 * np.sin(2 * np.pi * freq * time_s[:, None] + phase)
        tracks.append((time_s, truth + rng.normal(size=truth.shape) * 0.004, truth))
    return tracks


@pytest.mark.parametrize(
    "settings",
    [MEDIAPIPE_ONE_EURO, {"min_cutoff": 1.0, "beta": 0.0, "d_cutoff": 1.0},
     {"min_cutoff": 0.3, "beta": 10.0, "d_cutoff": 2.5}],
)  # fmt: skip
def test_one_euro_matches_the_reference_package(settings):
    time_s, values, _ = noisy_tracks(n_tracks=1)[0]
    ours = one_euro_filter(time_s, values, **settings)
    for j in range(values.shape[1]):
        reference = OneEuroFilter(
            freq=30.0,
            mincutoff=settings["min_cutoff"],
            beta=settings["beta"],
            dcutoff=settings["d_cutoff"],
        )
        expected = [
            reference(float(x), float(t)) for t, x in zip(time_s, values[:, j], strict=True)
        ]
        np.testing.assert_array_equal(ours[:, j], expected)


def test_mediapipe_settings():
    assert MEDIAPIPE_ONE_EURO == {"min_cutoff": 0.05, "beta": 80.0, "d_cutoff": 1.0}


def test_one_euro_refuses_bad_input():
    time_s, values, _ = noisy_tracks(n_tracks=1)[0]
    gappy = values.copy()
    gappy[3] = np.nan
    with pytest.raises(ValueError, match="complete track"):
        one_euro_filter(time_s, gappy)
    with pytest.raises(ValueError, match="strictly increasing"):
        one_euro_filter(time_s[::-1], values)
    with pytest.raises(ValueError, match="min_cutoff > 0"):
        one_euro_filter(time_s, values, min_cutoff=0.0)


def test_savgol_matches_scipy_and_handles_short_tracks():
    _, values, _ = noisy_tracks(n_tracks=1)[0]
    np.testing.assert_array_equal(savgol_smooth(values, 9, 3), savgol_filter(values, 9, 3, axis=0))
    short = values[:4]  # shorter than the window: the longest odd window that fits, 3
    np.testing.assert_array_equal(savgol_smooth(short, 9, 3), savgol_filter(short, 3, 2, axis=0))
    np.testing.assert_array_equal(savgol_smooth(values[:2], 9, 2), values[:2])
    np.testing.assert_array_equal(savgol_smooth(values[:1], 5, 2), values[:1])
    with pytest.raises(ValueError, match="odd window"):
        savgol_smooth(values, 8, 2)


def test_mean_joint_error_is_per_point_euclidean():
    rng = np.random.default_rng(1)
    truth, estimate = rng.normal(size=(2, 5, 60))
    expected = np.mean(
        [np.linalg.norm(estimate[t, 3 * k : 3 * k + 3] - truth[t, 3 * k : 3 * k + 3])
         for t in range(5) for k in range(20)]
    )  # fmt: skip
    assert mean_joint_error_m(truth, estimate) == pytest.approx(expected, rel=1e-12)
    with pytest.raises(ValueError, match=r"\(T, 3K\)"):
        mean_joint_error_m(truth[:, :59], estimate[:, :59])


def pooled_error(tracks, smooth) -> float:
    truth = np.concatenate([x for *_, x in tracks])
    return mean_joint_error_m(truth, np.concatenate([smooth(t, y) for t, y, _ in tracks]))


def test_tuning_picks_the_grid_point_with_the_lowest_error():
    tracks = noisy_tracks()
    grid = {"min_cutoff": (0.3, 1.0, 10.0), "beta": (0.0, 20.0, 80.0), "d_cutoff": (1.0,)}
    settings, error = tune_one_euro(tracks, grid)
    brute = {
        (c, b): pooled_error(tracks, lambda t, y, c=c, b=b: one_euro_filter(t, y, c, b, 1.0))
        for c in grid["min_cutoff"]
        for b in grid["beta"]
    }
    assert error == pytest.approx(min(brute.values()), rel=1e-12)
    assert brute[settings["min_cutoff"], settings["beta"]] == pytest.approx(error, rel=1e-12)
    raw = pooled_error(tracks, lambda t, y: y)
    assert error < 0.9 * raw

    settings, error = tune_savgol(tracks, {"window": (3, 7, 15), "order": (1, 2, 5)})
    brute = {
        (w, o): pooled_error(tracks, lambda t, y, w=w, o=o: savgol_smooth(y, w, o))
        for w in (3, 7, 15)
        for o in (1, 2, 5)
        if o < w
    }
    assert error == pytest.approx(min(brute.values()), rel=1e-12)
    assert settings == dict(zip(("window", "order"), min(brute, key=brute.get), strict=True))
    assert error < 0.9 * raw
    with pytest.raises(ValueError, match="grid: expected the keys"):
        tune_savgol(tracks, {"window": (5,)})
