"""Cross-joint metrics (``handuq.evaluation.correlation``) against independent references:
closed forms, ``scipy.stats.multivariate_normal``, Monte Carlo, per-hand loops."""

import json
import pickle
import warnings

import numpy as np
import pytest
from scipy import stats

from handuq.cli import main
from handuq.errors import InputError
from handuq.evaluation import evaluate
from handuq.evaluation.bootstrap import bootstrap_counts
from handuq.evaluation.calibration import joint_blocks
from handuq.evaluation.correlation import (
    DERIVED_MAPS,
    FINGERTIPS,
    block_diagonal,
    block_nll,
    bone_lengths_m,
    bone_map,
    correlation_metrics,
    derived_metrics,
    finger_centroid_map,
    fingertip_map,
    full_nll,
    load_map,
    root_frame_cov,
    sample_bone_lengths,
    sample_joints_m,
)
from handuq.fileio import sha256_file
from handuq.topology import BONES, FINGER_JOINTS

from .conftest import make_hands, random_full_cov
from .files import write_gt, write_pred

ROOT_A = np.eye(63) - np.tile(np.eye(3), (21, 1)) @ np.eye(3, 63)  # x_j - x_0 for every j
CROSS_ZERO_KEYS = {"cross_covariance", "nll_blocks", "derived", "samples"}


def _apply(map_, joints):
    """``map_ (Q, g, 63)`` applied to one hand ``joints (21, 3)``: ``(Q, g)``."""
    return np.einsum("qgd,d->qg", map_, joints.reshape(63))


def _finger_shared_cov(sigma_m: float, wrist_m: float = 0.0) -> np.ndarray:
    """Each finger's 4 joints share one translation of std ``sigma_m`` (fingers independent),
    the wrist its own of std ``wrist_m``: ``(63, 63)``."""
    owner = np.zeros((21, 6))
    owner[0, 0] = 1.0
    for f, joints in enumerate(FINGER_JOINTS.values()):
        owner[list(joints), f + 1] = 1.0
    scale = np.diag([wrist_m**2] + [sigma_m**2] * 5)
    return np.kron(owner @ scale @ owner.T, np.eye(3))


def test_maps_are_the_named_vectors():
    joints = np.random.default_rng(0).normal(size=(21, 3))
    bones = _apply(bone_map(), joints)
    assert bones.shape == (20, 3)
    np.testing.assert_allclose(bones, [joints[c] - joints[p] for p, c in BONES], atol=1e-15)
    pairs = [(i, j) for a, i in enumerate(FINGERTIPS) for j in FINGERTIPS[a + 1 :]]
    assert len(pairs) == 10 and FINGERTIPS == (4, 8, 12, 16, 20)
    expected = [joints[j] - joints[i] for i, j in pairs]
    np.testing.assert_allclose(_apply(fingertip_map(), joints), expected, atol=1e-15)
    centroids = [joints[list(f)].mean(axis=0) for f in FINGER_JOINTS.values()]
    np.testing.assert_allclose(_apply(finger_centroid_map(), joints), centroids, atol=1e-15)
    assert {k: v.shape for k, v in DERIVED_MAPS.items()} == {
        "bones": (20, 3, 63), "fingertips": (10, 3, 63), "finger_centroids": (5, 3, 63),
    }  # fmt: skip
    with pytest.raises(ValueError, match="read-only"):
        DERIVED_MAPS["bones"][0, 0, 0] = 2.0


def test_root_frame_cov_is_a_c_a_transpose():
    cov = random_full_cov(4, seed=1)
    rel = root_frame_cov(cov)
    np.testing.assert_allclose(rel, ROOT_A @ cov @ ROOT_A.T, rtol=1e-12, atol=1e-20)
    assert (rel[:, :3] == 0).all() and (rel[:, :, :3] == 0).all()  # exactly, wrist rows and cols
    blocks = joint_blocks(cov)
    full = block_diagonal(blocks)
    np.testing.assert_array_equal(joint_blocks(full), blocks)
    assert (full[:, :3, 3:] == 0).all()


def test_two_joint_toy_in_closed_form():
    """Joints 0, 1, 2 with known blocks and cross blocks embedded among 18 independent joints:
    bone 0->1 has covariance C_11 + C_00 - C_10 - C_01 (the wrist counted once), bone 1->2
    C_22 + C_11 - C_21 - C_12."""
    rng = np.random.default_rng(3)
    cov = np.eye(63) * 4e-6
    s = rng.normal(size=(9, 9)) * 1e-3
    cov[:9, :9] = s @ s.T + np.eye(9) * 1e-6
    residual = rng.normal(size=(1, 21, 3)) * 3e-3
    c = lambda i, j: cov[3 * i : 3 * i + 3, 3 * j : 3 * j + 3]  # noqa: E731
    r = residual[0]
    for bone, (p, k) in enumerate(BONES[:2]):
        sigma = c(k, k) + c(p, p) - c(k, p) - c(p, k)
        v = r[k] - r[p]
        m = derived_metrics(residual, cov[None], {"b": bone_map()[bone : bone + 1]})["b"]
        m2 = v @ np.linalg.solve(sigma, v)
        assert m["mean_mahalanobis_sq"] == pytest.approx(m2, rel=1e-10)
        assert m["sharpness_sqrt_det"] == pytest.approx(np.sqrt(np.linalg.det(sigma)) * 1e9)
        expected = -stats.multivariate_normal(np.zeros(3), sigma * 1e6).logpdf(v * 1e3)
        assert m["nll"] == pytest.approx(expected, rel=1e-10)
        assert m["coverage"]["0.95"] == float(m2 <= stats.chi2.ppf(0.95, 3))


def test_nlls_match_scipy_multivariate_normal():
    gt, _, pred, _ = make_hands(5, seed=2, joint_noise_m=0.004)
    residual = pred - gt
    cov = random_full_cov(5, seed=3)
    rel_r = (residual - residual[:, :1]).reshape(5, 63) * 1e3  # mm
    rel_c = ROOT_A @ cov @ ROOT_A.T * 1e6  # mm^2
    dims = np.arange(3, 63)
    full = [-stats.multivariate_normal(np.zeros(60), c[3:, 3:]).logpdf(r[3:])
            for r, c in zip(rel_r, rel_c, strict=True)]  # fmt: skip
    np.testing.assert_allclose(full_nll(residual, cov), full, rtol=1e-10)
    blocks = [
        sum(-stats.multivariate_normal(np.zeros(3), c[j : j + 3, j : j + 3]).logpdf(r[j : j + 3])
            for j in dims[::3])
        for r, c in zip(rel_r, rel_c, strict=True)
    ]  # fmt: skip
    np.testing.assert_allclose(block_nll(residual, cov), blocks, rtol=1e-10)
    derived = derived_metrics(residual, cov, DERIVED_MAPS)
    for name in ("bones", "finger_centroids"):
        m = DERIVED_MAPS[name].reshape(-1, 63)
        expected = [-stats.multivariate_normal(np.zeros(len(m)), m @ c @ m.T).logpdf(m @ r)
                    for r, c in zip(rel_r, rel_c, strict=True)]  # fmt: skip
        assert derived[name]["nll"] == pytest.approx(np.mean(expected), rel=1e-10), name
    # bones are a unit-triangular transform of the root-relative joints: the same density
    assert derived["bones"]["nll"] == pytest.approx(np.mean(full), rel=1e-10)
    tips = derived["fingertips"]
    assert tips["nll"] is None and tips["rank"] == 12 and tips["num_quantities"] == 10
    with pytest.raises(ValueError, match="joints"):
        full_nll(residual, cov, joints=(0, 1))


def _correlated_hands(n: int, rng: np.random.Generator):
    """Predictions, correlated covariances (each finger shares a translation of random size,
    plus a random full part) and ground truth drawn from them, metres."""
    shared = rng.uniform(2e-3, 8e-3, size=n)
    cov = np.stack([_finger_shared_cov(s, wrist_m=1e-3) for s in shared])
    cov += random_full_cov(n, seed=int(rng.integers(1 << 30)), scale_m2=1e-6)
    pred = rng.normal(scale=0.05, size=(n, 21, 3))
    draws = np.einsum("nij,nj->ni", np.linalg.cholesky(cov), rng.standard_normal((n, 63)))
    return pred, cov, pred - draws.reshape(n, 21, 3)


def test_correct_gaussian_covers_nominal_and_diagonal_does_not():
    rng = np.random.default_rng(7)
    pred, cov, gt = _correlated_hands(2000, rng)
    good = derived_metrics(pred - gt, cov, DERIVED_MAPS)
    for name, m in good.items():
        for level in ("0.5", "0.68", "0.9", "0.95", "0.99"):
            assert m["coverage"][level] == pytest.approx(float(level), abs=0.02), (name, level)
        assert m["mean_mahalanobis_sq"] == pytest.approx(3.0, rel=0.05), name
    diagonal = np.einsum("nii,ij->nij", cov, np.eye(63))
    bad = derived_metrics(pred - gt, diagonal, DERIVED_MAPS)
    assert bad["bones"]["coverage"]["0.68"] > 0.9  # the bones' variance double counted
    assert bad["bones"]["calibration_error"] > 0.1 > good["bones"]["calibration_error"]
    assert bad["bones"]["sharpness_sqrt_det"] > 2 * good["bones"]["sharpness_sqrt_det"]
    geometric = "sharpness_sqrt_det_geometric"
    assert bad["bones"][geometric] > 2 * good["bones"][geometric]
    # the fingers' translations are independent: across fingers the diagonal is nearly right
    assert bad["fingertips"]["calibration_error"] < 0.03
    reference = {name: m["sharpness_sqrt_det"] for name, m in bad.items()}
    ratio = derived_metrics(pred - gt, cov, DERIVED_MAPS, reference=reference)["bones"]
    assert ratio["sharpness_ratio"] == pytest.approx(
        good["bones"]["sharpness_sqrt_det"] / reference["bones"], rel=1e-12
    )


def test_samples_of_moving_fingers_keep_their_bone_lengths():
    """Translation-only noise shared by a finger's joints leaves its bones' lengths alone;
    independent per-joint noise of the same size spreads every bone by about sqrt(2) sigma."""
    n, sigma = 40, 2e-3
    gt, _, _, _ = make_hands(n, seed=5)
    pred = gt + np.random.default_rng(1).normal(scale=1e-3, size=gt.shape)
    shared = np.broadcast_to(_finger_shared_cov(sigma), (n, 63, 63))  # singular: rank 15
    lengths = bone_lengths_m(sample_joints_m(pred, shared, 64, np.random.default_rng(0)))
    std = lengths.std(axis=1)  # (n, 20)
    from_wrist = np.array([p == 0 for p, _ in BONES])
    assert std[:, ~from_wrist].max() < 1e-6 * sigma  # rounding of the clipped eigenvalues
    assert std[:, from_wrist].mean() > 0.5 * sigma
    independent = sample_bone_lengths(pred, np.broadcast_to(np.eye(63) * sigma**2, (n, 63, 63)), gt)
    together = sample_bone_lengths(pred, shared, gt)
    assert independent["sample_bone_length_std_mm"] == pytest.approx(
        np.sqrt(2) * sigma * 1e3, rel=0.05
    )
    assert together["sample_bone_length_std_mm"] < 0.3 * independent["sample_bone_length_std_mm"]
    assert independent["joint_std_mm"] == pytest.approx(np.sqrt(2) * sigma * 1e3)  # + wrist's
    assert together["joint_std_mm"] == pytest.approx(sigma * 1e3)
    assert (
        together["bone_length_std_over_joint_std"]
        < 0.35
        < 0.9
        < (independent["bone_length_std_over_joint_std"])
    )
    gt_len = np.array([[np.linalg.norm(h[c] - h[p]) for p, c in BONES] for h in gt])
    pred_len = np.array([[np.linalg.norm(h[c] - h[p]) for p, c in BONES] for h in pred])
    assert together["gt_bone_length_std_mm"] == pytest.approx(gt_len.std(axis=0).mean() * 1e3)
    assert together["pred_bone_length_error_mm"] == pytest.approx(
        np.abs(pred_len - gt_len).mean() * 1e3
    )
    assert sample_bone_lengths(pred, shared, gt, seed=0) == together
    assert sample_bone_lengths(pred, shared, gt, seed=1) != together


def test_correlation_block_and_its_intervals():
    gt, _, pred, _ = make_hands(30, seed=6, joint_noise_m=0.004)
    cov = random_full_cov(30, seed=7)
    counts = bootstrap_counts(30, 50, 0)
    palm = np.zeros((1, 3, 63))
    for j in (0, 5, 9, 13, 17):
        palm[0, :, 3 * j : 3 * j + 3] = np.eye(3) / 5
    block = correlation_metrics(gt, pred, cov, maps={"palm": palm}, counts=counts)
    assert set(block) == CROSS_ZERO_KEYS | {"nll_full", "ci"}
    assert block["cross_covariance"] == "predicted"
    assert list(block["derived"]) == [*DERIVED_MAPS, "palm"]
    ci = block["ci"]["nll_full"]
    assert ci[0] < block["nll_full"] < ci[1]
    for m in block["derived"].values():
        low, high = m["ci"]["coverage"]["0.95"]
        assert low <= m["coverage"]["0.95"] <= high
    blocks = correlation_metrics(
        gt, pred, block_diagonal(joint_blocks(cov)), cross_covariance=False
    )
    assert set(blocks) == CROSS_ZERO_KEYS and blocks["cross_covariance"] == "assumed zero"
    with pytest.raises(ValueError, match="taken by the built-in maps"):
        correlation_metrics(gt, pred, cov, maps={"bones": palm})
    wrist = np.zeros((1, 3, 63))
    wrist[0, :, :3] = np.eye(3)
    with pytest.raises(ValueError, match="rank 0 < 3"):
        derived_metrics(pred - gt, cov, {"wrist": wrist})


def test_evaluate_reports_full_and_block_nll_beside_the_existing_one():
    gt, gv, pred, pv = make_hands(40, seed=8, joint_noise_m=0.004)
    cov = random_full_cov(40, seed=9)
    full = evaluate(gt, gv, pred, pv, cov, bootstrap=0)
    assert full["correlation"]["nll_full"] == pytest.approx(full["nll"], rel=1e-10)
    assert full["correlation"]["nll_blocks"] != pytest.approx(full["nll"], rel=1e-3)
    blocks = evaluate(gt, gv, pred, pv, joint_blocks(cov), bootstrap=0)
    corr = blocks["correlation"]
    assert "nll_full" not in corr and corr["cross_covariance"] == "assumed zero"
    assert corr["nll_blocks"] == pytest.approx(blocks["nll"], rel=1e-10)
    none = evaluate(gt, gv, pred, pv, cov, bootstrap=0, alignment="none")
    assert none["correlation"] == full["correlation"]  # the root-relative frame, always
    assert "correlation" not in evaluate(gt, gv, pred, pv, np.ones((40, 21)), bootstrap=0)


def _map_file(tmp_path, name, values):
    path = tmp_path / name
    if name.endswith(".npy"):
        np.save(path, values)
    elif name.endswith(".npz"):
        np.savez(path, map=values)
    else:
        np.savetxt(path, values, delimiter="," if name.endswith(".csv") else " ")
    return path


@pytest.mark.parametrize("name", ["m.npy", "m.npz", "m.txt", "m.csv"])
def test_load_map_reads_each_format(tmp_path, name):
    rows = bone_map().reshape(60, 63)
    np.testing.assert_array_equal(load_map(_map_file(tmp_path, name, rows)), bone_map())
    np.testing.assert_array_equal(load_map(_map_file(tmp_path, name, rows), group=6),
                                  bone_map().reshape(10, 6, 63))  # fmt: skip


def _bad_map(tmp_path, kind):
    rows = bone_map().reshape(60, 63)
    if kind == "shape":
        return _map_file(tmp_path, "s.csv", rows[:, :62]), "expected a map of shape (M, 63)"
    if kind == "nan":
        rows = rows.copy()
        rows[4, 7] = np.nan
        return _map_file(tmp_path, "n.npy", rows), "row 4: NaN or infinite value"
    if kind == "huge":  # finite, but M C M^T overflows: "Eigenvalues did not converge"
        return _map_file(tmp_path, "h.csv", np.full((3, 63), 1e300)), "row 0: 1e+300 is beyond"
    if kind == "pickle":
        path = tmp_path / "p.npy"
        np.save(path, np.array([{"a": 1}], dtype=object), allow_pickle=True)
        return path, "cannot read the map (Object arrays cannot be loaded"
    if kind == "multiple":
        return _map_file(
            tmp_path, "m.txt", rows[:4]
        ), "4 rows are not a multiple of the group size 3"
    if kind == "dependent":
        rows = rows.copy()
        rows[5] = 2 * rows[4]
        return _map_file(tmp_path, "d.npz", rows), "quantity 1 (rows 3-5) has rank 2 < 3"
    if kind == "key":
        path = tmp_path / "k.npz"
        np.savez(path, bones=rows)
        return path, "expected an array named 'map'"
    if kind == "missing":
        return tmp_path / "absent.npy", "file not found"
    if kind == "suffix":
        return _map_file(tmp_path, "m.json", rows), "unknown map format"
    if kind == "empty":
        path = tmp_path / "empty.csv"
        path.write_text("# a header and no rows\n")
        return path, "no rows (an empty map)"
    path = tmp_path / "bad.csv"
    path.write_text("1, 2, x\n")
    return path, "cannot read the map"


@pytest.mark.parametrize(
    "kind",
    [
        "shape",
        "nan",
        "huge",
        "pickle",
        "multiple",
        "dependent",
        "key",
        "missing",
        "suffix",
        "text",
        "empty",
    ],
)
def test_load_map_names_the_file_and_the_problem(tmp_path, kind):
    """Each bad map is one error naming the file, and no warning comes before it (an empty
    CSV made numpy's loadtxt warn, two more lines in the CLI)."""
    path, message = _bad_map(tmp_path, kind)
    with pytest.raises(InputError) as caught, warnings.catch_warnings():
        warnings.simplefilter("error")
        load_map(path)
    assert message in str(caught.value) and str(path) in str(caught.value)


def test_pickled_map_is_never_unpickled(tmp_path, monkeypatch):
    path, _ = _bad_map(tmp_path, "pickle")
    monkeypatch.setattr(pickle, "load", lambda *a, **k: pytest.fail("unpickled"))
    with pytest.raises(InputError):
        load_map(path)


@pytest.fixture(scope="module")
def cli_inputs(tmp_path_factory):
    root = tmp_path_factory.mktemp("corr")
    gt_j, gt_v, pred_j, pred_v = make_hands(30, seed=10, joint_noise_m=0.004)
    write_gt(root / "gt", gt_j, gt_v)
    write_pred(root / "pred.json", pred_j, pred_v)
    cov = random_full_cov(30, seed=11)
    paired = sha256_file(root / "pred.json")
    np.savez(root / "full.npz", cov=cov, pred_sha256=paired)
    np.savez(root / "diag.npz", joint_cov=joint_blocks(cov), pred_sha256=paired)
    palm = np.zeros((3, 63))
    for j in (0, 5, 9, 13, 17):
        palm[:, 3 * j : 3 * j + 3] = np.eye(3) / 5
    np.savetxt(root / "palm.csv", palm, delimiter=",")
    return root


def test_evaluate_cli_with_a_user_map(cli_inputs, tmp_path):
    r, out = cli_inputs, tmp_path / "out"
    code = main(["evaluate", "--gt", str(r / "gt"), "--pred", f"full={r / 'pred.json'}",
                 f"Diagonal={r / 'pred.json'}", "--uncertainty", f"full={r / 'full.npz'}",
                 f"Diagonal={r / 'diag.npz'}", "--map", f"palm={r / 'palm.csv'}",
                 "--bootstrap", "10", "--out", str(out)])  # fmt: skip
    assert code == 0
    metrics = json.loads((out / "metrics.json").read_text())
    full, diagonal = metrics["full"]["correlation"], metrics["Diagonal"]["correlation"]
    assert list(full["derived"]) == [*DERIVED_MAPS, "palm"]
    assert full["derived"]["palm"]["num_quantities"] == 1 and "nll_full" in full["ci"]
    assert diagonal["cross_covariance"] == "assumed zero"
    report = (out / "report.md").read_text()
    assert "## Where correlation pays" in report and "palm √det / Diagonal" in report
    assert "| Diagonal (cross-cov. assumed zero) | - |" in report


@pytest.mark.parametrize(
    ("args", "message"),
    [(["--map", "bones=MAP"], "'bones' is a built-in map"),
     (["--map", "a=MAP", "--map", "a=MAP"], "map 'a' given twice"),
     (["--map", "m=MAP", "--map-group", "2"], "not a multiple of the group size 2")],
)  # fmt: skip
def test_evaluate_cli_refuses_bad_maps(cli_inputs, tmp_path, capsys, args, message):
    r = cli_inputs
    args = [a.replace("MAP", str(r / "palm.csv")) for a in args]
    code = main(["evaluate", "--gt", str(r / "gt"), "--pred", str(r / "pred.json"),
                 "--uncertainty", str(r / "full.npz"), *args,
                 "--out", str(tmp_path / "o")])  # fmt: skip
    assert code == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and message in err[0]
    assert not (tmp_path / "o" / "metrics.json").exists()


def _old_blocks(map_: np.ndarray, cov: np.ndarray) -> np.ndarray:
    """The diagonal blocks as the whole ``(N, Q g, Q g)`` mapped covariance gave them."""
    q, g, _ = map_.shape
    flat = map_.reshape(q * g, 63)
    whole = flat @ root_frame_cov(cov) @ flat.T
    split = whole.reshape(len(cov), q, g, q, g)
    return split[:, np.arange(q), :, np.arange(q), :].transpose(1, 0, 2, 3)


def _mahalanobis(residual: np.ndarray, map_: np.ndarray, blocks: np.ndarray) -> float:
    q, g, _ = map_.shape
    rel = (residual - residual[:, :1]).reshape(len(residual), 63) @ map_.reshape(q * g, 63).T
    values = rel.reshape(len(residual), q, g, 1)
    return float((values * np.linalg.solve(blocks, values)).sum(axis=(-2, -1)).mean())


def test_a_large_map_takes_memory_for_its_blocks_not_its_square():
    """3,000 rows (1,000 quantities) over 10 hands: the whole mapped covariance would be
    10 x 3000 x 3000 float64 (720 MB); only the 3 x 3 blocks are read, and formed."""
    import tracemalloc

    gt, _, pred, _ = make_hands(10, seed=4)
    cov = random_full_cov(10, seed=5)
    map_ = np.random.default_rng(6).normal(size=(1000, 3, 63))
    tracemalloc.start()
    try:
        metrics = derived_metrics(pred - gt, cov, {"m": map_})["m"]
        _, peak = tracemalloc.get_traced_memory()
    finally:
        tracemalloc.stop()
    assert peak < 100 * 2**20, f"{peak / 2**20:.0f} MiB"
    assert metrics["nll"] is None and metrics["rank"] == 60
    small = map_[:120]  # 360 rows: the old whole covariance is 10 MB
    expected = _mahalanobis(pred - gt, small, _old_blocks(small, cov))
    got = derived_metrics(pred - gt, cov, {"m": small})["m"]["mean_mahalanobis_sq"]
    assert got == pytest.approx(expected, rel=1e-12)


def test_a_small_map_is_evaluated_as_before_bit_for_bit():
    """Up to 63 rows the whole covariance is formed as before (its NLL reads it)."""
    gt, _, pred, _ = make_hands(6, seed=7)
    cov = random_full_cov(6, seed=8)
    map_ = np.random.default_rng(9).normal(size=(21, 3, 63))
    metrics = derived_metrics(pred - gt, cov, {"m": map_})["m"]
    blocks = _old_blocks(map_, cov)
    chol = np.linalg.cholesky(blocks)
    rel = (pred - gt - (pred - gt)[:, :1]).reshape(6, 63) @ map_.reshape(63, 63).T
    z = np.linalg.solve(chol, rel.reshape(6, 21, 3)[..., None])[..., 0]
    assert metrics["mean_mahalanobis_sq"] == float((z * z).sum(axis=-1).mean())
