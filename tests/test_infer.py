"""``handuq infer`` -> ``handuq evaluate``: a checkpoint's predictions on a split, evaluated."""

import json

import numpy as np
import pytest
import torch

from handuq.cli import main
from handuq.data.dataset import HandDataset
from handuq.data.freihand import FreiHAND
from handuq.data.ho3d import openpose_to_ho3d_covariance
from handuq.data.synth import generate_dataset
from handuq.evaluation.evaluate import evaluate
from handuq.evaluation.io import _ho3d_covariance
from handuq.inference import predict_dataset
from handuq.models import build_model, save_model_checkpoint


@pytest.fixture(scope="module")
def setup(tmp_path_factory):
    root = tmp_path_factory.mktemp("infer")
    data = generate_dataset(root / "data", n_train=0, n_eval=6, seed=1, size_px=64)
    torch.manual_seed(0)
    model = build_model("tiny", head="ours", num_samples=4)
    ckpt = root / "ours.ckpt"
    save_model_checkpoint(model, ckpt)
    return root, data, ckpt, model


def test_infer_then_evaluate_matches_the_library_path(setup):
    root, data, ckpt, model = setup
    out = root / "pred"
    argv = ["infer", "--checkpoint", str(ckpt), "--dataset", "synthetic", "--root", str(data)]
    assert main([*argv, "--full-covariance", "--out", str(out)]) == 0
    xyz, verts = json.loads((out / "pred.json").read_text())
    with np.load(out / "uncertainty.npz") as arrays:
        cov, joint_cov = arrays["cov"], arrays["joint_cov"]
    assert np.shape(xyz) == (6, 21, 3) and np.shape(verts) == (6, 778, 3)
    assert cov.shape == (6, 63, 63) and joint_cov.shape == (6, 21, 3, 3)

    reference = predict_dataset(
        model, HandDataset(FreiHAND(data, "evaluation"), crop_size=model.crop_size),
        full_covariance=True,
    )  # fmt: skip
    np.testing.assert_allclose(xyz, reference.joints_m, rtol=1e-6, atol=1e-9)
    np.testing.assert_allclose(cov, reference.cov_m2, rtol=1e-6, atol=1e-15)

    eval_out = root / "eval"
    assert main(["evaluate", "--gt", str(data), "--pred", str(out / "pred.json"),
                 "--uncertainty", str(out / "uncertainty.npz"), "--bootstrap", "0",
                 "--out", str(eval_out)]) == 0  # fmt: skip
    metrics = json.loads((eval_out / "metrics.json").read_text())
    expected = evaluate(
        reference.gt_joints_m, reference.gt_vertices_m, reference.joints_m,
        reference.vertices_m, reference.cov_m2, bootstrap=0,
    )  # fmt: skip
    for key in ("pa_mpjpe_mm", "pa_mpvpe_mm", "ausc", "ause", "pearson", "nll"):
        assert metrics[key] == pytest.approx(expected[key], rel=1e-6, abs=1e-7), key


def test_predictions_are_in_the_camera_frame(setup):
    _, data, _, model = setup
    reference = predict_dataset(model, HandDataset(FreiHAND(data, "evaluation"), crop_size=128))
    # HaMeR's crop-to-full camera puts the hand in front of the camera, near the box's ray.
    assert (reference.joints_m[..., 2] > 0).all()


def test_ho3d_covariance_conversion_inverts_the_evaluators():
    rng = np.random.default_rng(0)
    a = rng.normal(size=(3, 63, 63))
    cov = a @ a.transpose(0, 2, 1)
    np.testing.assert_allclose(_ho3d_covariance(openpose_to_ho3d_covariance(cov)), cov)
    blocks = np.stack([cov[:, 3 * j : 3 * j + 3, 3 * j : 3 * j + 3] for j in range(21)], axis=1)
    converted = openpose_to_ho3d_covariance(cov)
    converted_blocks = np.stack(
        [converted[:, 3 * j : 3 * j + 3, 3 * j : 3 * j + 3] for j in range(21)], axis=1
    )
    np.testing.assert_allclose(openpose_to_ho3d_covariance(blocks), converted_blocks)


def test_wrong_checkpoint_is_one_line_error(tmp_path, capsys):
    bad = tmp_path / "bad.ckpt"
    bad.write_bytes(b"not a checkpoint")
    code = main(["infer", "--checkpoint", str(bad), "--dataset", "freihand", "--root",
                 str(tmp_path), "--out", str(tmp_path / "o")])  # fmt: skip
    assert code == 2
    err = capsys.readouterr().err.strip()
    assert "bad.ckpt" in err and len(err.splitlines()) == 1


def test_left_hands_come_back_in_their_own_frame(setup):
    """A left hand is mirrored into a right one by the dataset; predict_dataset mirrors every
    output back, so it agrees with the Predictor, which sees the original image."""
    import dataclasses

    from handuq.data.crop import box_from_points
    from handuq.data.render import project_points
    from handuq.predict import HandBox, Predictor

    _, data, ckpt, model = setup
    source = [dataclasses.replace(raw, is_right=False) for raw in FreiHAND(data, "evaluation")]
    ours = predict_dataset(model, HandDataset(source, crop_size=model.crop_size))
    predictor = Predictor.from_checkpoint(ckpt)
    for i, raw in enumerate(source[:2]):
        box = HandBox(tuple(box_from_points(project_points(raw.joints_m, raw.K))), False)
        [[hand]] = predictor.predict([raw.image_path], boxes=[[box]], K=raw.K)
        np.testing.assert_allclose(ours.joints_m[i], hand.joints_m, atol=1e-6)
        np.testing.assert_allclose(ours.joint_cov_m2[i], hand.joint_cov_m2, rtol=1e-4, atol=1e-7)
        np.testing.assert_allclose(ours.gt_joints_m[i], raw.joints_m, atol=1e-6)
