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


def test_a_mano_tangent_head_gives_the_mesh_its_uncertainty_on_both_sides(hands):
    """The vertex blocks are the wrist-relative vertex Gaussian's, mirrored for a left hand
    (``D B D``) as the joints' are; its factor's x rows change sign; ``predict`` writes each
    vertex's sigma, and the evaluation scores the vertices."""
    torch.manual_seed(0)
    model = build_model("tiny", head="mano_tangent").eval()
    img = HandDataset(list(hands), crop_size=model.config.crop_size)[0]["img"][None]
    with torch.no_grad():
        output = model(img.expand(2, -1, -1, -1))
        arrays = hands_from_output(
            output, torch.zeros(2, 2), torch.ones(2), torch.eye(3, dtype=torch.float64)
            .expand(2, 3, 3), torch.tensor([True, False]), full_covariance=True,
        )  # fmt: skip
        mesh = output.distribution.to(torch.float64).vertex_gaussian()
    blocks = mesh.joint_covariance
    flip = torch.diag(torch.tensor([-1.0, 1.0, 1.0], dtype=torch.float64))
    torch.testing.assert_close(arrays.vertex_cov_m2[0], blocks[0])
    torch.testing.assert_close(arrays.vertex_cov_m2[1], flip @ blocks[1] @ flip)
    factor = mesh.cov_factor[1].reshape(778, 3, -1)
    mirrored = arrays.vertex_factor_m[1].reshape(778, 3, -1)
    torch.testing.assert_close(mirrored[:, 0], -factor[:, 0])
    torch.testing.assert_close(mirrored[:, 1:], factor[:, 1:])
    dense_block = (factor[5] @ factor[5].T) + mesh.log_var[1, 0].exp() * torch.eye(3).double()
    torch.testing.assert_close(blocks[1, 5], dense_block)

    raw = hands[0]
    box = HandBox(tuple(box_from_points(project_points(raw.joints_m, raw.K))), True)
    [[hand]] = Predictor(model, batch_size=1).predict([raw.image_path], boxes=[[box]], K=raw.K)
    assert hand.vertex_sigma_m.shape == (778, 3) and hand.vertex_factor_m is None
    assert np.isfinite(hand.vertex_sigma_m).all() and (hand.vertex_sigma_m > 0).all()
    assert "vertex_sigma_m" in hand.to_json() and "vertex_factor_m" not in hand.to_json()

    dataset = HandDataset(list(hands), crop_size=model.config.crop_size)
    inferred = predict_dataset(model, dataset, batch_size=1, full_covariance=True)
    assert inferred.vertex_cov_m2.shape == (2, 778, 3, 3)
    np.testing.assert_allclose(
        np.sqrt(np.diagonal(inferred.vertex_cov_m2[0], axis1=-2, axis2=-1)),
        hand.vertex_sigma_m,
        rtol=1e-6,
    )
    from handuq.demo.run import vertex_uncertainty
    from handuq.evaluation.evaluate import evaluate_method

    result = evaluate_method(
        inferred.gt_joints_m, inferred.gt_vertices_m, inferred.joints_m, inferred.vertices_m,
        inferred.joint_cov_m2, bootstrap=0, vertex_uncertainty=vertex_uncertainty(inferred),
    )  # fmt: skip
    vertices = result.metrics["vertices"]
    assert set(vertices["coverage"]) == {"0.5", "0.68", "0.9", "0.95", "0.99"}
    assert np.isfinite(vertices["nll_mesh"]) and vertices["mpvpe_mm"] > 0
