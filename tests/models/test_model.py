"""One parametrised test over the model presets x the head registry, and the model's camera."""

import pytest
import torch
from checkpoint_helpers import assert_same_outputs
from scipy.spatial.transform import Rotation

from handuq.geometry import focal_length_px, project_points
from handuq.hand import HandLayer
from handuq.models import (
    MODEL_PRESETS,
    ModelOutput,
    build_model,
    load_model,
    save_model_checkpoint,
)
from handuq.models.config import ArchitectureConfig
from handuq.topology import NUM_HAND_POSE_JOINTS, NUM_JOINTS, NUM_VERTICES, OUT_DIM
from handuq.uncertainty.gaussian import JointGaussian
from handuq.uncertainty.heads import HEAD_KINDS

CPU_PRESETS = [name for name in MODEL_PRESETS if name != "hamer"]  # hamer: see test_checkpoint


@pytest.fixture(scope="module")
def hand_layer():
    return HandLayer()


@pytest.mark.parametrize("head", HEAD_KINDS)
@pytest.mark.parametrize("preset", CPU_PRESETS)
def test_forward_every_preset_and_head(preset, head, hand_layer):
    torch.manual_seed(0)
    model = build_model(preset, head=head, hand_layer=hand_layer)
    crop = model.crop_size
    img = torch.randn(2, 3, crop, crop)
    out = model(img)

    assert isinstance(out, ModelOutput)
    expected = {
        "joints_m": (2, NUM_JOINTS, 3),
        "vertices_m": (2, NUM_VERTICES, 3),
        "joints_2d_crop": (2, NUM_JOINTS, 2),
        "cam": (2, 3),
        "cam_t": (2, 3),
        "global_orient": (2, 1, 3, 3),
        "hand_pose": (2, NUM_HAND_POSE_JOINTS, 3, 3),
        "betas": (2, 10),
    }
    for name, shape in expected.items():
        value = getattr(out, name)
        assert value.shape == shape, name
        assert value.dtype == torch.float32, name
        assert torch.isfinite(value).all(), name
    rotations = torch.cat([out.global_orient, out.hand_pose], dim=1)
    eye = torch.eye(3).expand_as(rotations)
    torch.testing.assert_close(rotations @ rotations.transpose(-1, -2), eye, atol=1e-5, rtol=0)

    dist = out.distribution
    if head == "deterministic":
        assert dist is None
        assert not model.predicts_uncertainty
    else:
        assert isinstance(dist, JointGaussian)
        assert torch.equal(dist.mean, out.joints_m)
        cov = dist.covariance
        assert cov.shape == (2, OUT_DIM, OUT_DIM)
        torch.testing.assert_close(cov, cov.transpose(1, 2))
        assert (torch.diagonal(cov, dim1=1, dim2=2) > 0).all()
        assert dist.uncertainty.shape == (2, NUM_JOINTS) and (dist.uncertainty > 0).all()
        assert torch.isfinite(dist.log_prob(out.joints_m + 0.01)).all()
        assert dist.rsample((3,)).shape == (3, 2, NUM_JOINTS, 3)

    # every trainable parameter is reached by the losses' inputs
    loss = out.joints_m.sum() + out.joints_2d_crop.sum() + out.cam.sum()
    if dist is not None:
        loss = loss + dist.log_prob(out.joints_m.detach() + 0.01).sum()
    loss.backward()
    no_grad = [n for n, p in model.named_parameters() if p.requires_grad and p.grad is None]
    assert no_grad == []


def test_camera_is_hamers_perspective_projection(hand_layer):
    torch.manual_seed(1)
    model = build_model("tiny", head="deterministic", hand_layer=hand_layer).eval()
    crop = model.crop_size
    out = model(torch.randn(3, 3, crop, crop))
    s, tx, ty = out.cam.double().unbind(-1)
    focal = 5000.0 * crop / 256.0
    assert focal_length_px(256) == 5000.0
    expected_t = torch.stack([tx, ty, 2 * focal / (crop * s + 1e-9)], dim=-1)
    torch.testing.assert_close(out.cam_t.double(), expected_t, rtol=1e-6, atol=0)
    K = torch.tensor([[focal / crop, 0, 0], [0, focal / crop, 0], [0, 0, 1]], dtype=torch.float64)
    expected_2d = project_points(out.joints_m.double() + out.cam_t.double()[:, None], K)
    torch.testing.assert_close(out.joints_2d_crop.double(), expected_2d, rtol=1e-5, atol=1e-7)


def test_only_the_centre_columns_are_seen(hand_layer):
    torch.manual_seed(2)
    model = build_model("tiny", head="ours", hand_layer=hand_layer).eval()
    crop, margin = model.crop_size, model.crop_size // 8
    img = torch.randn(1, 3, crop, crop)
    changed = img.clone()
    changed[..., :margin] = 5.0
    changed[..., crop - margin :] = -5.0
    a, b = model(img), model(changed)
    assert torch.equal(a.joints_m, b.joints_m)
    assert torch.equal(a.distribution.covariance, b.distribution.covariance)
    changed[..., margin] += 1.0
    assert not torch.equal(model(changed).joints_m, a.joints_m)


def test_float64_and_bf16_autocast(hand_layer):
    torch.manual_seed(3)
    model = build_model("tiny", head="full", hand_layer=hand_layer).eval()
    img = torch.randn(2, 3, model.crop_size, model.crop_size)
    with torch.autocast("cpu", dtype=torch.bfloat16):
        mixed = model(img)
    assert mixed.joints_m.dtype == torch.float32
    assert torch.isfinite(mixed.distribution.covariance).all()
    double = model.double()(img.double())
    assert double.joints_m.dtype == torch.float64
    assert double.distribution.covariance.dtype == torch.float64


def test_bad_names_and_shapes_are_refused(hand_layer):
    with pytest.raises(ValueError, match="unknown model preset 'huge'; valid: hamer, small, tiny"):
        build_model("huge", hand_layer=hand_layer)
    with pytest.raises(
        ValueError, match="unknown head kind 'gaussian'; valid: deterministic, diagonal"
    ):
        build_model("tiny", head="gaussian", hand_layer=hand_layer)
    model = build_model("tiny", hand_layer=hand_layer)
    with pytest.raises(
        ValueError, match=r"expected shape \(B, 3, 128, 128\), got \(1, 3, 256, 256\)"
    ):
        model(torch.zeros(1, 3, 256, 256))


def test_fresh_model_starts_at_hamers_mean_parameters(hand_layer):
    """With the readouts' weights zeroed the model outputs its initial parameters: the wrist
    unrotated, the fingers at the hand model's ``hands_mean``, zero betas, ``s = 4``."""
    model = build_model("tiny", head="deterministic", hand_layer=hand_layer)
    with torch.no_grad():
        for readout in (model.mano_head.decpose, model.mano_head.decshape, model.mano_head.deccam):
            readout.weight.zero_()
    out = model(torch.randn(1, 3, model.crop_size, model.crop_size))
    hands_mean = hand_layer.hands_mean.double().reshape(-1, 3).numpy()
    expected = torch.from_numpy(Rotation.from_rotvec(hands_mean).as_matrix())
    torch.testing.assert_close(out.hand_pose[0].double(), expected, atol=1e-6, rtol=0)
    torch.testing.assert_close(out.global_orient[0, 0], torch.eye(3))
    assert torch.equal(out.betas, torch.zeros(1, 10))
    assert out.cam.tolist() == [[4.0, 0.0, 0.0]]


def test_wide_cnn_doubles_the_convnet_and_survives_a_checkpoint(tmp_path):
    """``wide-cnn`` is ``tiny-cnn`` with every ConvNet width doubled (hand-counted widths and
    parameters); a saved ``wide-cnn`` loads back at its width with the same outputs. (Its own
    float32 hand layer: the module's is made float64 by the autocast test.)"""
    hand_layer = HandLayer()

    def conv_widths(model):
        return [m.out_channels for m in model.backbone.features if isinstance(m, torch.nn.Conv2d)]

    narrow = build_model("tiny-cnn", hand_layer=hand_layer)
    wide = build_model("wide-cnn", hand_layer=hand_layer)
    assert conv_widths(narrow) == [32, 32, 64, 64, 128, 128]
    assert conv_widths(wide) == [64, 64, 128, 128, 256, 256]

    def count(model):
        return sum(p.numel() for p in model.backbone.parameters())

    def convnet(w):  # convolutions without bias, batch-norm scale and shift, 1 x 1 projection
        convs = [(3, w, 4), (w, w, 3), (w, 2 * w, 3), (2 * w, 2 * w, 3), (2 * w, 4 * w, 3)]
        convs.append((4 * w, 4 * w, 3))
        return sum(i * o * k * k + 2 * o for i, o, k in convs) + 4 * w * 96 + 96

    assert (count(narrow), count(wide)) == (convnet(32), convnet(64))
    torch.manual_seed(0)
    path = tmp_path / "wide.ckpt"
    save_model_checkpoint(wide, path)
    assert_same_outputs(wide, load_model(path, hand_layer=hand_layer), torch.rand(2, 3, 128, 128))
    with pytest.raises(ValueError, match="cnn_width: expected a positive integer, got 0"):
        ArchitectureConfig(**{**narrow.config.to_dict(), "cnn_width": 0})
