"""``handuq infer`` -> ``handuq evaluate``: a checkpoint's predictions on a split, evaluated."""

import hashlib
import json
import os
import signal

import numpy as np
import pytest
import torch

from handuq.cli import main
from handuq.data.dataset import HandDataset
from handuq.data.freihand import FreiHAND
from handuq.data.synth import generate_dataset
from handuq.evaluation.evaluate import evaluate
from handuq.inference.datasets import DatasetPredictions, predict_dataset
from handuq.models import build_model, save_model_checkpoint
from handuq.signals import Stopped


@pytest.fixture(scope="module")
def setup(tmp_path_factory):
    root = tmp_path_factory.mktemp("infer")
    data = generate_dataset(root / "data", n_train=0, n_eval=6, seed=1, size_px=64)
    torch.manual_seed(0)
    model = build_model("tiny", head="ours")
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


def test_a_mano_tangent_heads_mesh_uncertainty_goes_through_infer_to_evaluate(setup, tmp_path):
    """``uncertainty.npz`` carries the vertex blocks, factor and noise of ``predict_dataset``;
    ``handuq evaluate`` scores them as the library does, and without the factor (the blocks
    alone) everything but the mesh's NLL."""
    from handuq.demo.run import vertex_uncertainty
    from handuq.evaluation.evaluate import VertexUncertainty

    _, data, _, _ = setup
    torch.manual_seed(0)
    model = build_model("tiny", head="mano_tangent")
    ckpt = tmp_path / "mano_tangent.ckpt"
    save_model_checkpoint(model, ckpt)
    out = tmp_path / "pred"
    assert main(["infer", "--checkpoint", str(ckpt), "--dataset", "synthetic", "--root",
                 str(data), "--out", str(out), "--full-covariance"]) == 0  # fmt: skip
    reference = predict_dataset(
        model, HandDataset(FreiHAND(data, "evaluation"), crop_size=model.crop_size),
        full_covariance=True,
    )  # fmt: skip
    with np.load(out / "uncertainty.npz") as arrays:
        entries = dict(arrays)
    np.testing.assert_allclose(entries["vertex_cov"], reference.vertex_cov_m2, rtol=1e-6)
    np.testing.assert_allclose(entries["vertex_noise"], reference.vertex_noise_m2, rtol=1e-6)
    assert entries["vertex_factor"].dtype == np.float32  # 1.2 MB a hand, not 2.4
    blocks_only = tmp_path / "blocks_only.npz"
    np.savez(
        blocks_only,
        **{k: v for k, v in entries.items() if k not in ("vertex_factor", "vertex_noise")},
    )
    given = vertex_uncertainty(reference)
    for path, vertex in ((out / "uncertainty.npz", given), (blocks_only,
                         VertexUncertainty(given.cov_m2))):  # fmt: skip
        eval_out = tmp_path / f"eval_{path.stem}"
        assert main(["evaluate", "--gt", str(data), "--pred", str(out / "pred.json"),
                     "--uncertainty", str(path), "--bootstrap", "0",
                     "--out", str(eval_out)]) == 0  # fmt: skip
        vertices = json.loads((eval_out / "metrics.json").read_text())["vertices"]
        expected = evaluate(
            reference.gt_joints_m, reference.gt_vertices_m, reference.joints_m,
            reference.vertices_m, reference.joint_cov_m2, bootstrap=0, vertex_uncertainty=vertex,
        )["vertices"]  # fmt: skip
        assert ("nll_mesh" in vertices) == (vertex.factor_m is not None)
        for key, value in expected.items():
            if isinstance(value, float):
                assert vertices[key] == pytest.approx(value, rel=1e-5, abs=1e-6), key
        assert vertices["coverage"] == pytest.approx(expected["coverage"], rel=1e-5)


def test_predictions_are_in_the_camera_frame(setup):
    _, data, _, model = setup
    reference = predict_dataset(model, HandDataset(FreiHAND(data, "evaluation"), crop_size=128))
    # HaMeR's crop-to-full camera puts the hand in front of the camera, near the box's ray.
    assert (reference.joints_m[..., 2] > 0).all()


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
    from handuq.geometry import project_points
    from handuq.inference.images import HandBox, Predictor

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


def _infer(ckpt, data, out, *extra):
    return main(["infer", "--checkpoint", str(ckpt), "--dataset", "synthetic", "--root",
                 str(data), "--out", str(out), *extra])  # fmt: skip


def test_uncertainty_records_the_digest_of_its_prediction_file(setup, tmp_path):
    """Catches: ``infer`` not writing ``pred_sha256``, or hashing other bytes than the
    ``pred.json`` it writes."""
    _, data, ckpt, _ = setup
    assert _infer(ckpt, data, tmp_path / "out") == 0
    with np.load(tmp_path / "out" / "uncertainty.npz") as arrays:
        recorded = str(arrays["pred_sha256"])
    assert recorded == hashlib.sha256((tmp_path / "out" / "pred.json").read_bytes()).hexdigest()


def test_a_run_stopped_between_its_two_writes_is_refused_by_evaluate(
    setup, tmp_path, capsys, monkeypatch
):
    """A second ``infer`` into the same folder is stopped (SIGTERM) after its first output file
    and before its second. Catches: the pair not being verifiable (no digest written, or
    ``evaluate`` not checking it): the old and the new file were then evaluated together."""
    _, data, ckpt, _ = setup
    out = tmp_path / "out"
    assert _infer(ckpt, data, out) == 0
    torch.manual_seed(1)
    other = tmp_path / "other.ckpt"
    save_model_checkpoint(build_model("tiny", head="ours"), other)
    replace, renamed = os.replace, []

    def stopped_at_the_second_file(src, dst):
        renamed.append(dst)
        if len(renamed) == 2:
            raise Stopped(signal.SIGTERM)
        replace(src, dst)

    monkeypatch.setattr("handuq.fileio.os.replace", stopped_at_the_second_file)
    assert _infer(other, data, out) == 128 + signal.SIGTERM
    monkeypatch.undo()
    capsys.readouterr()
    pair = ["--pred", str(out / "pred.json"), "--uncertainty", str(out / "uncertainty.npz")]
    assert main(["evaluate", "--gt", str(data), *pair, "--out", str(tmp_path / "eval")]) == 2
    err = capsys.readouterr().err.splitlines()
    assert len(err) == 1 and err[0].startswith("handuq evaluate: error: ")
    assert str(out / "uncertainty.npz") in err[0] and str(out / "pred.json") in err[0]
    assert "pred_sha256 does not match" in err[0]
    assert not (tmp_path / "eval" / "metrics.json").exists()


def test_a_deterministic_run_removes_the_previous_uncertainty(setup, tmp_path):
    """Catches: an earlier run's ``uncertainty.npz`` left beside a new deterministic
    ``pred.json`` it does not belong to."""
    _, data, ckpt, _ = setup
    out = tmp_path / "out"
    assert _infer(ckpt, data, out) == 0
    deterministic = tmp_path / "det.ckpt"
    save_model_checkpoint(build_model("tiny", head="deterministic"), deterministic)
    assert _infer(deterministic, data, out) == 0
    assert sorted(p.name for p in out.iterdir()) == ["pred.json"]


def test_first_non_finite_names_the_first_bad_sample():
    """Catches: reporting a position instead of the dataset's sample index, or missing a
    NaN that is only in the full covariance."""
    n = 4
    predictions = DatasetPredictions(
        joints_m=np.zeros((n, 21, 3)), vertices_m=np.zeros((n, 778, 3)),
        joint_cov_m2=np.tile(np.eye(3), (n, 21, 1, 1)), cov_m2=np.tile(np.eye(63), (n, 1, 1)),
        gt_joints_m=np.zeros((n, 21, 3)), gt_vertices_m=np.zeros((n, 778, 3)),
        index=np.arange(10, 10 + n), extras={},
    )  # fmt: skip
    assert predictions.first_non_finite() is None
    predictions.vertices_m[3, 5, 0] = np.inf
    predictions.cov_m2[2, 7, 9] = np.nan
    assert predictions.first_non_finite() == (12, "cov_m2")
    predictions.joints_m[2, 0, 0] = np.nan
    assert predictions.first_non_finite() == (12, "joints_m")
