import json
import signal
import warnings

import numpy as np
import pytest

from handuq.errors import InputError
from handuq.evaluation.io import (
    load_ground_truth,
    load_predictions,
    load_uncertainty,
)
from handuq.fileio import sha256_file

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
    _expect("uncertainty: joint 7: -1 is not > 0", 3, lambda: load_uncertainty(path))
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
    _expect("cov: variance of coordinate 10: -1e-05 is not > 0", 2,
            lambda: load_uncertainty(tmp_path / "c.npz"))  # fmt: skip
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
    _expect(r"joint_cov \(joint 6\): variance of coordinate 0: -\S+ is not > 0", 2,
            lambda: load_uncertainty(tmp_path / "b.npz"))  # fmt: skip
    np.savez(tmp_path / "w.npz", joint_cov=np.ones((3, 20, 3, 3)))
    _expect("expected shape", None, lambda: load_uncertainty(tmp_path / "w.npz"))
    np.savez(tmp_path / "k.npz", sigma=np.ones(3))
    _expect("'cov'", None, lambda: load_uncertainty(tmp_path / "k.npz"))
    (tmp_path / "z.npz").write_bytes(b"not a zip")
    _expect("not a readable .npz", None, lambda: load_uncertainty(tmp_path / "z.npz"))


def test_recorded_prediction_digest_must_match_the_prediction_file(tmp_path):
    """``pred_sha256`` pairs an ``.npz`` with the bytes of its ``pred.json``. Catches: the
    digest being ignored (a mismatched pair evaluated), an archive without it accepted without
    ``unpaired`` (or refused with it: other tools' files must still load), a non-string digest
    accepted."""
    _, _, pred_j, pred_v = make_hands(3)
    ours = write_pred(tmp_path / "pred.json", pred_j, pred_v)
    other = write_pred(tmp_path / "other.json", pred_j + 1e-3, pred_v)
    blocks = random_joint_cov(3, seed=2)
    np.savez(tmp_path / "paired.npz", joint_cov=blocks, pred_sha256=sha256_file(ours))
    u = load_uncertainty(tmp_path / "paired.npz", num_hands=3, pred_path=ours)
    np.testing.assert_allclose(u.joint_cov, blocks)
    assert u.paired
    err = _expect("pred_sha256 does not match", None,
                  lambda: load_uncertainty(tmp_path / "paired.npz", pred_path=other))  # fmt: skip
    assert str(tmp_path / "paired.npz") in str(err) and str(other) in str(err)
    plain = tmp_path / "plain.npz"
    np.savez(plain, joint_cov=blocks)  # written by another tool
    err = _expect("no pred_sha256 entry", None, lambda: load_uncertainty(plain, pred_path=other))
    assert str(err) == (
        f"{plain}: no pred_sha256 entry: nothing shows that it belongs to {other}; add the "
        "SHA-256 of that file's bytes as pred_sha256 (handuq infer writes it) or give "
        "--unpaired to evaluate the two unchecked"
    )
    u = load_uncertainty(plain, pred_path=other, unpaired=True)
    assert u.has_distribution and not u.paired
    paired = tmp_path / "paired.npz"  # with the entry, unpaired changes nothing
    assert load_uncertainty(paired, pred_path=ours, unpaired=True).paired
    _expect("pred_sha256 does not match", None,
            lambda: load_uncertainty(paired, pred_path=other, unpaired=True))  # fmt: skip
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


@pytest.mark.parametrize("key", ["cov_tril", "precision_tril"])
def test_a_factor_whose_covariance_overflows_is_refused_without_a_warning(tmp_path, key):
    """``precision_tril = 1e-200 I`` (a covariance of 1e400 m^2) or ``cov_tril = 1e200 I``:
    refused as one error naming the sample, with no numpy overflow warning before it (the CLI
    printed two more lines). Catches the product computed without ``np.errstate``."""
    scale = 1e-200 if key == "precision_tril" else 1e200
    factor = np.tile(np.eye(63), (2, 1, 1))
    factor[1] *= scale
    path = tmp_path / "u.npz"
    np.savez(path, **{key: factor})
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        _expect(f"{key}: NaN or infinite", 1, lambda: load_uncertainty(path))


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
    _expect(r"joints: joint 0, coordinate 1: \[2.0\] is not a number", 2,
            lambda: load_predictions(path))  # fmt: skip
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
        np.savez(path, **{key: factor}, pred_sha256=sha256_file(ours))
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


def _with(items, index, value):
    """A copy of nested lists ``items`` with the entry at ``index`` (a tuple) set to ``value``."""
    copy = json.loads(json.dumps(items))
    *outer, last = index
    target = copy
    for i in outer:
        target = target[i]
    target[last] = value
    return copy


@pytest.mark.parametrize(
    ("value", "shown"),
    [(True, "true"), (False, "false"), ("0.5", '"0.5"'), (None, "null"), ({"x": 1}, '{"x": 1}'),
     ([0.5], "[0.5]")],
)  # fmt: skip
def test_only_json_numbers_are_read_as_numbers(tmp_path, value, shown):
    """A bool, a string, a null, an object or a list where a number belongs is refused, naming
    the file, the sample and the entry. Catches: ``true`` read as 1.0 or ``false`` as 0.0 (the
    bool check in ``_flat_numbers``), a string read as its number and a ``null`` as NaN (what
    ``np.fromiter`` does; ``array.array`` refuses them)."""
    gt_j, gt_v, pred_j, pred_v = make_hands(3)
    path = _bad(tmp_path, "p.json", json.dumps([_with(pred_j.tolist(), (1, 4, 2), value),
                                                pred_v.tolist()]))  # fmt: skip
    err = _expect(None, 1, lambda: load_predictions(path))
    assert str(err) == f"{path}: sample 1: joints: joint 4, coordinate 2: {shown} is not a number"
    path = _bad(
        tmp_path,
        "p.json",
        json.dumps([pred_j.tolist(), _with(pred_v.tolist(), (2, 700, 0), value)]),
    )
    err = _expect(None, 2, lambda: load_predictions(path))
    assert str(err) == (
        f"{path}: sample 2: vertices: vertex 700, coordinate 0: {shown} is not a number"
    )
    gt = tmp_path / "gt"
    write_gt(gt, gt_j, gt_v)
    (gt / "evaluation_xyz.json").write_text(json.dumps(_with(gt_j.tolist(), (0, 0, 0), value)))
    err = _expect(None, 0, lambda: load_ground_truth(gt))
    assert str(err) == (
        f"{gt / 'evaluation_xyz.json'}: sample 0: joints: joint 0, coordinate 0: {shown} "
        "is not a number"
    )
    scalar = np.random.default_rng(0).random((3, 21)).tolist()
    path = _bad(tmp_path, "u.json", json.dumps([_with(scalar, (2, 20), value)]))
    err = _expect(None, 2, lambda: load_uncertainty(path))
    assert str(err) == f"{path}: sample 2: uncertainty: joint 20: {shown} is not a number"


def test_a_number_beyond_float64_is_refused(tmp_path):
    _, _, pred_j, pred_v = make_hands(2)
    text = json.dumps([_with(pred_j.tolist(), (1, 3, 1), "BIG"), pred_v.tolist()])
    path = _bad(tmp_path, "p.json", text.replace('"BIG"', "9" * 400))
    err = _expect(None, 1, lambda: load_predictions(path))
    assert str(err).startswith(f"{path}: sample 1: joints: joint 3, coordinate 1: 999")
    assert str(err).endswith("... is too large a number")


@pytest.mark.parametrize("value", [1e300, -1e300, 100.5, 1e5])
def test_coordinates_beyond_100_m_are_refused(tmp_path, value):
    """Catches: the coordinate bound gone (1e300 overflows the squared errors into a ``null``
    MPJPE; 100.5 m, a prediction in mm say, gives nonsense metrics)."""
    gt_j, gt_v, pred_j, pred_v = make_hands(3)
    joints = pred_j.copy()
    joints[2, 7, 1] = value
    path = write_pred(tmp_path / "p.json", joints, pred_v)
    err = _expect(None, 2, lambda: load_predictions(path))
    assert str(err) == (
        f"{path}: sample 2: joints: coordinate {value:.3g} is beyond +-100 m "
        "(coordinates are in metres)"
    )
    vertices = gt_v.copy()
    vertices[1, 5, 0] = value
    gt = write_gt(tmp_path / "gt", gt_j, vertices)
    err = _expect(None, 1, lambda: load_ground_truth(gt))
    assert str(err) == (
        f"{gt / 'evaluation_verts.json'}: sample 1: vertices: coordinate {value:.3g} is beyond "
        "+-100 m (coordinates are in metres)"
    )


def test_empty_inputs_are_refused(tmp_path):
    """A file of no samples would give every metric as NaN. Catches: the empty check gone
    (then the message does not say what is wrong)."""
    gt = tmp_path / "gt"
    gt.mkdir()
    (gt / "evaluation_xyz.json").write_text("[]")
    (gt / "evaluation_verts.json").write_text("[]")
    err = _expect(None, None, lambda: load_ground_truth(gt))
    assert str(err) == f"{gt / 'evaluation_xyz.json'}: joints: no samples (an empty list)"
    path = _bad(tmp_path, "u.json", "[[]]")
    err = _expect(None, None, lambda: load_uncertainty(path))
    assert str(err) == f"{path}: uncertainty: no samples (an empty list)"


@pytest.mark.parametrize("kind", ["json-zero", "json-all-zero", "json-huge", "cov-zero",
                                  "blocks-zero", "cov-huge"])  # fmt: skip
def test_uncertainties_and_variances_must_be_positive(tmp_path, kind):
    """A zero uncertainty or variance is no uncertainty (an all-zero one gave a ``null``
    Pearson rho), one beyond (100 m)^2 a unit mistake (1e300 overflowed the correlations).
    Catches: ``< 0`` tested instead of ``<= 0`` (then a zero covariance fails later, as 'not
    positive definite', and a zero release uncertainty not at all), the upper bounds gone."""
    scalar = np.random.default_rng(0).random((4, 21)) + 0.1
    cov = random_full_cov(4, seed=1)
    blocks = random_joint_cov(4, seed=2)
    if kind == "json-zero":
        scalar[3, 9] = 0.0
    elif kind == "json-all-zero":
        scalar[:] = 0.0
    elif kind == "json-huge":
        scalar[1, 2] = 1e300
    elif kind == "cov-zero":
        cov[1] = 0.0
    elif kind == "blocks-zero":
        blocks[2, 5] = 0.0
    else:
        cov[0, 4, 4] = 1e5
    path = tmp_path / ("u.json" if kind.startswith("json") else "u.npz")
    if kind.startswith("json"):
        path.write_text(json.dumps([scalar.tolist()]))
    else:
        np.savez(path, **({"joint_cov": blocks} if kind == "blocks-zero" else {"cov": cov}))
    expected = {
        "json-zero": (3, "uncertainty: joint 9: 0 is not > 0"),
        "json-all-zero": (0, "uncertainty: joint 0: 0 is not > 0"),
        "json-huge": (1, "uncertainty: joint 2: 1e+300 m^2 is beyond (100 m)^2"),
        "cov-zero": (1, "cov: variance of coordinate 0: 0 is not > 0"),
        "blocks-zero": (2, "joint_cov (joint 5): variance of coordinate 0: 0 is not > 0"),
        "cov-huge": (0, "cov: variance of coordinate 4: 1e+05 m^2 is beyond (100 m)^2"),
    }[kind]
    err = _expect(None, expected[0], lambda: load_uncertainty(path))
    assert str(err) == f"{path}: sample {expected[0]}: {expected[1]}"


@pytest.mark.parametrize(
    ("array", "dtype"),
    [(np.ones((2, 21, 3, 3), dtype=bool), "bool"),
     (np.ones((2, 21, 3, 3), dtype=complex), "complex128"),
     (np.full((2, 21, 3, 3), "1.0"), "<U3")],
)  # fmt: skip
def test_covariances_must_be_real_numbers(tmp_path, array, dtype):
    """Catches: a bool, complex or string array converted to float64 (``True`` -> 1.0, the
    imaginary part dropped, ``"1.0"`` parsed)."""
    path = tmp_path / "u.npz"
    np.savez(path, joint_cov=array)
    err = _expect(None, None, lambda: load_uncertainty(path))
    assert str(err) == f"{path}: joint_cov: expected real numbers, got dtype {dtype}"


def test_pickled_object_arrays_are_not_loaded(tmp_path):
    path = tmp_path / "u.npz"
    np.savez(path, joint_cov=np.array([object()] * 2, dtype=object))
    err = _expect("not a readable .npz archive", None, lambda: load_uncertainty(path))
    assert "allow_pickle=False" in str(err)


def _signal_policy(path, dataset):
    """A stand-in loader that reports the stop-signal policy of the process it runs in."""
    policy = [int(signal.getsignal(s)) for s in (signal.SIGINT, signal.SIGHUP, signal.SIGTERM)]
    return np.zeros((3, 21, 3)), policy


def test_loader_processes_take_the_pool_worker_policy(tmp_path, monkeypatch):
    """Catches: the pool's workers started without ``handuq.signals.pool_worker_init`` (they
    would run the CLI's raising handler on a Ctrl-C to the process group: a traceback)."""
    import handuq.evaluation.io as io

    gt_j, gt_v, _, _ = make_hands(3)
    write_gt(tmp_path / "gt", gt_j, gt_v)
    monkeypatch.setattr(io, "load_predictions", _signal_policy)
    _, preds = io.load_inputs(tmp_path / "gt", [tmp_path / "a.json"], processes=2)
    ignored, default = int(signal.SIG_IGN), int(signal.SIG_DFL)
    assert preds[0][1] == [ignored, ignored, default]


def test_a_full_covariance_and_its_joint_blocks_must_agree(tmp_path):
    """``handuq infer --full-covariance`` writes ``cov`` and ``joint_cov``: read as one
    distribution when they agree (to float32 rounding), refused naming the sample when not."""
    from handuq.evaluation.correlation import joint_blocks

    cov = random_full_cov(3, seed=1)
    blocks = joint_blocks(cov)
    np.savez(tmp_path / "same.npz", cov=cov, joint_cov=blocks.astype(np.float32))
    u = load_uncertainty(tmp_path / "same.npz", "freihand", 3)
    np.testing.assert_allclose(u.joint_cov, blocks)
    np.testing.assert_allclose(u.cov, cov)
    contradicting = blocks.copy()
    contradicting[1, 4] *= 2.0
    np.savez(tmp_path / "both.npz", cov=cov, joint_cov=contradicting)
    _expect(r"both.npz: sample 1: joint_cov contradicts the 3x3 joint blocks of cov \(they "
            r"differ by up to \S+ m\^2\): give one distribution", 1,
            lambda: load_uncertainty(tmp_path / "both.npz"))  # fmt: skip
    np.savez(tmp_path / "short.npz", cov=cov, joint_cov=blocks[:2])
    _expect("cov has 3 samples but joint_cov 2", None,
            lambda: load_uncertainty(tmp_path / "short.npz"))  # fmt: skip
    np.savez(tmp_path / "two.npz", cov=cov, cov_tril=np.linalg.cholesky(cov))
    _expect("holds both cov and cov_tril: give one distribution", None,
            lambda: load_uncertainty(tmp_path / "two.npz"))  # fmt: skip


def _vertex_gaussian(count, rank, seed):
    """Blocks ``(N, 778, 3, 3)`` of ``F F^T + s^2 I`` with their factor and noise."""
    rng = np.random.default_rng(seed)
    factor = 1e-3 * rng.standard_normal((count, 778 * 3, rank))
    noise = 1e-6 * (1.0 + rng.random(count))
    per_vertex = factor.reshape(count, 778, 3, rank)
    blocks = per_vertex @ np.swapaxes(per_vertex, -1, -2) + noise[:, None, None, None] * np.eye(3)
    return blocks, factor, noise


def test_a_vertex_gaussian_is_read_beside_the_joints_and_turned_for_ho3d(tmp_path):
    """``vertex_cov`` and its factor and noise come back as one wrist-relative vertex
    Gaussian; in HO3D's frame y and z change sign, the vertices keep their order."""
    blocks, factor, noise = _vertex_gaussian(2, 4, seed=0)
    joints = random_joint_cov(2, seed=1)
    arrays = {"joint_cov": joints, "vertex_cov": blocks, "vertex_factor": factor}
    np.savez(tmp_path / "v.npz", **arrays, vertex_noise=noise)
    u = load_uncertainty(tmp_path / "v.npz", "freihand", 2)
    np.testing.assert_array_equal(u.vertices.cov_m2, blocks)
    np.testing.assert_array_equal(u.vertices.factor_m, factor)
    np.testing.assert_array_equal(u.vertices.noise_m2, noise)
    np.savez(tmp_path / "blocks.npz", joint_cov=joints, vertex_cov=blocks)
    alone = load_uncertainty(tmp_path / "blocks.npz", "freihand", 2).vertices
    assert alone.factor_m is None and alone.noise_m2 is None
    assert load_uncertainty(tmp_path / "blocks.npz").vertices.cov_m2.shape == (2, 778, 3, 3)
    np.savez(tmp_path / "joints.npz", joint_cov=joints)
    assert load_uncertainty(tmp_path / "joints.npz").vertices is None

    ho3d = load_uncertainty(tmp_path / "v.npz", "ho3d", 2).vertices
    sign = np.array([1.0, -1.0, -1.0])
    np.testing.assert_allclose(ho3d.cov_m2[:, 7], blocks[:, 7] * np.outer(sign, sign))
    np.testing.assert_allclose(ho3d.factor_m[:, 21:24], factor[:, 21:24] * sign[:, None])
    per_vertex = ho3d.factor_m.reshape(2, 778, 3, -1)
    implied = per_vertex @ np.swapaxes(per_vertex, -1, -2) + noise[:, None, None, None] * np.eye(3)
    np.testing.assert_allclose(implied, ho3d.cov_m2)


def test_a_bad_vertex_gaussian_is_refused_naming_the_sample_and_the_vertex(tmp_path):
    blocks, factor, noise = _vertex_gaussian(3, 2, seed=2)
    joints = random_joint_cov(3, seed=3)

    def refused(match, sample, **arrays):
        np.savez(tmp_path / "bad.npz", joint_cov=joints, **arrays)
        _expect(match, sample, lambda: load_uncertainty(tmp_path / "bad.npz"))

    indefinite = blocks.copy()
    indefinite[1, 300] = -indefinite[1, 300]
    refused(r"vertex_cov \(vertex 300\): variance of coordinate 0", 1, vertex_cov=indefinite)
    singular = blocks.copy()
    singular[2, 9] = np.ones((3, 3)) * 1e-6
    refused(r"vertex_cov \(vertex 9\): covariance is not positive definite", 2,
            vertex_cov=singular)  # fmt: skip
    refused("vertex_factor without vertex_cov", None, vertex_factor=factor, vertex_noise=noise)
    refused("vertex_factor and vertex_noise come together", None, vertex_cov=blocks,
            vertex_factor=factor)  # fmt: skip
    wrong = factor.copy()
    wrong[2, 60] *= 3.0
    refused(r"vertex_cov contradicts the 3x3 vertex blocks of vertex_factor", 2,
            vertex_cov=blocks, vertex_factor=wrong, vertex_noise=noise)  # fmt: skip
    refused(r"vertex_noise: \S+ is not > 0", 0, vertex_cov=blocks, vertex_factor=factor,
            vertex_noise=np.array([-1.0, 1e-6, 1e-6]))  # fmt: skip
    nan = factor.copy()
    nan[1, 5, 0] = np.nan
    refused("vertex_factor: NaN or infinite value", 1, vertex_cov=blocks, vertex_factor=nan,
            vertex_noise=noise)  # fmt: skip
    refused(r"vertex_factor: expected shape \(N, 2334, R\), got \(3, 2333, 2\)", None,
            vertex_cov=blocks, vertex_factor=factor[:, 1:], vertex_noise=noise)  # fmt: skip
    refused("vertex_cov has 2 samples but the joints 3", None, vertex_cov=blocks[:2])
