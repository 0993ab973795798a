"""HandLayer against an independent float64 linear-blend-skinning written here in numpy."""

from __future__ import annotations

import dataclasses
import os

import numpy as np
import pytest
import torch

from handuq.errors import InputError
from handuq.hand import (
    HandLayer,
    build_hand_layer,
    default_mano_path,
    load_mano,
    procedural_mano,
)
from handuq.topology import FREIHAND_FINGERTIP_VERTEX_IDS, MANO_TO_OPENPOSE


def _rodrigues(axis_angle: np.ndarray) -> np.ndarray:
    """(3,) -> (3, 3), float64."""
    angle = np.linalg.norm(axis_angle)
    if angle < 1e-12:
        return np.eye(3)
    k = axis_angle / angle
    skew = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    return np.eye(3) + np.sin(angle) * skew + (1 - np.cos(angle)) * skew @ skew


def _reference_lbs(mano, rotmats, betas, transl, tips=(744, 320, 443, 554, 671)):
    """MANO forward pass for one sample, per joint in a loop: (joints21, vertices)."""
    shaped = mano.v_template + mano.shapedirs @ betas
    joints = mano.J_regressor @ shaped
    pose_feature = np.concatenate([(r - np.eye(3)).ravel() for r in rotmats[1:]])
    posed = shaped + mano.posedirs @ pose_feature
    parents = mano.kintree_table[0]
    world = []
    for j in range(16):
        local = np.eye(4)
        local[:3, :3] = rotmats[j]
        local[:3, 3] = joints[j] if j == 0 else joints[j] - joints[parents[j]]
        world.append(local if j == 0 else world[parents[j]] @ local)
    skin = np.zeros((len(posed), 4, 4))
    for j in range(16):
        offset = np.eye(4)
        offset[:3, 3] = -joints[j]
        skin += mano.weights[:, j, None, None] * (world[j] @ offset)
    homogeneous = np.concatenate([posed, np.ones((len(posed), 1))], axis=1)
    vertices = np.einsum("vab,vb->va", skin, homogeneous)[:, :3] + transl
    joints_posed = np.stack([w[:3, 3] for w in world]) + transl
    all_joints = np.concatenate([joints_posed, vertices[list(tips)]])
    return all_joints[list(MANO_TO_OPENPOSE)], vertices


@pytest.fixture(scope="module")
def mano_with_correctives():
    """The procedural hand with random pose correctives, so that posedirs are exercised."""
    data = procedural_mano()
    rng = np.random.default_rng(1)
    return dataclasses.replace(data, posedirs=1e-3 * rng.standard_normal(data.posedirs.shape))


@pytest.mark.parametrize("flat_hand_mean", [True, False])
def test_axis_angle_forward_matches_reference_lbs(mano_with_correctives, flat_hand_mean):
    mano = mano_with_correctives
    layer = HandLayer(mano, flat_hand_mean=flat_hand_mean).double()
    rng = np.random.default_rng(0)
    batch = 3
    orient = rng.normal(0, 1.0, (batch, 3))
    pose = rng.normal(0, 0.4, (batch, 45))
    betas = rng.normal(0, 1.0, (batch, 10))
    transl = rng.normal(0, 0.3, (batch, 3))
    out = layer.forward_axis_angle(*(torch.tensor(x) for x in (orient, pose, betas, transl)))
    assert out.joints_m.dtype == torch.float64
    for b in range(batch):
        full = pose[b] if flat_hand_mean else pose[b] + mano.hands_mean
        rotmats = np.stack([_rodrigues(orient[b]), *(_rodrigues(a) for a in full.reshape(15, 3))])
        joints, vertices = _reference_lbs(mano, rotmats, betas[b], transl[b])
        np.testing.assert_allclose(out.joints_m[b].numpy(), joints, atol=1e-7)
        np.testing.assert_allclose(out.vertices_m[b].numpy(), vertices, atol=1e-7)


def test_rotmat_forward_float32_matches_reference(mano_with_correctives):
    mano = mano_with_correctives
    layer = HandLayer(mano)
    rng = np.random.default_rng(2)
    rotmats = np.stack([_rodrigues(a) for a in rng.normal(0, 0.5, (16, 3))])
    betas = rng.normal(0, 1.0, 10)
    out = layer(
        torch.tensor(rotmats[None, :1], dtype=torch.float32),
        torch.tensor(rotmats[None, 1:], dtype=torch.float32),
        torch.tensor(betas[None], dtype=torch.float32),
    )
    joints, vertices = _reference_lbs(mano, rotmats, betas, np.zeros(3))
    np.testing.assert_allclose(out.joints_m[0].numpy(), joints, atol=2e-6)
    np.testing.assert_allclose(out.vertices_m[0].numpy(), vertices, atol=2e-6)


def test_tip_ids_faces_and_shape_errors():
    data = procedural_mano()
    layer = HandLayer(data, tip_vertex_ids=FREIHAND_FINGERTIP_VERTEX_IDS)
    eye = torch.eye(3).expand(2, 16, 3, 3)
    out = layer(eye[:, :1], eye[:, 1:], torch.zeros(2, 10))
    for slot, vertex in zip((4, 8, 12, 16, 20), FREIHAND_FINGERTIP_VERTEX_IDS, strict=True):
        torch.testing.assert_close(out.joints_m[:, slot], out.vertices_m[:, vertex])
    assert layer.faces.dtype == torch.long
    np.testing.assert_array_equal(layer.faces.numpy(), data.f)
    with pytest.raises(ValueError, match=r"hand_pose: expected shape \(2, 15, 3, 3\)"):
        layer(eye[:, :1], eye[:, 2:], torch.zeros(2, 10))
    with pytest.raises(ValueError, match=r"transl: expected shape \(2, 3\)"):
        layer(eye[:, :1], eye[:, 1:], torch.zeros(2, 10), torch.zeros(3))
    with pytest.raises(ValueError, match="betas"):
        layer.forward_axis_angle(torch.zeros(2, 3), torch.zeros(2, 45), torch.zeros(2, 9))


def test_global_rotation_and_translation_are_rigid_about_the_wrist():
    layer = HandLayer().double()
    generator = torch.Generator().manual_seed(0)
    pose = 0.3 * torch.randn(4, 45, generator=generator, dtype=torch.float64)
    betas = torch.randn(4, 10, generator=generator, dtype=torch.float64)
    orient = torch.randn(4, 3, generator=generator, dtype=torch.float64)
    shift = torch.randn(4, 3, generator=generator, dtype=torch.float64)
    base = layer.forward_axis_angle(torch.zeros_like(orient), pose, betas)
    moved = layer.forward_axis_angle(orient, pose, betas, shift)
    rot = torch.stack([torch.tensor(_rodrigues(o.numpy())) for o in orient])
    wrist = base.joints_m[:, :1]
    for name in ("joints_m", "vertices_m"):
        expected = (getattr(base, name) - wrist) @ rot.transpose(1, 2) + wrist + shift[:, None]
        torch.testing.assert_close(getattr(moved, name), expected)
    # a rotation keeps every distance
    torch.testing.assert_close(
        torch.cdist(moved.joints_m, moved.joints_m), torch.cdist(base.joints_m, base.joints_m)
    )


def test_zero_pose_is_the_template_and_gradients_flow():
    data = procedural_mano()
    layer = HandLayer(flat_hand_mean=True).double()
    pose = torch.zeros(1, 45, dtype=torch.float64, requires_grad=True)
    out = layer.forward_axis_angle(
        torch.zeros(1, 3, dtype=torch.float64), pose, torch.zeros(1, 10, dtype=torch.float64)
    )
    np.testing.assert_allclose(out.vertices_m[0].detach().numpy(), data.v_template, atol=1e-12)
    out.joints_m[:, 8].sum().backward()  # the index tip moves with index joints only
    grad = pose.grad.reshape(15, 3).abs().sum(dim=1)
    assert (grad[:3] > 0).all() and (grad[3:] == 0).all()


def test_default_mano_path_writes_once(tmp_path, monkeypatch):
    monkeypatch.setenv("HANDUQ_CACHE", str(tmp_path / "cache"))
    path = default_mano_path()
    assert path.parent == tmp_path / "cache" and path.suffix == ".npz"
    first = path.stat().st_mtime_ns
    os.utime(path, ns=(first - 10**9, first - 10**9))
    assert default_mano_path() == path and path.stat().st_mtime_ns == first - 10**9
    loaded = load_mano(path)
    np.testing.assert_array_equal(loaded.v_template, procedural_mano().v_template)
    explicit = default_mano_path(tmp_path / "other")
    assert explicit.parent == tmp_path / "other"
    assert HandLayer(path).faces.shape == (1538, 3)


def test_build_hand_layer(tmp_path):
    assert isinstance(build_hand_layer(None), HandLayer)
    with pytest.raises(InputError, match="not found") as caught:
        build_hand_layer(tmp_path / "MANO_RIGHT.pkl")
    assert str(tmp_path / "MANO_RIGHT.pkl") in str(caught.value)


def test_layer_keeps_mano_out_of_state_dict():
    layer = HandLayer()
    assert layer.state_dict() == {} and list(layer.parameters()) == []
    layer = layer.double()
    assert layer.mano.shapedirs.dtype == torch.float64 and layer.faces.dtype == torch.long
