"""How far MANO's linearisation is from the draws through MANO: rotation noise on the 16 joint
rotations of held-out synthetic hands, the linearised covariance ``sigma^2 J J^T`` (the exact
Jacobian of ``handuq.hand.tangent``) against the Monte Carlo moments, per noise level.

For each of ``--hands`` hands of the demo's held-out scene (``front-occluded``, drawn as
``handuq synth`` draws them) and each level ``sigma`` (degrees per axis, isotropic, on each of
the 16 rotation vectors; no shape noise), ``--draws`` hands are drawn through MANO; on the
wrist-relative joints 1-20 (60 coordinates) it reports the trace of the draws' covariance over
the linearised one, how far the draws' mean moves from the posed hand (mm, the mean over
joints), and with ``--joint-noise-mm`` of isotropic joint noise added to every draw, the share
of draws inside the 95 % region of the linearised Gaussian (centred on the posed hand) and of
the moment-matched one (the draws' own mean and covariance).

    .venv/bin/python benchmarks/mano_linearisation.py --hands 20 --draws 2000
"""

from __future__ import annotations

import argparse
import platform
import time

import numpy as np
import torch
from scipy import stats
from scipy.spatial.transform import Rotation

from handuq.data.scenes import SCENES
from handuq.data.synth import sample_parameters
from handuq.hand import HandLayer, procedural_mano
from handuq.hand.tangent import TANGENT_DIM, perturbed, tangent_jacobians

COORDS = 60  # wrist-relative joints 1-20


def _hands(count: int, seed: int) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Rotation matrices ``(N, 1, 3, 3)``, ``(N, 15, 3, 3)`` and betas ``(N, 10)``, float64."""
    mano = procedural_mano()
    rng = np.random.default_rng(seed)
    drawn = [
        sample_parameters(rng, mano.hands_components, mano.hands_mean, 128,
                          SCENES["front-occluded"])
        for _ in range(count)
    ]  # fmt: skip
    rotvecs = np.stack([np.concatenate([d.global_orient, d.hand_pose]) for d in drawn])
    rotations = Rotation.from_rotvec(rotvecs.reshape(-1, 3)).as_matrix().reshape(count, 16, 3, 3)
    rotations = torch.from_numpy(rotations)
    betas = torch.from_numpy(np.stack([d.betas for d in drawn]))
    return rotations[:, :1], rotations[:, 1:], betas


def _relative(joints: torch.Tensor) -> torch.Tensor:
    """``(..., 63)`` joints -> ``(..., 60)`` joints 1-20 minus the wrist."""
    points = joints.reshape(*joints.shape[:-1], 21, 3)
    return (points[..., 1:, :] - points[..., :1, :]).reshape(*joints.shape[:-1], COORDS)


def _inside(residual: np.ndarray, cov: np.ndarray, level: float) -> float:
    """The share of ``residual (N, D)`` rows whose Mahalanobis^2 under ``cov`` is within the
    chi-square quantile ``level``."""
    chol = np.linalg.cholesky(cov)
    whitened = np.linalg.solve(chol, residual.T)
    return float(np.mean((whitened**2).sum(0) <= stats.chi2.ppf(level, residual.shape[1])))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--hands", type=int, default=20)
    parser.add_argument("--draws", type=int, default=2000)
    parser.add_argument("--levels", type=float, nargs="+", default=[2.0, 5.0, 10.0, 20.0, 40.0])
    parser.add_argument("--joint-noise-mm", type=float, default=2.0)
    parser.add_argument("--seed", type=int, default=1)
    args = parser.parse_args()
    torch.set_num_threads(2)
    started = time.perf_counter()
    layer = HandLayer().double()
    orient, pose, betas = _hands(args.hands, args.seed)
    with torch.no_grad():
        posed = _relative(layer(orient, pose, betas).joints_m.flatten(1)).numpy()
    joints_jac, _ = tangent_jacobians(layer, orient, pose, betas)
    jac = joints_jac.reshape(args.hands, 21, 3, TANGENT_DIM)
    jac_rel = (jac[:, 1:] - jac[:, :1]).reshape(args.hands, COORDS, TANGENT_DIM)[..., :48].numpy()
    noise_m2 = (args.joint_noise_mm / 1000.0) ** 2
    generator = torch.Generator().manual_seed(args.seed)
    rows = []
    for degrees in args.levels:
        sigma = np.deg2rad(degrees)
        ratios, shifts, linear_in, matched_in = [], [], [], []
        for hand in range(args.hands):
            delta = torch.zeros(args.draws, TANGENT_DIM, dtype=torch.float64)
            delta[:, :48] = sigma * torch.randn(args.draws, 48, dtype=torch.float64,
                                                generator=generator)  # fmt: skip
            with torch.no_grad():
                drawn = perturbed(
                    layer, orient[hand : hand + 1].expand(args.draws, -1, -1, -1),
                    pose[hand : hand + 1].expand(args.draws, -1, -1, -1),
                    betas[hand : hand + 1].expand(args.draws, -1), delta,
                ).joints_m.flatten(1)  # fmt: skip
            draws = _relative(drawn).numpy()
            linear = sigma**2 * jac_rel[hand] @ jac_rel[hand].T
            sampled = np.cov(draws, rowvar=False)
            ratios.append(np.trace(sampled) / np.trace(linear))
            mean = draws.mean(0)
            shifts.append(1000 * np.linalg.norm((mean - posed[hand]).reshape(20, 3), axis=1).mean())
            noisy = draws + np.sqrt(noise_m2) * np.random.default_rng(hand).standard_normal(
                draws.shape
            )
            extra = noise_m2 * np.eye(COORDS)
            linear_in.append(_inside(noisy - posed[hand], linear + extra, 0.95))
            matched_in.append(_inside(noisy - mean, sampled + extra, 0.95))
        rows.append((degrees, np.mean(ratios), np.mean(shifts), np.mean(linear_in),
                     np.mean(matched_in)))  # fmt: skip
    seconds = time.perf_counter() - started
    print(f"{platform.machine()}, {torch.get_num_threads()} threads, torch {torch.__version__}; "
          f"{args.hands} hands x {args.draws} draws a level, joint noise "
          f"{args.joint_noise_mm:g} mm, seed {args.seed}; {seconds:.0f} s\n")  # fmt: skip
    print("| sigma per axis (deg) | trace MC / linearised | draws' mean from the posed hand (mm) "
          "| in the linearised 95 % region | in the moment-matched 95 % region |")  # fmt: skip
    print("|---|---|---|---|---|")
    for degrees, ratio, shift, linear_in, matched_in in rows:
        print(f"| {degrees:g} | {ratio:.3f} | {shift:.2f} | {linear_in:.3f} | {matched_in:.3f} |")


if __name__ == "__main__":
    main()
