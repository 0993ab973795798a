"""The constant predictors, against hand-computed cases and the plain per-hand reference."""

from __future__ import annotations

import numpy as np
from scipy.spatial.transform import Rotation

from handuq.evaluation.baselines import constant_pose_baselines, procrustes_mean_pose


def _poses(n: int, rng: np.random.Generator, noise_m: float = 0.002) -> np.ndarray:
    base = rng.normal(scale=0.04, size=(21, 3))
    rotations = Rotation.random(n, random_state=rng).as_matrix()
    return (
        np.einsum("nij,kj->nki", rotations, base)
        + rng.normal(scale=noise_m, size=(n, 21, 3))
        + rng.normal(scale=0.3, size=(n, 1, 3))
    )


def _pa_error_mm(pose: np.ndarray, targets: np.ndarray) -> float:
    """Per-hand least-squares similarity fit in float64, reflections allowed as in FreiHAND's
    evaluation: the reference."""
    errors = []
    for target in targets:
        a, b = pose - pose.mean(0), target - target.mean(0)
        u, s, vt = np.linalg.svd(b.T @ a)
        rotation = u @ vt
        scale = s.sum() / (a**2).sum()
        aligned = scale * a @ rotation.T + target.mean(0)
        errors.append(np.linalg.norm(aligned - target, axis=1).mean())
    return 1000.0 * float(np.mean(errors))


def test_procrustes_mean_recovers_a_pose_seen_in_random_orientations():
    rng = np.random.default_rng(0)
    poses = _poses(400, rng, noise_m=0.001)
    mean = procrustes_mean_pose(poses)
    assert _pa_error_mm(mean, poses) < 2.0  # the noise's own level
    plain = (poses - poses[:, :1]).mean(0)
    assert _pa_error_mm(plain, poses) > 10.0  # blurred over the orientations


def test_constants_match_the_reference():
    rng = np.random.default_rng(1)
    train, held_out = _poses(300, rng), _poses(50, rng)
    values = constant_pose_baselines(train, held_out)
    mean_pose = (train - train[:, :1]).mean(0)
    assert np.isclose(values["mean_pose_pa_mpjpe_mm"], _pa_error_mm(mean_pose, held_out))
    rr = 1000 * np.linalg.norm(mean_pose - (held_out - held_out[:, :1]), axis=-1).mean()
    assert np.isclose(values["mean_pose_mpjpe_mm"], rr)
    assert np.isclose(
        values["procrustes_mean_pa_mpjpe_mm"], _pa_error_mm(procrustes_mean_pose(train), held_out)
    )
