"""Tests of handuq.temporal; :func:`simulate_tracks` draws tracks from the fusion model itself."""

from __future__ import annotations

import numpy as np

from handuq.temporal.motion import MotionModel


def random_spd(rng: np.random.Generator, d: int, scale_m2: float) -> np.ndarray:
    """A random symmetric positive definite ``(d, d)`` matrix of trace about ``d scale_m2``."""
    a = rng.normal(size=(d, d))
    return scale_m2 * (a @ a.T / d + 0.3 * np.eye(d))


def simulate_tracks(
    model: MotionModel,
    n_tracks: int,
    n_frames: int,
    seed: int = 0,
    missing: float = 0.0,
    obs_scale_m2: float = 1e-5,
) -> list[tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]]:
    """``(time_s (T,), observations (T, d), obs_cov (T, d, d), truth (T, d))`` tracks drawn
    exactly from ``model``: variable steps of 1/60 to 1/20 s, a random ``R_t`` per frame, the
    offset started from its stationary law, a fraction ``missing`` of frames (never the first)
    set to NaN. ``p_0`` is drawn wide (0.1 m), as the filter's flat start assumes."""
    rng = np.random.default_rng(seed)
    d = model.dim
    shared_chol = np.linalg.cholesky(model.rbar_m2)
    tracks = []
    for _ in range(n_tracks):
        time_s = 0.3 + np.concatenate([[0.0], np.cumsum(rng.uniform(1 / 60, 1 / 20, n_frames - 1))])
        obs_cov = np.stack(
            [random_spd(rng, d, obs_scale_m2 * rng.uniform(0.3, 3.0)) for _ in time_s]
        )
        p = rng.normal(size=d) * 0.1
        v = rng.normal(size=d) * model.sigma_v0_m_s
        b = np.sqrt(model.beta) * shared_chol @ rng.normal(size=d)
        truth = np.empty((n_frames, d))
        observations = np.empty((n_frames, d))
        for t in range(n_frames):
            if t:
                dt = time_s[t] - time_s[t - 1]
                # exact (p, v) step per coordinate: Cholesky of q [[dt^3/3, dt^2/2], [dt^2/2, dt]]
                n1, n2 = rng.normal(size=(2, d)) * np.sqrt(model.q_m2_s3)
                p = p + dt * v + np.sqrt(dt**3 / 3) * n1
                v = v + np.sqrt(dt) * (np.sqrt(3) / 2 * n1 + 0.5 * n2)
                a = np.exp(-dt / model.tau_s)
                b = a * b + np.sqrt((1 - a**2) * model.beta) * shared_chol @ rng.normal(size=d)
            truth[t] = p
            noise = np.linalg.cholesky(model.s * obs_cov[t]) @ rng.normal(size=d)
            observations[t] = p + b + noise
        gone = np.flatnonzero(rng.random(n_frames) < missing)
        observations[gone[gone > 0]] = np.nan
        tracks.append((time_s, observations, obs_cov, truth))
    return tracks
