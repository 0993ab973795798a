"""One inference path: ``predict`` (Predictor) and ``infer`` (predict_dataset) on the same crop
give the same float64 arrays, covariances formed in float64 from the distribution."""

import dataclasses

import numpy as np
import pytest
import torch

from handuq.cli import main
from handuq.data.crop import box_from_points
from handuq.data.dataset import HandDataset
from handuq.data.freihand import FreiHAND
from handuq.geometry import project_points
from handuq.inference.datasets import predict_dataset
from handuq.inference.images import HandBox, Predictor
from handuq.inference.outputs import hands_from_output, mirrored_crop_geometry
from handuq.models import build_model


@pytest.fixture(scope="module")
def hands(tmp_path_factory):
    root = tmp_path_factory.mktemp("synth") / "data"
    args = ["synth", "--out", str(root), "--n", "0", "--n-eval", "2", "--seed", "3"]
    assert main([*args, "--size", "96", "--quiet"]) == 0
    return FreiHAND(root, split="evaluation")


@pytest.fixture(scope="module")
def model():
    """An ill-conditioned covariance: the kinematic tree, its head moved off its start."""
    torch.manual_seed(0)
    model = build_model("tiny", head="kinematic_tree").eval()
    with torch.no_grad():
        for parameter in model.uncertainty_head.parameters():
            parameter.add_(0.02 * torch.randn_like(parameter))  # cond ~ 3e5
    return model


@pytest.mark.parametrize("is_right", [True, False])
def test_predict_and_infer_give_the_same_arrays(model, hands, is_right):
    """Covariances are equal bit for bit; positions to the float32 rounding of the
    dataset's stored ``K`` and box (its sample dicts hold float32): within 0.1 um."""
    source = [dataclasses.replace(raw, is_right=is_right) for raw in hands]
    dataset = HandDataset(source, crop_size=model.config.crop_size)
    inferred = predict_dataset(model, dataset, batch_size=1, full_covariance=True)
    predictor = Predictor(model, batch_size=1)
    for i, raw in enumerate(source):
        box = HandBox(tuple(box_from_points(project_points(raw.joints_m, raw.K))), is_right)
        [[hand]] = predictor.predict([raw.image_path], boxes=[[box]], K=raw.K, full_covariance=True)
        np.testing.assert_array_equal(hand.cov_m2, inferred.cov_m2[i])
        np.testing.assert_array_equal(hand.joint_cov_m2, inferred.joint_cov_m2[i])
        np.testing.assert_array_equal(hand.uncertainty_m2, inferred.uncertainty_m2[i])
        np.testing.assert_allclose(hand.joints_m, inferred.joints_m[i], rtol=0, atol=1e-7)
        np.testing.assert_allclose(hand.vertices_m, inferred.vertices_m[i], rtol=0, atol=1e-7)


def test_covariances_are_formed_in_float64(model, hands):
    """The float32 distribution's covariance, cast afterwards, differs; the float64 one is
    the inverse of the float64 precision to rounding."""
    img = HandDataset(list(hands), crop_size=model.config.crop_size)[0]["img"][None]
    with torch.no_grad():
        output = model(img)
    K = torch.eye(3, dtype=torch.float64)[None]
    arrays = hands_from_output(
        output, torch.zeros(1, 2), torch.ones(1), K, torch.tensor([True]), full_covariance=True
    )
    float32_cov = output.distribution.covariance.double()
    assert arrays.cov_m2.dtype == torch.float64
    assert (arrays.cov_m2 - float32_cov).abs().max() > 0
    precision = torch.linalg.inv(output.distribution.to(torch.float64).covariance)
    identity = arrays.cov_m2[0] @ precision[0]
    torch.testing.assert_close(identity, torch.eye(63, dtype=torch.float64), atol=1e-8, rtol=0)


def test_mirrored_crop_geometry():
    center = torch.tensor([[10.0, 5.0], [10.0, 5.0]], dtype=torch.float64)
    K = torch.tensor([[100.0, 0.0, 30.0], [0.0, 100.0, 20.0], [0.0, 0.0, 1.0]]).double()
    width = torch.tensor([64.0, 64.0], dtype=torch.float64)
    seen_center, seen_K = mirrored_crop_geometry(center, K.repeat(2, 1, 1), width, [True, False])
    assert seen_center.tolist() == [[10.0, 5.0], [53.0, 5.0]]
    assert seen_K[0, 0, 2] == 30.0 and seen_K[1, 0, 2] == 33.0 and seen_K[1, 1, 2] == 20.0
