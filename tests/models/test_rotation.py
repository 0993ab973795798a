import numpy as np
import pytest
import torch
from scipy.spatial.transform import Rotation

from handuq.models.rotation import (
    IDENTITY_ROT6D,
    axis_angle_to_rotmat,
    rot6d_to_rotmat,
    rotmat_to_axis_angle,
    rotmat_to_rot6d,
)


def _rot6d_naive(six: np.ndarray) -> np.ndarray:
    """HaMeR's layout, one sample at a time in float64: reshape (2, 3), transpose to (3, 2),
    Gram-Schmidt on the columns, third column the cross product."""
    cols = six.reshape(2, 3).T
    b1 = cols[:, 0] / np.linalg.norm(cols[:, 0])
    a2 = cols[:, 1] - np.dot(b1, cols[:, 1]) * b1
    b2 = a2 / np.linalg.norm(a2)
    return np.stack([b1, b2, np.cross(b1, b2)], axis=1)


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_rot6d_matches_naive_gram_schmidt(dtype):
    six = torch.randn(64, 16, 6, generator=torch.Generator().manual_seed(0), dtype=torch.float64)
    got = rot6d_to_rotmat(six.to(dtype)).double().numpy()
    expected = np.stack([[_rot6d_naive(s) for s in hand] for hand in six.numpy()])
    tol = 1e-5 if dtype == torch.float32 else 1e-12
    np.testing.assert_allclose(got, expected, atol=tol)
    assert np.allclose(np.linalg.det(expected), 1.0)


def test_rot6d_identity_and_round_trip():
    assert torch.equal(rot6d_to_rotmat(torch.tensor(IDENTITY_ROT6D)), torch.eye(3))
    rotmat = torch.from_numpy(Rotation.random(32, random_state=1).as_matrix())
    torch.testing.assert_close(rot6d_to_rotmat(rotmat_to_rot6d(rotmat)), rotmat)
    # the 6 numbers are the first two columns, column after column
    torch.testing.assert_close(rotmat_to_rot6d(rotmat)[:, :3], rotmat[:, :, 0])


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_axis_angle_to_rotmat_matches_scipy(dtype):
    rng = np.random.default_rng(2)
    axes = rng.normal(size=(50, 3))
    axes /= np.linalg.norm(axes, axis=1, keepdims=True)
    angles = np.concatenate([[0.0, 1e-9, 1e-4, np.pi - 1e-6, np.pi], rng.uniform(0, np.pi, 45)])
    rotvec = axes * angles[:, None]
    got = axis_angle_to_rotmat(torch.from_numpy(rotvec).to(dtype)).double().numpy()
    tol = 1e-6 if dtype == torch.float32 else 1e-12
    np.testing.assert_allclose(got, Rotation.from_rotvec(rotvec).as_matrix(), atol=tol)


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_rotmat_to_axis_angle_matches_scipy(dtype):
    rng = np.random.default_rng(3)
    axes = rng.normal(size=(60, 3))
    axes /= np.linalg.norm(axes, axis=1, keepdims=True)
    angles = np.concatenate([[0.0, 1e-7, 1e-3, np.pi - 1e-3, 3.1], rng.uniform(0, 3.1, 55)])
    rotvec = axes * angles[:, None]
    matrices = Rotation.from_rotvec(rotvec).as_matrix()
    got = rotmat_to_axis_angle(torch.from_numpy(matrices).to(dtype)).double().numpy()
    tol = 1e-4 if dtype == torch.float32 else 1e-9
    np.testing.assert_allclose(got, rotvec, atol=tol)


def test_rotmat_to_axis_angle_at_pi_gives_the_same_rotation():
    axes = torch.eye(3, dtype=torch.float64) + torch.tensor([[0.0, 0.3, -0.2]], dtype=torch.float64)
    rotvec = torch.nn.functional.normalize(axes, dim=-1) * torch.pi
    back = axis_angle_to_rotmat(rotmat_to_axis_angle(axis_angle_to_rotmat(rotvec)))
    torch.testing.assert_close(back, axis_angle_to_rotmat(rotvec))


def test_gradients():
    six = torch.randn(4, 6, dtype=torch.float64, requires_grad=True)
    assert torch.autograd.gradcheck(rot6d_to_rotmat, (six,))
    rotvec = (torch.randn(4, 3, dtype=torch.float64) * 0.5).requires_grad_()
    assert torch.autograd.gradcheck(axis_angle_to_rotmat, (rotvec,))
    tiny = (torch.randn(4, 3, dtype=torch.float64) * 1e-5).requires_grad_()
    assert torch.autograd.gradcheck(axis_angle_to_rotmat, (tiny,))
