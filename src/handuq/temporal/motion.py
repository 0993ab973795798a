"""The fusion model's parameters, the observation it reads, and how both are fitted.

The model is :mod:`handuq.temporal.kalman`'s (its docstring has the equations). Its parameters,
for ``d`` coordinates:

================  ======  =======  ==========================================================
field             shape   unit     meaning
================  ======  =======  ==========================================================
``q_m2_s3``       (d,)    m^2/s^3  white-noise acceleration density per coordinate
``s``             ()      1        scale of the network's covariance ``R_t`` (calibration)
``beta``          ()      1        variance of the persistent offset, in units of ``Rbar``
``tau_s``         ()      s        correlation time of the offset
``rbar_m2``       (d, d)  m^2      the offset's reference covariance (the mean ``R_t``)
``sigma_v0_m_s``  ()      m/s      prior standard deviation of the velocity at the first frame
``cov_scale``     (d,)    1        factors of the posterior covariance written:
                                   ``diag(sqrt(g)) P diag(sqrt(g))`` (default ones)
================  ======  =======  ==========================================================

**Acceleration noise** (:func:`fit_acceleration_noise`), from true trajectories. With the
steps ``h_k = t_{k+1} - t_k``, the mean velocities ``m_k = (p_{k+1} - p_k) / h_k`` and their
differences ``z_k = m_{k+1} - m_k`` (``k = 0 .. T-3``), white-noise acceleration of density
``q`` gives ``z_k / sqrt(q) = int g_k dW``, ``g_k`` the hat rising from 0 to 1 over
``[t_k, t_{k+1}]`` and falling back over ``[t_{k+1}, t_{k+2}]``. So ``z ~ N(0, q M)`` with
``M`` tridiagonal::

    M_kk = (h_k + h_{k+1}) / 3,      M_{k,k+1} = h_{k+1} / 6

(for a constant ``h``: ``Var(p_{k+2} - 2 p_{k+1} + p_k) = 2 q h^3 / 3``). ``z`` is the whole
trajectory's information on ``q`` once ``p_0`` and ``v_0`` are flat, so the maximum-likelihood
estimate, pooled over sequences (``n = sum (T - 2)``), is ``q_hat = sum z^T M^-1 z / n``, with
``n q_hat / q ~ chi^2_n`` (relative standard error ``sqrt(2 / n)``). White noise of variance
``sigma^2`` on the "true" trajectory adds about ``14.4 sigma^2 / h^3`` (for a constant ``h``).

**Observation model** (:func:`fit_observation_model`), on validation tracks with truth, in
two steps. ``Rbar`` is the mean ``R_t`` over the observed frames and ``sigma_v0`` the
root-mean-square true velocity.

1. *The mean.* The fused mean depends only on the ratios of the noises, so with ``q`` held
   ``(s, beta, tau_s)`` minimise the mean Euclidean error of the fused positions over the
   points (the ``d`` coordinates in groups of ``point_dim``: the joints), the filter's for
   ``mode="causal"``, the smoother's for ``"offline"``. The search is L-BFGS-B with finite
   differences on ``(log s, log beta, log tau_s)``, from ``s = beta = m / 2`` and ``tau_s``
   three frames, ``m`` the mean squared error whitened by ``R_t`` per coordinate; ``s`` and
   ``beta`` are bounded to ``[1e-3 m, 1e3 m]`` and ``tau_s`` to ``[0.25, 1000]`` frames, and a
   ``beta`` left at its lower bound is set to 0 (no offset). Every evaluation is one fusion of
   all the tracks.
2. *The scale.* Multiplying every noise (``q``, ``s``, ``beta`` and ``sigma_v0^2``) by one
   ``c > 0`` leaves the fused mean as it is and multiplies every posterior covariance by
   ``c``. ``c`` is set so that the ``coverage`` ellipsoid of each point's posterior (its
   ``point_dim x point_dim`` block) holds the truth at that share of the validation's points:
   ``c = Q / chi2_k(coverage)``, ``Q`` the ``coverage`` quantile of the points' squared
   Mahalanobis distances at ``c = 1``. The stored ``q_m2_s3`` is therefore ``c`` times the
   trajectories' (the network's covariance on video is not the one it was calibrated with on
   images, and the fusion's own model is an approximation: the fused error is what is
   calibrated, not each noise).
3. *The shape.* One scale calibrates the points on average, not each: the network's covariance
   on video can be too tight at some joints and too loose at others. ``cov_scale`` gives
   point ``j``'s coordinates ``g_j = Q_j / chi2_k(coverage)``, ``Q_j`` the ``coverage``
   quantile of that point's squared Mahalanobis distances after step 2, so each point's
   ellipsoid holds that share of its validation truths. It changes the posterior covariance
   written, not the filter (its gains, mean and likelihood).

**The observation** (:func:`wrist_relative`): joints 1..20 minus the wrist (``ROOT_JOINT``),
flattened joint-major, and the covariance pushed through that linear map.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, fields, replace

import numpy as np
from scipy import stats
from scipy.linalg import solveh_banded
from scipy.optimize import minimize

from handuq.registry import lookup
from handuq.temporal.kalman import FusionResult, kalman_filter, rts_smoother
from handuq.topology import JOINT_DIM, NUM_JOINTS, ROOT_JOINT

__all__ = [
    "FUSION_MODES",
    "MotionModel",
    "fit_acceleration_noise",
    "fit_observation_model",
    "wrist_relative",
]

FUSION_MODES = {"causal": kalman_filter, "offline": rts_smoother}

_SCALARS = {"s": False, "beta": True, "tau_s": False, "sigma_v0_m_s": False}  # name: 0 allowed


@dataclass(frozen=True, eq=False)
class MotionModel:
    """The fusion model's parameters (module docstring). Validated on construction: a
    ``ValueError`` names the field and the broken constraint. Arrays are float64, read-only."""

    q_m2_s3: np.ndarray
    s: float
    beta: float
    tau_s: float
    rbar_m2: np.ndarray
    sigma_v0_m_s: float
    cov_scale: np.ndarray | None = None

    def __post_init__(self) -> None:
        q = _float_array("q_m2_s3", self.q_m2_s3, ndim=1)
        if not (q > 0).all():
            raise ValueError("q_m2_s3: expected positive values")
        d = len(q)
        rbar = _float_array("rbar_m2", self.rbar_m2, ndim=2)
        if rbar.shape != (d, d):
            raise ValueError(
                f"rbar_m2: expected shape {(d, d)} (q_m2_s3 has {d}), got {rbar.shape}"
            )
        if not np.allclose(rbar, rbar.T, rtol=0.0, atol=1e-12 * np.abs(rbar).max()):
            raise ValueError("rbar_m2: expected a symmetric matrix")
        rbar = 0.5 * (rbar + rbar.T)
        try:
            np.linalg.cholesky(rbar)
        except np.linalg.LinAlgError:
            raise ValueError("rbar_m2: expected a positive definite matrix") from None
        for name, zero_ok in _SCALARS.items():
            object.__setattr__(self, name, _scalar(name, getattr(self, name), zero_ok))
        scale = np.ones(d) if self.cov_scale is None else _float_array(
            "cov_scale", self.cov_scale, ndim=1)  # fmt: skip
        if scale.shape != (d,) or not (scale > 0).all():
            raise ValueError(f"cov_scale: expected {d} positive values, got shape {scale.shape}")
        for name, array in (("q_m2_s3", q), ("rbar_m2", rbar), ("cov_scale", scale)):
            array.flags.writeable = False
            object.__setattr__(self, name, array)

    @property
    def dim(self) -> int:
        """``d``, the number of coordinates."""
        return len(self.q_m2_s3)

    def to_dict(self) -> dict[str, float | list]:
        """The fields as plain floats and (nested) lists, ready for JSON."""
        out: dict[str, float | list] = {}
        for f in fields(self):
            value = getattr(self, f.name)
            out[f.name] = value.tolist() if isinstance(value, np.ndarray) else value
        return out

    @classmethod
    def from_dict(cls, data: Mapping[str, object]) -> MotionModel:
        """The model :meth:`to_dict` wrote; a ``ValueError`` names a missing, unknown or
        broken field."""
        if not isinstance(data, Mapping):
            raise ValueError(f"motion model: expected a mapping, got {type(data).__name__}")
        names = [f.name for f in fields(cls)]
        missing = [name for name in names if name not in data and name != "cov_scale"]
        unknown = sorted(set(data) - set(names))
        if missing or unknown:
            raise ValueError(f"motion model: missing fields {missing}, unknown fields {unknown}")
        return cls(**{name: data[name] for name in names if name in data})


def _float_array(name: str, value: object, ndim: int) -> np.ndarray:
    if isinstance(value, (str, bytes)):
        raise ValueError(f"{name}: expected numbers, got {type(value).__name__}")
    try:
        array = np.array(value, dtype=np.float64)
    except (TypeError, ValueError):
        raise ValueError(f"{name}: expected a {ndim}-d array of numbers") from None
    if array.ndim != ndim or array.size == 0:
        raise ValueError(f"{name}: expected a non-empty {ndim}-d array, got shape {array.shape}")
    if not np.isfinite(array).all():
        raise ValueError(f"{name}: expected finite values")
    return array


def _scalar(name: str, value: object, zero_ok: bool) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float, np.integer, np.floating)):
        raise ValueError(f"{name}: expected a number, got {type(value).__name__}")
    value = float(value)
    if not math.isfinite(value) or value < 0 or (value == 0 and not zero_ok):
        raise ValueError(
            f"{name}: expected a finite number {'>=' if zero_ok else '>'} 0, got {value}"
        )
    return value


def wrist_relative(joints_m: np.ndarray, cov_m2: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The fused observation of a track of predictions.

    Args:
        joints_m: ``(T, 21, 3)`` predicted joints (m), OpenPose order.
        cov_m2: ``(T, 63, 63)`` their covariance (m^2), joint-major.

    Returns:
        ``observations (T, 60)``: joints 1..20 minus the wrist, joint-major (m), and
        ``obs_cov (T, 60, 60)`` (m^2), ``A cov A^T`` for that linear map ``A`` (symmetrised).
    """
    joints_m = np.asarray(joints_m, dtype=np.float64)
    cov_m2 = np.asarray(cov_m2, dtype=np.float64)
    n = len(joints_m)
    full = NUM_JOINTS * JOINT_DIM
    if joints_m.shape != (n, NUM_JOINTS, JOINT_DIM):
        raise ValueError(
            f"joints_m: expected shape (T, {NUM_JOINTS}, {JOINT_DIM}), got {joints_m.shape}"
        )
    if cov_m2.shape != (n, full, full):
        raise ValueError(f"cov_m2: expected shape {(n, full, full)}, got {cov_m2.shape}")
    to_relative = _wrist_relative_map()
    obs_cov = to_relative @ cov_m2 @ to_relative.T
    return joints_m.reshape(n, full) @ to_relative.T, 0.5 * (obs_cov + np.swapaxes(obs_cov, 1, 2))


def _wrist_relative_map() -> np.ndarray:
    """``A ((J-1) 3, J 3)``: joint ``k != ROOT_JOINT`` minus the root, joint-major."""
    others = [k for k in range(NUM_JOINTS) if k != ROOT_JOINT]
    picks = np.eye(NUM_JOINTS)[others]
    picks[:, ROOT_JOINT] -= 1.0
    return np.kron(picks, np.eye(JOINT_DIM))


def fit_acceleration_noise(sequences: Sequence[tuple[np.ndarray, np.ndarray]]) -> np.ndarray:
    """The maximum-likelihood ``q (d,)`` (m^2/s^3) of the module docstring.

    Args:
        sequences: ``(time_s (T,), truth (T, d))`` pairs: strictly increasing time stamps (s)
            and the true positions (m), ``T >= 3`` each.
    """
    if not sequences:
        raise ValueError("sequences: expected at least one (time_s, truth) pair")
    total = None
    count = 0
    for index, (time_s, truth) in enumerate(sequences):
        time_s, truth = _check_truth(index, time_s, truth)
        if len(time_s) < 3:
            raise ValueError(f"sequences[{index}]: expected at least 3 frames, got {len(time_s)}")
        h = np.diff(time_s)
        z = np.diff(np.diff(truth, axis=0) / h[:, None], axis=0)  # (T-2, d)
        banded = np.zeros((2, len(z)))  # M in solveh_banded's upper form
        banded[0, 1:] = h[1:-1] / 6.0
        banded[1] = (h[:-1] + h[1:]) / 3.0
        quad = np.einsum("kj,kj->j", z, solveh_banded(banded, z))
        if total is None:
            total = np.zeros_like(quad)
        if quad.shape != total.shape:
            raise ValueError(
                f"sequences[{index}]: expected {len(total)} coordinates, got {len(quad)}"
            )
        total += quad
        count += len(z)
    return total / count


def fit_observation_model(
    sequences: Sequence[tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]],
    q_m2_s3: np.ndarray,
    mode: str = "offline",
    sigma_v0_m_s: float | None = None,
    point_dim: int = JOINT_DIM,
    coverage: float = 0.95,
) -> MotionModel:
    """The model whose fused mean is closest to the truth, its posterior scaled to cover it
    (the module docstring's two steps).

    Args:
        sequences: validation tracks ``(time_s (T,), observations (T, d), obs_cov (T, d, d),
            truth (T, d))`` as :func:`handuq.temporal.kalman.kalman_filter` takes them, with
            the true positions (m).
        q_m2_s3: ``(d,)`` from :func:`fit_acceleration_noise`.
        mode: ``"causal"`` (the filter) or ``"offline"`` (the smoother).
        sigma_v0_m_s: the prior velocity standard deviation; default the RMS true velocity.
        point_dim: coordinates per point (``d % point_dim == 0``): the errors and the coverage
            are those of points of this many coordinates.
        coverage: the share of validation points the posterior's ellipsoid of that mass holds.

    Returns:
        The fitted :class:`MotionModel` (``rbar_m2``: the mean observed ``obs_cov``).
    """
    fuse = lookup(FUSION_MODES, mode, "fusion mode")
    if not sequences:
        raise ValueError("sequences: expected at least one validation track")
    if not 0.0 < coverage < 1.0:
        raise ValueError(f"coverage: expected a share in (0, 1), got {coverage}")
    tracks = [_check_validation(i, *track) for i, track in enumerate(sequences)]
    seen = [~np.isnan(y).any(axis=1) for _, y, _, _ in tracks]
    observed_cov = np.concatenate([cov[k] for (_, _, cov, _), k in zip(tracks, seen, strict=True)])
    if not len(observed_cov):
        raise ValueError("sequences: expected at least one observed frame")
    d = observed_cov.shape[1]
    if d % point_dim:
        raise ValueError(f"point_dim: {d} coordinates do not split into points of {point_dim}")
    errors = np.concatenate([(y - x)[k] for (_, y, _, x), k in zip(tracks, seen, strict=True)])
    whitened = np.linalg.solve(observed_cov, errors[..., None])[..., 0]
    total = float(np.einsum("ti,ti->", errors, whitened)) / errors.size  # ~ s + beta
    frame_s = float(np.median(np.concatenate([np.diff(t) for t, *_ in tracks])))
    if sigma_v0_m_s is None:
        speeds = np.concatenate([np.diff(x, axis=0) / np.diff(t)[:, None] for t, _, _, x in tracks])
        sigma_v0_m_s = float(np.sqrt(np.mean(speeds**2)))
    base = MotionModel(q_m2_s3, total, 0.0, frame_s, observed_cov.mean(axis=0), sigma_v0_m_s)

    def with_theta(theta: np.ndarray) -> MotionModel:
        s, beta, tau_s = np.exp(theta)
        return replace(base, s=s, beta=beta, tau_s=tau_s)

    raw_error = float(np.mean(_point_errors(errors, np.zeros_like(errors), point_dim)))

    def loss(theta: np.ndarray) -> float:  # the fused points' mean error / the observations'
        model = with_theta(theta)
        return float(np.nanmean(np.concatenate(
            [_point_errors(fuse(t, y, cov, model).mean, x, point_dim) for t, y, cov, x in tracks]
        ))) / raw_error  # fmt: skip

    bounds = np.log([[1e-3 * total, 1e3 * total]] * 2 + [[0.25 * frame_s, 1e3 * frame_s]])
    found = minimize(
        loss,
        np.log([total / 2, total / 2, 3 * frame_s]),
        method="L-BFGS-B",
        bounds=bounds,
        options={"eps": 1e-3, "ftol": 1e-6, "gtol": 1e-5, "maxiter": 40},
    )
    fitted = with_theta(found.x)
    if found.x[1] <= bounds[1, 0] + 1e-6:
        fitted = replace(fitted, beta=0.0)
    distances = np.concatenate(
        [_point_mahalanobis(fuse(t, y, cov, fitted), x, point_dim) for t, y, cov, x in tracks]
    )
    bound = stats.chi2.ppf(coverage, point_dim)
    c = float(np.nanquantile(distances, coverage) / bound)
    per_point = np.nanquantile(distances.reshape(-1, d // point_dim), coverage, axis=0)
    per_point = per_point / (c * bound)
    return replace(fitted, q_m2_s3=c * fitted.q_m2_s3, s=c * fitted.s, beta=c * fitted.beta,
                   sigma_v0_m_s=math.sqrt(c) * fitted.sigma_v0_m_s,
                   cov_scale=np.repeat(per_point, point_dim))  # fmt: skip


def _point_errors(mean: np.ndarray, truth: np.ndarray, point_dim: int) -> np.ndarray:
    """``(T k,)`` (frame-major) the Euclidean error of each point of ``mean (T, d)`` (NaN rows
    stay NaN)."""
    n, d = truth.shape
    return np.linalg.norm((mean - truth).reshape(n, d // point_dim, point_dim), axis=-1).ravel()


def _point_mahalanobis(fused: FusionResult, truth: np.ndarray, point_dim: int) -> np.ndarray:
    """``(T k,)`` (frame-major) the squared Mahalanobis distance of each true point under its
    block of the posterior (NaN where there is no posterior)."""
    n, d = truth.shape
    k = d // point_dim
    index = np.arange(k)
    blocks = fused.cov.reshape(n, k, point_dim, k, point_dim)[:, index, :, index, :]
    blocks = np.moveaxis(blocks, 0, 1)  # (T, k, point_dim, point_dim)
    residual = (truth - fused.mean).reshape(n, k, point_dim)
    seen = ~np.isnan(fused.mean).any(axis=1)
    out = np.full((n, k), np.nan)
    solved = np.linalg.solve(blocks[seen], residual[seen][..., None])[..., 0]
    out[seen] = np.einsum("tki,tki->tk", residual[seen], solved)
    return out.ravel()


def _check_truth(
    index: int, time_s: np.ndarray, truth: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    time_s = np.asarray(time_s, dtype=np.float64)
    truth = np.asarray(truth, dtype=np.float64)
    if time_s.ndim != 1 or truth.ndim != 2 or len(truth) != len(time_s):
        raise ValueError(
            f"sequences[{index}]: expected time_s (T,) and truth (T, d), got {time_s.shape} "
            f"and {truth.shape}"
        )
    if not np.isfinite(time_s).all() or (np.diff(time_s) <= 0).any():
        raise ValueError(f"sequences[{index}]: expected finite, strictly increasing time_s")
    if not np.isfinite(truth).all():
        raise ValueError(f"sequences[{index}]: expected finite truth")
    return time_s, truth


def _check_validation(
    index: int, time_s: np.ndarray, observations: np.ndarray, obs_cov: np.ndarray, truth: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    time_s, truth = _check_truth(index, time_s, truth)
    if len(time_s) < 2:
        raise ValueError(f"sequences[{index}]: expected at least 2 frames, got {len(time_s)}")
    observations = np.asarray(observations, dtype=np.float64)
    obs_cov = np.asarray(obs_cov, dtype=np.float64)
    n, d = truth.shape
    if observations.shape != (n, d) or obs_cov.shape != (n, d, d):
        raise ValueError(
            f"sequences[{index}]: expected observations {(n, d)} and obs_cov {(n, d, d)}, got "
            f"{observations.shape} and {obs_cov.shape}"
        )
    return time_s, observations, obs_cov, truth
