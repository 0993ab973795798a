import json

import numpy as np
import pytest

from handuq.errors import InputError
from handuq.evaluation.io import (
    file_sha256,
    load_ground_truth,
    load_predictions,
    load_uncertainty,
)

from .conftest import make_hands, random_full_cov, random_joint_cov
from .files import write_gt, write_pred, write_release_uncertainty


@pytest.mark.parametrize("dataset", ["freihand", "ho3d"])
def test_round_trip_in_each_convention(tmp_path, dataset):
    gt_j, gt_v, pred_j, pred_v = make_hands(3)
    write_gt(tmp_path / "gt", gt_j, gt_v, dataset)
    j, v = load_ground_truth(tmp_path / "gt", dataset)
    np.testing.assert_allclose(j, gt_j)
    np.testing.assert_allclose(v, gt_v)
    write_pred(tmp_path / "pred.json", pred_j, pred_v, dataset)
    j, v = load_predictions(tmp_path / "pred.json", dataset, 3)
    np.testing.assert_allclose(j, pred_j)
    scalar = np.random.default_rng(0).random((3, 21))
    write_release_uncertainty(tmp_path / "u.json", scalar, dataset)
    u = load_uncertainty(tmp_path / "u.json", dataset, 3)
    np.testing.assert_allclose(u.scalar, scalar)
    assert not u.has_distribution


def test_ho3d_covariances_are_reordered_and_flipped(tmp_path):
    cov = random_full_cov(2, seed=1)
    # the file is in HO3D's convention: its slot 1 is OpenPose joint 5; y and z flip sign
    np.savez(tmp_path / "c.npz", cov=cov)
    u = load_uncertainty(tmp_path / "c.npz", "ho3d", 2)
    sign = np.array([1, -1, -1])
    np.testing.assert_allclose(u.joint_cov[:, 5], cov[:, 3:6, 3:6] * np.outer(sign, sign))
    np.testing.assert_allclose(u.cov[:, 15:18, 15:18], cov[:, 3:6, 3:6] * np.outer(sign, sign))
    blocks = random_joint_cov(2, seed=2)
    np.savez(tmp_path / "b.npz", joint_cov=blocks)
    u = load_uncertainty(tmp_path / "b.npz", "freihand", 2)
    np.testing.assert_allclose(u.joint_cov, blocks)
    np.testing.assert_allclose(u.scalar, np.trace(blocks, axis1=-2, axis2=-1))
    assert u.cov is None and u.has_distribution


def _bad(tmp_path, name, content):
    path = tmp_path / name
    path.write_text(content)
    return path


def _expect(match, sample, call):
    with pytest.raises(InputError, match=match) as info:
        call()
    assert info.value.sample == sample
    assert "\n" not in str(info.value)
    return info.value


def test_bad_points(tmp_path):
    gt_j, gt_v, pred_j, pred_v = make_hands(4)
    j = pred_j.tolist()
    j[2] = j[2][:20]
    path = _bad(tmp_path, "p.json", json.dumps([j, pred_v.tolist()]))
    err = _expect("expected 21 x 3", 2, lambda: load_predictions(path))
    assert str(path) in str(err)
    v = pred_v.tolist()
    v[3] = v[3][:777]
    path = _bad(tmp_path, "p.json", json.dumps([pred_j.tolist(), v]))
    _expect("expected 778 x 3", 3, lambda: load_predictions(path))
    j = pred_j.tolist()
    j[1][4][2] = float("nan")  # Python's json writes NaN, which is not JSON
    path = _bad(tmp_path, "p.json", json.dumps([j, pred_v.tolist()]))
    _expect("NaN or infinite", 1, lambda: load_predictions(path))
    j[1][4][2] = float("inf")
    path = _bad(tmp_path, "p.json", json.dumps([j, pred_v.tolist()]))
    _expect("NaN or infinite", 1, lambda: load_predictions(path))
    path = _bad(tmp_path, "p.json", json.dumps([pred_j.tolist(), pred_v.tolist()]))
    _expect("3 samples|4 samples", None, lambda: load_predictions(path, num_hands=3))
    path = _bad(tmp_path, "p.json", json.dumps([pred_j.tolist(), pred_v[:3].tolist()]))
    _expect("vertex sets", None, lambda: load_predictions(path))
    path = _bad(tmp_path, "p.json", json.dumps(pred_j.tolist()))
    _expect(r"\[xyz_list, verts_list\]", None, lambda: load_predictions(path))


def test_bad_json_and_missing_files(tmp_path):
    _, _, pred_j, pred_v = make_hands(2)
    text = json.dumps([pred_j.tolist(), pred_v.tolist()])
    path = _bad(tmp_path, "p.json", text[: len(text) // 2])
    _expect("malformed or truncated JSON", None, lambda: load_predictions(path))
    path = _bad(tmp_path, "p.json", "[[1, 2,, 3]]")
    _expect("malformed or truncated JSON", None, lambda: load_predictions(path))
    _expect("file not found", None, lambda: load_predictions(tmp_path / "none.json"))
    _expect("file not found", None, lambda: load_ground_truth(tmp_path / "nowhere"))
    _expect("file not found", None, lambda: load_uncertainty(tmp_path / "none.npz"))
    gt_j, gt_v, _, _ = make_hands(3)
    write_gt(tmp_path / "gt", gt_j, gt_v[:2])
    _expect("2 samples", None, lambda: load_ground_truth(tmp_path / "gt"))


def test_bad_uncertainty(tmp_path):
    scalar = np.random.default_rng(0).random((4, 21))
    path = _bad(tmp_path, "u.json", json.dumps(scalar.tolist()))  # missing the outer list
    _expect("release format", None, lambda: load_uncertainty(path))
    rows = scalar.tolist()
    rows[2] = rows[2][:20]
    path = _bad(tmp_path, "u.json", json.dumps([rows]))
    _expect("expected 21 numbers", 2, lambda: load_uncertainty(path))
    rows = scalar.copy()
    rows[3, 7] = -1.0
    path = _bad(tmp_path, "u.json", json.dumps([rows.tolist()]))
    _expect("negative uncertainty", 3, lambda: load_uncertainty(path))
    path = _bad(tmp_path, "u.json", json.dumps([scalar.tolist()]))
    _expect("4 samples", None, lambda: load_uncertainty(path, num_hands=5))

    cov = random_full_cov(3, seed=1)
    bad = cov.copy()
    bad[1, 0, 5] += 1e-3
    np.savez(tmp_path / "c.npz", cov=bad)
    _expect("not symmetric", 1, lambda: load_uncertainty(tmp_path / "c.npz"))
    bad = cov.copy()
    bad[2, 10, 10] = -1e-5
    np.savez(tmp_path / "c.npz", cov=bad)
    _expect("negative variance", 2, lambda: load_uncertainty(tmp_path / "c.npz"))
    bad = cov.copy()
    v = np.ones(63) / np.sqrt(63)
    bad[0] -= 2 * np.linalg.eigvalsh(cov[0])[-1] * np.outer(v, v)  # one negative eigenvalue
    bad[0][np.diag_indices(63)] = np.abs(np.diag(bad[0]))  # keep variances non-negative
    np.savez(tmp_path / "c.npz", cov=bad)
    _expect("not positive definite", 0, lambda: load_uncertainty(tmp_path / "c.npz"))
    bad = cov.copy()
    bad[1, 3, 4] = np.nan
    np.savez(tmp_path / "c.npz", cov=bad)
    _expect("NaN or infinite", 1, lambda: load_uncertainty(tmp_path / "c.npz"))
    blocks = random_joint_cov(3, seed=2)
    blocks[2, 6] = -blocks[2, 6]
    np.savez(tmp_path / "b.npz", joint_cov=blocks)
    err = _expect("negative variance", 2, lambda: load_uncertainty(tmp_path / "b.npz"))
    assert "joint 6" in str(err)
    np.savez(tmp_path / "w.npz", joint_cov=np.ones((3, 20, 3, 3)))
    _expect("expected shape", None, lambda: load_uncertainty(tmp_path / "w.npz"))
    np.savez(tmp_path / "k.npz", sigma=np.ones(3))
    _expect("'cov'", None, lambda: load_uncertainty(tmp_path / "k.npz"))
    (tmp_path / "z.npz").write_bytes(b"not a zip")
    _expect("not a readable .npz", None, lambda: load_uncertainty(tmp_path / "z.npz"))


def test_recorded_prediction_digest_must_match_the_prediction_file(tmp_path):
    """``pred_sha256`` pairs an ``.npz`` with the bytes of its ``pred.json``. Catches: the
    digest being ignored (a mismatched pair evaluated), an archive without it refused (other
    tools' files must still load), a non-string digest accepted."""
    _, _, pred_j, pred_v = make_hands(3)
    ours = write_pred(tmp_path / "pred.json", pred_j, pred_v)
    other = write_pred(tmp_path / "other.json", pred_j + 1e-3, pred_v)
    blocks = random_joint_cov(3, seed=2)
    np.savez(tmp_path / "paired.npz", joint_cov=blocks, pred_sha256=file_sha256(ours))
    u = load_uncertainty(tmp_path / "paired.npz", num_hands=3, pred_path=ours)
    np.testing.assert_allclose(u.joint_cov, blocks)
    err = _expect("pred_sha256 does not match", None,
                  lambda: load_uncertainty(tmp_path / "paired.npz", pred_path=other))  # fmt: skip
    assert str(tmp_path / "paired.npz") in str(err) and str(other) in str(err)
    np.savez(tmp_path / "plain.npz", joint_cov=blocks)  # written by another tool
    assert load_uncertainty(tmp_path / "plain.npz", pred_path=other).has_distribution
    np.savez(tmp_path / "odd.npz", joint_cov=blocks, pred_sha256=np.arange(3))
    _expect("expected a hex string", None,
            lambda: load_uncertainty(tmp_path / "odd.npz", pred_path=ours))  # fmt: skip


@pytest.mark.parametrize("processes", [1, 2])
def test_parallel_loading_matches_and_reports_errors(tmp_path, processes):
    from handuq.evaluation.io import load_inputs

    gt_j, gt_v, pred_j, pred_v = make_hands(3)
    write_gt(tmp_path / "gt", gt_j, gt_v)
    write_pred(tmp_path / "a.json", pred_j, pred_v)
    write_pred(tmp_path / "b.json", pred_j[:2], pred_v[:2])
    (j, v), preds = load_inputs(tmp_path / "gt", [tmp_path / "a.json"], processes=processes)
    np.testing.assert_array_equal(j, gt_j)
    np.testing.assert_array_equal(preds[0][1], pred_v)
    _expect("2 samples", None, lambda: load_inputs(tmp_path / "gt", [tmp_path / "b.json"]))
    bad = tmp_path / "c.json"
    bad.write_text("[[")
    err = _expect(
        "malformed", None, lambda: load_inputs(tmp_path / "gt", [bad], processes=processes)
    )
    assert err.path == str(bad)


def test_points_whose_lengths_only_add_up_are_rejected(tmp_path):
    # one coordinate moved from joint 5 to joint 6: the total count is right, the shape is not
    gt_j, gt_v, pred_j, pred_v = make_hands(3)
    j = pred_j.tolist()
    j[1][6].append(j[1][5].pop())
    path = _bad(tmp_path, "p.json", json.dumps([j, pred_v.tolist()]))
    _expect("expected 21 x 3|not a 21 x 3", 1, lambda: load_predictions(path))
    j = pred_j.tolist()
    j[2][0] = [1.0, [2.0], 3.0]  # a nested list where a number belongs
    path = _bad(tmp_path, "p.json", json.dumps([j, pred_v.tolist()]))
    _expect("21 x 3", 2, lambda: load_predictions(path))
    joints, vertices = load_predictions(
        _bad(tmp_path, "ok.json", json.dumps([pred_j.tolist(), pred_v.tolist()]))
    )
    np.testing.assert_array_equal(joints, pred_j)
    np.testing.assert_array_equal(vertices, pred_v)


def test_cholesky_factors_of_the_covariance_or_the_precision(tmp_path):
    """``cov_tril`` (C = L L^T) and ``precision_tril`` (C^-1 = L L^T) give the covariance they
    factor, with the pairing digest still checked. Catches: the precision read as a covariance,
    the factor's transpose used, a factor with entries above the diagonal or a non-positive
    diagonal accepted."""
    _, _, pred_j, pred_v = make_hands(3)
    ours = write_pred(tmp_path / "pred.json", pred_j, pred_v)
    other = write_pred(tmp_path / "other.json", pred_j + 1e-3, pred_v)
    cov = random_full_cov(3, seed=4)
    factors = {"cov_tril": np.linalg.cholesky(cov),
               "precision_tril": np.linalg.cholesky(np.linalg.inv(cov))}  # fmt: skip
    for key, factor in factors.items():
        path = tmp_path / f"{key}.npz"
        np.savez(path, **{key: factor}, pred_sha256=file_sha256(ours))
        u = load_uncertainty(path, num_hands=3, pred_path=ours)
        np.testing.assert_allclose(u.cov, cov, rtol=1e-9, atol=1e-18)
        np.testing.assert_allclose(u.scalar, np.trace(u.joint_cov, axis1=2, axis2=3))
        _expect("pred_sha256 does not match", None,
                lambda p=path: load_uncertainty(p, pred_path=other))  # fmt: skip
        bad = factor.copy()
        bad[1, 2, 40] = 1e-2 * np.abs(factor[1]).max()
        np.savez(path, **{key: bad})
        _expect(f"{key}: not lower triangular", 1, lambda p=path: load_uncertainty(p))
        bad = factor.copy()
        bad[2, 17, 17] = 0.0
        np.savez(path, **{key: bad})
        _expect(f"{key}: diagonal entry 17 is not positive", 2, lambda p=path: load_uncertainty(p))
        bad = factor.copy()
        bad[0, 5, 1] = np.inf
        np.savez(path, **{key: bad})
        _expect(f"{key}: NaN or infinite", 0, lambda p=path: load_uncertainty(p))
    np.savez(tmp_path / "w.npz", cov_tril=np.ones((3, 62, 62)))
    _expect("cov_tril: expected shape", None, lambda: load_uncertainty(tmp_path / "w.npz"))
