import numpy as np
import pytest
from scipy.spatial.transform import Rotation


def make_hands(n: int, seed: int = 0, joint_noise_m: float = 0.006, vert_noise_m: float = 0.004):
    """Ground truth and perturbed predictions, metres: joints (n,21,3), vertices (n,778,3)."""
    rng = np.random.default_rng(seed)
    gt_j = rng.normal(size=(n, 21, 3)) * 0.04 + rng.normal(size=(n, 1, 3)) * 0.2
    gt_v = rng.normal(size=(n, 778, 3)) * [0.05, 0.03, 0.015] + gt_j[:, :1]
    rot = Rotation.random(n, random_state=seed).as_matrix()
    pred_j = np.einsum("nij,npj->npi", rot * 0.05, gt_j - gt_j[:, :1]) * 20 + gt_j[:, :1]
    pred_j = pred_j + rng.normal(size=gt_j.shape) * joint_noise_m
    pred_v = gt_v + rng.normal(size=gt_v.shape) * vert_noise_m
    return gt_j, gt_v, pred_j, pred_v


def random_joint_cov(n: int, seed: int = 0, scale_m2: float = 2e-5) -> np.ndarray:
    rng = np.random.default_rng(seed)
    a = rng.normal(size=(n, 21, 3, 3))
    return (a @ np.swapaxes(a, -1, -2) + 0.5 * np.eye(3)) * scale_m2


def random_full_cov(n: int, seed: int = 0, scale_m2: float = 2e-5) -> np.ndarray:
    rng = np.random.default_rng(seed)
    a = rng.normal(size=(n, 63, 63)) / np.sqrt(63)
    return (a @ np.swapaxes(a, -1, -2) + 0.2 * np.eye(63)) * scale_m2


@pytest.fixture
def hands():
    return make_hands(24)
