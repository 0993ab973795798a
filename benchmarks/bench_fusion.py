"""Speed of the temporal fusion (``handuq.temporal``): the causal filter, its streaming form
and the smoother per frame on a ``T = 300``, ``d = 60`` track, and optionally the fit of the
observation model on 20 validation tracks of 100 frames.

    .venv/bin/python benchmarks/bench_fusion.py [--repeats K] [--fit]

The track is synthetic: a random walk of the 20 wrist-relative joints, frame steps of 1/60 to
1/20 s, each frame's covariance the wrist-relative push (``wrist_relative``) of a random
63 x 63 covariance. Each time is the median of ``--repeats`` runs (min in brackets); the
1-minute load average is printed before and after (the machine is shared), and the BLAS
thread setting with it (the matrices are small: BLAS threads cost more than they give on a
loaded machine, so compare ``OPENBLAS_NUM_THREADS=1``).
"""

from __future__ import annotations

import argparse
import os
import platform
import statistics
import time

import numpy as np
import scipy

from handuq.temporal import (
    CausalFilter,
    MotionModel,
    fit_acceleration_noise,
    fit_observation_model,
    kalman_filter,
    rts_smoother,
    wrist_relative,
)
from handuq.topology import NUM_JOINTS, OUT_DIM


def make_track(n_frames: int, rng: np.random.Generator):
    """``(time_s (T,), observations (T, 60), obs_cov (T, 60, 60), truth (T, 60))``, metres."""
    time_s = np.cumsum(rng.uniform(1 / 60, 1 / 20, n_frames))
    joints = 0.05 * rng.normal(size=(1, NUM_JOINTS, 3)) + np.cumsum(
        0.002 * rng.normal(size=(n_frames, NUM_JOINTS, 3)), axis=0
    )
    factor = rng.normal(size=(n_frames, OUT_DIM, OUT_DIM)) / np.sqrt(OUT_DIM)
    cov = 2e-5 * (factor @ np.swapaxes(factor, 1, 2) + 0.2 * np.eye(OUT_DIM))
    truth, obs_cov = wrist_relative(joints, cov)
    chol = np.linalg.cholesky(obs_cov)
    observations = truth + np.einsum("tij,tj->ti", chol, rng.normal(size=truth.shape))
    return time_s, observations, obs_cov, truth


def timed(function, repeats: int) -> tuple[float, float]:
    """Median and minimum wall time (s) of ``repeats`` calls."""
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        function()
        times.append(time.perf_counter() - start)
    return statistics.median(times), min(times)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--frames", type=int, default=300)
    parser.add_argument("--fit", action="store_true", help="also time fit_observation_model")
    args = parser.parse_args()
    rng = np.random.default_rng(0)
    time_s, y, cov, truth = make_track(args.frames, rng)
    y[rng.random(len(y)) < 0.05] = np.nan  # a few missing frames
    d = y.shape[1]
    rbar = np.mean(cov, axis=0)
    model = MotionModel(np.full(d, 0.5), 1.0, 0.5, 0.2, rbar, 0.3)

    def stream() -> None:
        live = CausalFilter(model, d)
        for t in range(len(y)):
            observed = not np.isnan(y[t]).any()
            live.update(time_s[t], *((y[t], cov[t]) if observed else (None, None)))

    print(
        f"machine: {platform.machine()} {platform.processor() or platform.platform()}, "
        f"{os.cpu_count()} cores; numpy {np.__version__}, scipy {scipy.__version__}; "
        f"OPENBLAS_NUM_THREADS={os.environ.get('OPENBLAS_NUM_THREADS', 'unset')}"
    )
    print(f"track: T = {len(y)}, d = {d}; load average {os.getloadavg()[0]:.2f} before")
    for name, function in (
        ("kalman_filter", lambda: kalman_filter(time_s, y, cov, model)),
        ("CausalFilter.update", stream),
        ("rts_smoother", lambda: rts_smoother(time_s, y, cov, model)),
    ):
        median, best = timed(function, args.repeats)
        print(f"{name:>20}: {1e3 * median / len(y):.3f} ms/frame ({1e3 * best / len(y):.3f})")
    if args.fit:
        tracks = [make_track(100, rng) for _ in range(20)]
        q = fit_acceleration_noise([(t, x) for t, _, _, x in tracks])
        for mode in ("causal", "offline"):
            start = time.perf_counter()
            fitted = fit_observation_model(tracks, q, mode=mode)
            print(
                f"fit_observation_model({mode}), 20 x 100 frames: "
                f"{time.perf_counter() - start:.1f} s (s {fitted.s:.3f}, beta {fitted.beta:.3f}, "
                f"tau_s {fitted.tau_s:.3f})"
            )
    print(f"load average {os.getloadavg()[0]:.2f} after")


if __name__ == "__main__":
    main()
