"""Smoothers that read no covariance, to compare the Kalman fusion with, and their tuning.

* the **1 euro filter** (Casiez, Roussel and Vogel, CHI 2012), causal: a first-order low-pass
  filter whose cutoff rises with the filtered speed. With ``dt`` the step between two time
  stamps and ``alpha(f) = 1 / (1 + 1 / (2 pi f dt))``::

      dx^_t = alpha(d_cutoff) (x_t - x^_{t-1}) / dt + (1 - alpha(d_cutoff)) dx^_{t-1}
      x^_t  = alpha(min_cutoff + beta |dx^_t|) x_t + (1 - alpha(...)) x^_{t-1}

  from ``x^_0 = x_0``, ``dx^_0 = 0``, per coordinate; the same arithmetic as the reference
  ``OneEuroFilter`` package (which, unlike this, ignores a first time stamp of exactly 0 and
  uses its nominal rate for the second frame). ``beta`` is in s/m for coordinates in metres.
* **Savitzky-Golay** smoothing (offline): a local polynomial fit over a centred window,
  :func:`scipy.signal.savgol_filter`. It assumes a constant frame rate (time stamps unused).

Both take complete tracks (no missing frame). The tuning functions pick the grid point with
the lowest mean joint error (:func:`mean_joint_error_m`) on validation tracks.
"""

from __future__ import annotations

import itertools
import math
from collections.abc import Callable, Mapping, Sequence

import numpy as np
from scipy.signal import savgol_filter

from handuq.topology import JOINT_DIM

__all__ = [
    "MEDIAPIPE_ONE_EURO",
    "ONE_EURO_GRID",
    "SAVGOL_GRID",
    "mean_joint_error_m",
    "one_euro_filter",
    "savgol_smooth",
    "tune_one_euro",
    "tune_savgol",
]

# MediaPipe's pose-landmark filter settings. MediaPipe filters landmarks divided by the
# object's size, so in metres its beta corresponds to 80 / hand size (m).
MEDIAPIPE_ONE_EURO: dict[str, float] = {"min_cutoff": 0.05, "beta": 80.0, "d_cutoff": 1.0}

ONE_EURO_GRID: dict[str, tuple[float, ...]] = {
    "min_cutoff": (0.05, 0.1, 0.3, 1.0, 3.0, 10.0),
    "beta": (0.0, 1.0, 10.0, 80.0, 300.0),
    "d_cutoff": (1.0,),
}
SAVGOL_GRID: dict[str, tuple[int, ...]] = {"window": (5, 9, 15, 21, 31), "order": (1, 2, 3)}


def one_euro_filter(
    time_s: np.ndarray,
    values: np.ndarray,
    min_cutoff: float = 1.0,
    beta: float = 0.0,
    d_cutoff: float = 1.0,
) -> np.ndarray:
    """The 1 euro filter (module docstring) of ``values (T, d)`` at ``time_s (T,)`` (strictly
    increasing, s); cutoffs in Hz. Returns ``(T, d)``, float64."""
    time_s, values = _check_track(time_s, values)
    if not (min_cutoff > 0 and d_cutoff > 0 and beta >= 0):
        raise ValueError(
            f"expected min_cutoff > 0, d_cutoff > 0, beta >= 0; got {min_cutoff}, {d_cutoff}, "
            f"{beta}"
        )
    out = np.empty_like(values)
    if not len(values):
        return out
    x_hat = out[0] = values[0]
    dx_hat = np.zeros(values.shape[1])
    for t in range(1, len(values)):
        rate = 1.0 / (time_s[t] - time_s[t - 1])
        a_d = _alpha(d_cutoff, rate)
        dx_hat = a_d * ((values[t] - x_hat) * rate) + (1.0 - a_d) * dx_hat
        a_x = _alpha(min_cutoff + beta * np.abs(dx_hat), rate)
        x_hat = out[t] = a_x * values[t] + (1.0 - a_x) * x_hat
    return out


def _alpha(cutoff_hz: float | np.ndarray, rate_hz: float) -> float | np.ndarray:
    """The smoothing factor of a first-order low-pass at ``cutoff_hz``, sampled at ``rate_hz``."""
    return 1.0 / (1.0 + (1.0 / (2.0 * math.pi * cutoff_hz)) / (1.0 / rate_hz))


def savgol_smooth(values: np.ndarray, window: int, order: int) -> np.ndarray:
    """Savitzky-Golay smoothing of ``values (T, d)`` along time: a polynomial of degree
    ``order`` over ``window`` frames (odd). A track shorter than the window uses the longest
    odd window that fits, and a degree below it (one frame comes back unchanged)."""
    values = np.asarray(values, dtype=np.float64)
    if values.ndim != 2 or not np.isfinite(values).all():
        raise ValueError(f"values: expected finite (T, d), got shape {values.shape}")
    if window < 1 or window % 2 == 0 or not 0 <= order < window:
        raise ValueError(
            f"expected an odd window >= 1 and 0 <= order < window, got {window}, {order}"
        )
    n = len(values)
    if n < window:
        window = n if n % 2 else n - 1
        order = min(order, window - 1)
    if window <= 1:
        return values.copy()
    return savgol_filter(values, window, order, axis=0)


def mean_joint_error_m(truth: np.ndarray, estimate: np.ndarray) -> float:
    """The mean Euclidean error (m) over the points of ``(T, d)`` tracks read as ``(T, d/3, 3)``
    (the wrist-relative hand: 20 joints)."""
    return float(_joint_errors_m(truth, estimate).mean())


def _joint_errors_m(truth: np.ndarray, estimate: np.ndarray) -> np.ndarray:
    truth = np.asarray(truth, dtype=np.float64)
    estimate = np.asarray(estimate, dtype=np.float64)
    if truth.shape != estimate.shape or truth.ndim != 2 or truth.shape[1] % JOINT_DIM:
        raise ValueError(
            f"truth and estimate: expected equal shapes (T, 3K), got {truth.shape} and "
            f"{estimate.shape}"
        )
    return np.linalg.norm((estimate - truth).reshape(len(truth), -1, JOINT_DIM), axis=-1)


def tune_one_euro(
    sequences: Sequence[tuple[np.ndarray, np.ndarray, np.ndarray]],
    grid: Mapping[str, Sequence[float]] = ONE_EURO_GRID,
) -> tuple[dict[str, float], float]:
    """The 1 euro settings of ``grid`` (``min_cutoff``, ``beta``, ``d_cutoff`` values, all
    combinations) with the lowest mean joint error on ``sequences`` of ``(time_s (T,),
    observations (T, d), truth (T, d))``; returns ``(settings, mean_error_m)``."""
    points = _grid_points(grid, ("min_cutoff", "beta", "d_cutoff"))
    return _tune(sequences, points, lambda time_s, y, kw: one_euro_filter(time_s, y, **kw))


def tune_savgol(
    sequences: Sequence[tuple[np.ndarray, np.ndarray, np.ndarray]],
    grid: Mapping[str, Sequence[int]] = SAVGOL_GRID,
) -> tuple[dict[str, float], float]:
    """The Savitzky-Golay ``window`` and ``order`` of ``grid`` (the pairs with ``order <
    window``) with the lowest mean joint error on ``sequences`` as :func:`tune_one_euro`'s."""
    points = [kw for kw in _grid_points(grid, ("window", "order")) if kw["order"] < kw["window"]]
    return _tune(sequences, points, lambda _, y, kw: savgol_smooth(y, **kw))


def _grid_points(grid: Mapping[str, Sequence[float]], names: tuple[str, ...]) -> list[dict]:
    if sorted(grid) != sorted(names):
        raise ValueError(f"grid: expected the keys {sorted(names)}, got {sorted(grid)}")
    return [
        dict(zip(names, point, strict=True))
        for point in itertools.product(*(grid[n] for n in names))
    ]


def _tune(
    sequences: Sequence[tuple[np.ndarray, np.ndarray, np.ndarray]],
    points: list[dict],
    smooth: Callable[[np.ndarray, np.ndarray, dict], np.ndarray],
) -> tuple[dict, float]:
    """The grid point whose ``smooth(time_s, observations, point)`` has the lowest mean joint
    error over all the frames of ``sequences``, and that error (m)."""
    if not sequences:
        raise ValueError("sequences: expected at least one (time_s, observations, truth) track")
    if not points:
        raise ValueError("grid: expected at least one valid setting")
    scored = []
    for point in points:
        errors = [_joint_errors_m(x, smooth(t, y, point)).ravel() for t, y, x in sequences]
        scored.append((float(np.concatenate(errors).mean()), point))
    error, point = min(scored, key=lambda pair: pair[0])
    return point, error


def _check_track(time_s: np.ndarray, values: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    time_s = np.asarray(time_s, dtype=np.float64)
    values = np.asarray(values, dtype=np.float64)
    if time_s.ndim != 1 or values.ndim != 2 or len(values) != len(time_s):
        raise ValueError(
            f"expected time_s (T,) and values (T, d), got {time_s.shape} and {values.shape}"
        )
    if not np.isfinite(time_s).all() or (np.diff(time_s) <= 0).any():
        raise ValueError("time_s: expected finite, strictly increasing time stamps")
    if not np.isfinite(values).all():
        raise ValueError("values: expected finite values (a complete track)")
    return time_s, values
