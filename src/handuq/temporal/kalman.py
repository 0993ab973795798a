"""Kalman fusion of a hand track: the causal filter, its streaming form and the offline smoother.

Convention:
    A track is ``T`` frames of ``d`` coordinates (``d = 60``: the wrist-relative hand of
    :func:`handuq.temporal.motion.wrist_relative`; any ``d`` works) with time stamps
    ``time_s (T,)`` in seconds, strictly increasing (any frame rate, variable too). Frame ``t``
    has an observation ``y_t (d,)`` (m) with covariance ``R_t (d, d)`` (m^2), or none: a NaN
    row in the batch functions, ``None`` in :class:`CausalFilter`. All maths is float64.

The model (the parameters are a :class:`handuq.temporal.motion.MotionModel`): the state is
``x_t = [p_t, v_t, b_t]`` in ``R^{3d}``, the position (m), its velocity (m/s) and a persistent
offset of the network's error (m), the part of the error shared by consecutive frames. With
``dt`` the step between two time stamps and ``a = exp(-dt / tau_s)``::

    p' = p + dt v + w_p,   v' = v + w_v       white-noise acceleration, per coordinate j:
                                              Cov[(w_p, w_v)_j] = q_j [[dt^3/3, dt^2/2],
                                                                       [dt^2/2, dt    ]]
    b' = a b + u,          u ~ N(0, (1 - a^2) beta Rbar)          Ornstein-Uhlenbeck offset
    y  = p + b + e,        e ~ N(0, s R_t)

that is ``F = [[I, dt I, 0], [0, I, 0], [0, 0, a I]]``, ``H = [I, 0, I]``. ``beta = 0``
removes the offset (``b`` stays 0); its stationary law is ``N(0, beta Rbar)``.

The start (a diffuse position): at the first observed frame ``t0`` the position has a flat
prior, ``v ~ N(0, sigma_v0^2 I)`` and ``b ~ N(0, beta Rbar)``. Conditioning on ``y_t0`` gives
the exact posterior (``p = y - b - e``, and ``b`` is not informed while ``p`` is flat)::

    mean [y_t0, 0, 0],   cov [[s R_t0 + beta Rbar, 0, -beta Rbar],
                              [0, sigma_v0^2 I, 0],
                              [-beta Rbar, 0, beta Rbar]]

which is the filter's state at ``t0``. Frames before ``t0`` have no posterior (NaN). The
log-likelihood is the sum of the innovation log-densities ``log N(r_t; 0, S_t)`` of the
observed frames after ``t0`` (the diffuse log-likelihood: ``y_t0`` only places the prior).

The posterior covariance returned is ``diag(sqrt(g)) P diag(sqrt(g))``, ``g`` the model's
``cov_scale`` (a recalibration per coordinate, fitted on validation; ones return ``P``); the
mean, the gains and the likelihood do not depend on it.

Cost, with the state covariance ``P (3d, 3d)`` held whole: ``F P F^T`` is done as row and
column block operations (``P[p] += dt P[v]``, ``P[b] *= a``, the same on the columns) and ``Q``
is added on three diagonals and the ``b`` block, ``O(d^2)``; the update reads
``U = H P = P[p] + P[b] (d, 3d)``, ``S = U[:, p] + U[:, b] + s R_t`` and uses one Cholesky
``S = L L^T`` and the inverse of ``L`` (LAPACK ``dtrtri``: OpenBLAS's threaded triangular
solves stall on a loaded machine, its small products do not)::

    W = L^-1 U,   z = L^-1 r,   x += W^T z,   P -= W^T W,
    log N(r; 0, S) = -|z|^2 / 2 - sum_i log L_ii - d log(2 pi) / 2

so one frame is ``O(d^3)`` (``W^T W``: ``9 d^3`` multiply-adds) with no product by ``F``.

The smoother returns the Rauch-Tung-Striebel (fixed-interval) posterior, computed in the
modified Bryson-Frazier form (Bierman 1977), which needs no inverse of the predicted
covariance (singular when ``beta = 0``) and a third of RTS's flops. With the gain
``K_t = U_t^T S_t^-1``, ``C_t = I - K_t H`` and the adjoints ``lam (3d,)``, ``Lam (3d, 3d)``
zero at the last frame, going backwards::

    observed t:  lam~ = lam^ - H^T (K^T lam^ + S^-1 r),   Lam~ = C^T Lam^ C + H^T S^-1 H
    missing t:   lam~ = lam^,                             Lam~ = Lam^
    then         lam^_{t-1} = F_t^T lam~,   Lam^_{t-1} = F_t^T Lam~ F_t   (F_t: from t-1 to t)
    posterior    x_t|T = x_t|t - P_t|t lam^_t,   P_t|T = P_t|t - P_t|t Lam^_t P_t|t

(only the ``p`` rows of ``P_t|t`` are kept, ``7 d^2`` floats a frame in all).
"""

from __future__ import annotations

import functools
import math
from collections.abc import Callable
from dataclasses import dataclass
from typing import Protocol, TypeVar

import numpy as np
from scipy.linalg import lapack  # LAPACK itself: scipy.linalg's checks cost more at d = 60
from threadpoolctl import ThreadpoolController

__all__ = ["CausalFilter", "FusionResult", "StateSpaceModel", "kalman_filter", "rts_smoother"]

_LOG_2PI = math.log(2.0 * math.pi)
_THREADS = ThreadpoolController()
_F = TypeVar("_F", bound=Callable)


def one_blas_thread(function: _F) -> _F:
    """Run ``function`` with BLAS limited to one thread: at ``d = 60`` the products are too
    small to share, and threads only wait on each other (measured: 10.4 against 0.47 ms a
    frame of :meth:`CausalFilter.update` with the other core busy; ``benchmarks/
    RESULTS_fusion.md``). Entering the limit costs about 0.02 ms."""

    @functools.wraps(function)
    def limited(*args: object, **kwargs: object) -> object:
        with _THREADS.limit(limits=1, user_api="blas"):
            return function(*args, **kwargs)

    return limited  # type: ignore[return-value]


class StateSpaceModel(Protocol):
    """What the filter reads from a model: :class:`handuq.temporal.motion.MotionModel`."""

    @property
    def q_m2_s3(self) -> np.ndarray: ...  # (d,) acceleration noise densities

    @property
    def s(self) -> float: ...  # scale of R_t

    @property
    def beta(self) -> float: ...  # offset variance, in units of Rbar

    @property
    def tau_s(self) -> float: ...  # offset correlation time

    @property
    def rbar_m2(self) -> np.ndarray: ...  # (d, d) reference covariance

    @property
    def sigma_v0_m_s(self) -> float: ...  # prior velocity standard deviation

    @property
    def cov_scale(self) -> np.ndarray: ...  # (d,) factors of the posterior covariance written


@dataclass(frozen=True, eq=False)
class FusionResult:
    """The fused posterior of the position ``p_t`` at every frame of a track.

    Attributes:
        mean: ``(T, d)`` posterior mean (m); NaN before the first observed frame.
        cov: ``(T, d, d)`` posterior covariance (m^2); NaN there too.
        log_likelihood: the diffuse log-likelihood of the observations (nats; module docstring).
    """

    mean: np.ndarray
    cov: np.ndarray
    log_likelihood: float

    def log_prob(self, truth: np.ndarray) -> np.ndarray:
        """``log N(truth_t; mean_t, cov_t)`` per frame, ``(T,)`` nats, of ``truth (T, d)`` (m);
        NaN where there is no posterior."""
        truth = np.asarray(truth, dtype=np.float64)
        if truth.shape != self.mean.shape:
            raise ValueError(f"truth: expected shape {self.mean.shape}, got {truth.shape}")
        out = np.full(len(truth), np.nan)
        for t in np.flatnonzero(~np.isnan(self.mean).any(axis=1)):
            chol, info = lapack.dpotrf(self.cov[t], lower=1, clean=1)
            if info:
                raise ValueError(f"cov[{t}]: not positive definite")
            z = lapack.dtrtrs(chol, truth[t] - self.mean[t], lower=1)[0]
            log_det = np.log(np.diag(chol)).sum()
            out[t] = -0.5 * (z @ z + len(z) * _LOG_2PI) - log_det
        return out


@dataclass(frozen=True)
class _Gain:
    """What the smoother needs of one update: ``K^T (d, 3d)``, ``S^-1 (d, d)``, ``r (d,)``."""

    gain_t: np.ndarray
    s_inv: np.ndarray
    innovation: np.ndarray


class CausalFilter:
    """The causal filter one frame at a time, for live use: ``update`` returns exactly the
    numbers :func:`kalman_filter` gives for that frame (the batch function runs this class).

    Args:
        model: the parameters (:class:`handuq.temporal.motion.MotionModel`).
        d: the number of coordinates; must match the model's.

    Attributes:
        log_likelihood: the diffuse log-likelihood of the observations so far (nats).
    """

    def __init__(self, model: StateSpaceModel, d: int) -> None:
        if model.q_m2_s3.shape != (d,):
            raise ValueError(f"d: the model has {model.q_m2_s3.shape[0]} coordinates, got {d}")
        self.model = model
        self.d = d
        self.log_likelihood = 0.0
        self._time_s: float | None = None
        self._mean: np.ndarray | None = None  # (3d,) state mean
        self._cov: np.ndarray | None = None  # (3d, 3d) state covariance
        self._p, self._v, self._b = slice(0, d), slice(d, 2 * d), slice(2 * d, 3 * d)
        n = 3 * d + 1  # the step between diagonal entries of the flattened P
        self._pp, self._vv = slice(0, d * n, n), slice(d * n, 2 * d * n, n)
        self._pv, self._vp = slice(d, d + d * n, n), slice(3 * d * d, 3 * d * d + d * n, n)

    @one_blas_thread
    def update(
        self,
        time_s: float,
        observation: np.ndarray | None = None,
        obs_cov: np.ndarray | None = None,
    ) -> tuple[np.ndarray, np.ndarray]:
        """Take frame ``time_s`` with ``observation (d,)`` (m) and ``obs_cov (d, d)`` (m^2), or
        neither (a missing frame: predict only). Returns the posterior ``mean (d,)`` and
        ``cov (d, d)`` of the position, NaN before the first observation."""
        time_s = float(time_s)
        if not math.isfinite(time_s):
            raise ValueError(f"time_s: expected a finite time stamp, got {time_s}")
        if (observation is None) != (obs_cov is None):
            raise ValueError("observation and obs_cov: give both or neither")
        y = cov = None
        if observation is not None:
            y = np.asarray(observation, dtype=np.float64)
            cov = np.asarray(obs_cov, dtype=np.float64)
            _check_shape("observation", y, (self.d,))
            _check_shape("obs_cov", cov, (self.d, self.d))
            if not (np.isfinite(y).all() and np.isfinite(cov).all()):
                raise ValueError("observation and obs_cov: expected finite values")
        self._step(time_s, y, cov, keep_gain=False)
        return self._position()

    def _position(self) -> tuple[np.ndarray, np.ndarray]:
        if self._mean is None:
            return np.full(self.d, np.nan), np.full((self.d, self.d), np.nan)
        return self._mean[self._p].copy(), self._cov[self._p, self._p] * _outer_scale(self.model)

    def _step(
        self, time_s: float, y: np.ndarray | None, obs_cov: np.ndarray | None, keep_gain: bool
    ) -> _Gain | None:
        """Advance to ``time_s`` and take ``y`` if given; the update's gain if ``keep_gain``."""
        if self._time_s is not None and not time_s > self._time_s:
            raise ValueError(
                f"time_s: time stamps must increase strictly, got {time_s} after {self._time_s}"
            )
        dt = None if self._time_s is None else time_s - self._time_s
        self._time_s = time_s
        if self._mean is None:
            if y is not None:
                self._start(y, obs_cov)
            return None
        self._predict(dt)
        return None if y is None else self._correct(y, obs_cov, keep_gain)

    def _start(self, y: np.ndarray, obs_cov: np.ndarray) -> None:
        m, p, b = self.model, self._p, self._b
        shared = m.beta * m.rbar_m2
        self._mean = np.zeros(3 * self.d)
        self._mean[p] = y
        cov = np.zeros((3 * self.d, 3 * self.d))
        cov[p, p] = m.s * obs_cov + shared
        cov[p, b] = -shared
        cov[b, p] = -shared
        cov[b, b] = shared
        cov.reshape(-1)[self._vv] = m.sigma_v0_m_s**2
        self._cov = cov

    def _predict(self, dt: float) -> None:
        m, p, v, b = self.model, self._p, self._v, self._b
        a = math.exp(-dt / m.tau_s)
        x, cov = self._mean, self._cov
        x[p] += dt * x[v]
        x[b] *= a
        cov[p] += dt * cov[v]  # F P: rows
        cov[b] *= a
        cov[:, p] += dt * cov[:, v]  # (F P) F^T: columns
        cov[:, b] *= a
        flat, q = cov.reshape(-1), m.q_m2_s3  # Q's three diagonals, as views of P
        flat[self._pp] += q * (dt**3 / 3.0)
        flat[self._pv] += q * (dt**2 / 2.0)
        flat[self._vp] += q * (dt**2 / 2.0)
        flat[self._vv] += q * dt
        if m.beta:
            cov[b, b] += (-math.expm1(-2.0 * dt / m.tau_s) * m.beta) * m.rbar_m2

    def _correct(self, y: np.ndarray, obs_cov: np.ndarray, keep_gain: bool) -> _Gain | None:
        p, b, x, cov = self._p, self._b, self._mean, self._cov
        u = cov[p] + cov[b]  # H P, (d, 3d)
        s_cov = u[:, p] + u[:, b] + self.model.s * obs_cov
        chol, info = lapack.dpotrf(s_cov, lower=1, clean=1)
        if info:
            raise ValueError(
                f"obs_cov at time {self._time_s} s: the innovation covariance is not positive "
                "definite (obs_cov must be symmetric positive semi-definite)"
            )
        chol_inv = lapack.dtrtri(chol, lower=1)[0]
        r = y - x[p] - x[b]
        w = chol_inv @ u
        z = chol_inv @ r
        x += w.T @ z
        cov -= w.T @ w
        cov += cov.T  # keep P exactly symmetric
        cov *= 0.5
        self.log_likelihood -= 0.5 * (z @ z + self.d * _LOG_2PI) + np.log(np.diag(chol)).sum()
        if not keep_gain:
            return None
        s_inv = chol_inv.T @ chol_inv
        return _Gain(chol_inv.T @ w, 0.5 * (s_inv + s_inv.T), r)


@one_blas_thread
def kalman_filter(
    time_s: np.ndarray, observations: np.ndarray, obs_cov: np.ndarray, model: StateSpaceModel
) -> FusionResult:
    """The causal posterior ``p(p_t | y_{<=t})`` of every frame of a track.

    Args:
        time_s: ``(T,)`` strictly increasing time stamps (s).
        observations: ``(T, d)`` (m); a NaN row is a missing frame.
        obs_cov: ``(T, d, d)`` the observations' covariances (m^2); ignored on missing rows.
        model: the parameters (:class:`handuq.temporal.motion.MotionModel`).
    """
    time_s, y, cov, observed = _check_track(time_s, observations, obs_cov, model)
    filt = CausalFilter(model, y.shape[1])
    mean = np.empty(y.shape)
    post = np.empty(cov.shape)
    for t in range(len(y)):
        frame = (y[t], cov[t]) if observed[t] else (None, None)
        filt._step(time_s[t], *frame, keep_gain=False)
        mean[t], post[t] = filt._position()
    return FusionResult(mean, post, filt.log_likelihood)


@one_blas_thread
def rts_smoother(
    time_s: np.ndarray, observations: np.ndarray, obs_cov: np.ndarray, model: StateSpaceModel
) -> FusionResult:
    """The offline posterior ``p(p_t | y_{1..T})`` of every frame (the RTS smoother, in the
    Bryson-Frazier form of the module docstring); arguments as :func:`kalman_filter`. The
    log-likelihood is the filter's. Memory: ``7 d^2`` floats a frame."""
    time_s, y, cov, observed = _check_track(time_s, observations, obs_cov, model)
    n, d = y.shape
    filt = CausalFilter(model, d)
    p, v, b = filt._p, filt._v, filt._b
    mean_f = np.full((n, d), np.nan)  # x_t|t, p part
    rows_f = np.full((n, d, 3 * d), np.nan)  # P_t|t, p rows
    gains: list[_Gain | None] = []
    for t in range(n):
        frame = (y[t], cov[t]) if observed[t] else (None, None)
        gains.append(filt._step(time_s[t], *frame, keep_gain=True))
        if filt._mean is not None:
            mean_f[t] = filt._mean[p]
            rows_f[t] = filt._cov[p]
    mean = np.full((n, d), np.nan)
    post = np.full((n, d, d), np.nan)
    if not observed.any():
        return FusionResult(mean, post, filt.log_likelihood)
    start = int(np.argmax(observed))
    lam = np.zeros(3 * d)
    big_lam = np.zeros((3 * d, 3 * d))
    for t in range(n - 1, start - 1, -1):
        rows = rows_f[t]
        mean[t] = mean_f[t] - rows @ lam
        smoothed = rows[:, p] - rows @ big_lam @ rows.T
        post[t] = 0.5 * (smoothed + smoothed.T)
        if t == start:
            break
        gain = gains[t]
        if gain is not None:
            # lam~ = lam^ - H^T g;  Lam~ = Lam^ - H^T M - M^T H + H^T (M K + S^-1) H, M = K^T Lam^
            g = gain.gain_t @ lam + gain.s_inv @ gain.innovation
            m = gain.gain_t @ big_lam
            inner = m @ gain.gain_t.T
            inner = 0.5 * (inner + inner.T) + gain.s_inv
            for i in (p, b):
                lam[i] -= g
                big_lam[i] -= m
                big_lam[:, i] -= m.T
                for j in (p, b):
                    big_lam[i, j] += inner
        dt = time_s[t] - time_s[t - 1]
        a = math.exp(-dt / model.tau_s)
        lam[v] += dt * lam[p]
        lam[b] *= a
        big_lam[:, v] += dt * big_lam[:, p]
        big_lam[:, b] *= a
        big_lam[v] += dt * big_lam[p]
        big_lam[b] *= a
    return FusionResult(mean, post * _outer_scale(model), filt.log_likelihood)


def _outer_scale(model: StateSpaceModel) -> np.ndarray:
    """``(d, d)`` ``sqrt(g_i g_j)``: the factors ``diag(sqrt(g)) P diag(sqrt(g))`` applies."""
    root = np.sqrt(model.cov_scale)
    return root[:, None] * root[None, :]


def _check_shape(name: str, array: np.ndarray, shape: tuple[int, ...]) -> None:
    if array.shape != shape:
        raise ValueError(f"{name}: expected shape {shape}, got {array.shape}")


def _check_track(
    time_s: np.ndarray, observations: np.ndarray, obs_cov: np.ndarray, model: StateSpaceModel
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """float64 ``time_s (T,)``, ``observations (T, d)``, ``obs_cov (T, d, d)`` and the observed
    mask ``(T,)``, or a ``ValueError`` naming the argument and the broken constraint."""
    time_s = np.asarray(time_s, dtype=np.float64)
    y = np.asarray(observations, dtype=np.float64)
    cov = np.asarray(obs_cov, dtype=np.float64)
    d = model.q_m2_s3.shape[0]
    if time_s.ndim != 1:
        raise ValueError(f"time_s: expected shape (T,), got {time_s.shape}")
    n = len(time_s)
    _check_shape("observations", y, (n, d))
    _check_shape("obs_cov", cov, (n, d, d))
    if not np.isfinite(time_s).all() or (np.diff(time_s) <= 0).any():
        raise ValueError("time_s: expected finite, strictly increasing time stamps")
    missing = np.isnan(y)
    observed = ~missing.any(axis=1)
    partial = np.flatnonzero(missing.any(axis=1) & ~missing.all(axis=1))
    if partial.size:
        raise ValueError(f"observations: row {partial[0]} is partly NaN (a frame is all or none)")
    if not (np.isfinite(y[observed]).all() and np.isfinite(cov[observed]).all()):
        raise ValueError("observations and obs_cov: expected finite values on observed rows")
    return time_s, y, cov, observed
