"""``handuq evaluate`` end to end on small files in the real layouts."""

import json
import subprocess
import sys

import numpy as np
import pytest

from handuq.cli import main
from handuq.fileio import sha256_file

from .conftest import make_hands, random_full_cov
from .files import write_gt, write_pred, write_release_uncertainty

N = 50


@pytest.fixture(scope="module")
def inputs(tmp_path_factory):
    root = tmp_path_factory.mktemp("eval")
    gt_j, gt_v, pred_j, pred_v = make_hands(N, seed=4)
    write_gt(root / "gt", gt_j, gt_v)
    write_pred(root / "pred.json", pred_j, pred_v)
    np.savez(root / "cov.npz", cov=random_full_cov(N, seed=5),
             pred_sha256=sha256_file(root / "pred.json"))  # fmt: skip
    rng = np.random.default_rng(6)
    write_release_uncertainty(root / "unc.json", rng.random((N, 21)))
    write_gt(root / "ho3d_gt", gt_j, gt_v, "ho3d")
    write_pred(root / "ho3d_pred.json", pred_j, pred_v, "ho3d")
    return root


def _run(*args):
    return main(["evaluate", *map(str, args)])


def test_single_method_writes_everything(inputs, tmp_path):
    out = tmp_path / "out"
    code = _run("--gt", inputs / "gt", "--pred", inputs / "pred.json",
                "--uncertainty", inputs / "cov.npz", "--bootstrap", 20, "--out", out)  # fmt: skip
    assert code == 0
    metrics = json.loads((out / "metrics.json").read_text())
    assert metrics["n_samples"] == N and "nll" in metrics and "ci" in metrics
    for name in ("report.md", "pck.png", "sparsification.png", "calibration.png",
                 "error_vs_uncertainty_pred.png"):  # fmt: skip
        assert (out / name).stat().st_size > 0, name
    assert "| pred |" in (out / "report.md").read_text()


def test_several_methods_and_recalibration(inputs, tmp_path):
    out = tmp_path / "out"
    code = _run("--gt", inputs / "gt", "--pred", f"full={inputs / 'pred.json'}",
                f"scalar={inputs / 'pred.json'}", "--uncertainty", f"full={inputs / 'cov.npz'}",
                f"scalar={inputs / 'unc.json'}", "--recalibrate-fraction", 0.5,
                "--bootstrap", 0, "--out", out)  # fmt: skip
    assert code == 0
    metrics = json.loads((out / "metrics.json").read_text())
    assert set(metrics) == {"full", "scalar"}
    assert "recalibration" in metrics["full"] and "nll" not in metrics["scalar"]
    assert metrics["full"]["pa_mpjpe_mm"] == metrics["scalar"]["pa_mpjpe_mm"]
    assert "allow only the sorting metrics" in (out / "report.md").read_text()


def test_ho3d_files_give_the_same_numbers(inputs, tmp_path):
    assert _run("--gt", inputs / "gt", "--pred", inputs / "pred.json", "--out", tmp_path / "a") == 0
    assert _run("--dataset", "ho3d", "--gt", inputs / "ho3d_gt", "--pred",
                inputs / "ho3d_pred.json", "--out", tmp_path / "b") == 0  # fmt: skip
    a = json.loads((tmp_path / "a" / "metrics.json").read_text())
    b = json.loads((tmp_path / "b" / "metrics.json").read_text())
    assert b.pop("sc_tr_mpjpe_mm") > 0
    for key, value in a.items():
        assert b[key] == pytest.approx(value, rel=1e-9), key


def _bad_case(inputs, tmp_path, kind):
    pred = inputs / "pred.json"
    unc = []
    if kind == "missing":
        pred = tmp_path / "absent.json"
    elif kind == "truncated":
        pred = tmp_path / "t.json"
        pred.write_text((inputs / "pred.json").read_text()[:5000])
    elif kind == "count":
        data = json.loads((inputs / "pred.json").read_text())
        pred = tmp_path / "c.json"
        pred.write_text(json.dumps([data[0][:-1], data[1][:-1]]))
    elif kind == "nan":
        data = json.loads((inputs / "pred.json").read_text())
        data[0][7][3][1] = float("nan")
        pred = tmp_path / "n.json"
        pred.write_text(json.dumps(data))
    elif kind == "non_psd":
        cov = random_full_cov(N, seed=5)
        cov[9] = -cov[9] + 2 * np.diag(np.diag(cov[9]))  # variances kept, not PSD
        np.savez(tmp_path / "bad.npz", cov=cov, pred_sha256=sha256_file(pred))
        unc = ["--uncertainty", tmp_path / "bad.npz"]
    return ["--gt", inputs / "gt", "--pred", pred, *unc, "--out", tmp_path / "out"]


@pytest.mark.parametrize(
    ("kind", "message"),
    [("missing", "file not found"), ("truncated", "malformed or truncated JSON"),
     ("count", "49 samples"), ("nan", "sample 7: joints: NaN"),
     ("non_psd", "sample 9: cov: covariance is not positive definite")],
)  # fmt: skip
def test_bad_input_is_one_line_exit_2_no_metrics(inputs, tmp_path, capsys, kind, message):
    (tmp_path / "out").mkdir()
    (tmp_path / "out" / "metrics.json").write_text("{}")  # an earlier run's, now stale
    assert _run(*_bad_case(inputs, tmp_path, kind)) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and message in err[0] and "Traceback" not in err[0]
    assert not (tmp_path / "out" / "metrics.json").exists()


def test_console_script_prints_no_traceback(inputs, tmp_path):
    args = _bad_case(inputs, tmp_path, "nan")
    result = subprocess.run(
        [sys.executable, "-m", "handuq.cli", "evaluate", *map(str, args)],
        capture_output=True, text=True,
    )  # fmt: skip
    assert result.returncode == 2
    lines = result.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("handuq evaluate: error: ")
    assert not (tmp_path / "out").exists()


def test_recalibration_split_must_leave_both_sides(inputs, tmp_path, capsys):
    args = ["--gt", inputs / "gt", "--pred", inputs / "pred.json", "--uncertainty",
            inputs / "cov.npz", "--recalibrate-fraction", 0.001,
            "--out", tmp_path / "out"]  # fmt: skip
    assert _run(*args) == 2
    assert "empty split of 50 hands" in capsys.readouterr().err
    assert not (tmp_path / "out").exists()


def _refused(capsys, args, line, out):
    """The command exits 2 with exactly ``line`` on stderr and writes nothing into ``out``."""
    assert _run(*args) == 2
    assert capsys.readouterr().err == line + "\n"
    assert not out.exists() or not list(out.iterdir())


def _edited_pred(inputs, tmp_path, joint_value):
    data = json.loads((inputs / "pred.json").read_text())
    data[0][7][3][1] = joint_value
    pred = tmp_path / "p.json"
    pred.write_text(json.dumps(data))
    return pred


@pytest.mark.parametrize(
    ("value", "problem"),
    [(True, "joint 3, coordinate 1: true is not a number"),
     ("0.1", 'joint 3, coordinate 1: "0.1" is not a number'),
     (None, "joint 3, coordinate 1: null is not a number"),
     (1e300, "coordinate 1e+300 is beyond +-100 m (coordinates are in metres)")],
)  # fmt: skip
def test_a_bad_coordinate_is_refused_at_read_time(inputs, tmp_path, capsys, value, problem):
    """Catches: a JSON ``true`` read as 1.0 m, a string read as its number, a ``null`` as NaN,
    a coordinate of 1e300 m accepted (it gave ``"mpjpe_mm": null`` with exit 0)."""
    pred = _edited_pred(inputs, tmp_path, value)
    out = tmp_path / "out"
    _refused(capsys, ["--gt", inputs / "gt", "--pred", pred, "--out", out],
             f"handuq evaluate: error: {pred}: sample 7: joints: {problem}", out)  # fmt: skip


def test_an_all_zero_uncertainty_is_refused(inputs, tmp_path, capsys):
    """Catches: zero uncertainties accepted (they gave a ``null`` Pearson rho with exit 0)."""
    unc = write_release_uncertainty(tmp_path / "u.json", np.zeros((N, 21)))
    out = tmp_path / "out"
    _refused(capsys, ["--gt", inputs / "gt", "--pred", inputs / "pred.json", "--uncertainty",
                      unc, "--out", out],
             f"handuq evaluate: error: {unc}: sample 0: uncertainty: joint 0: 0 is not > 0",
             out)  # fmt: skip


def test_a_metric_that_is_not_finite_is_refused_before_anything_is_written(
    inputs, tmp_path, capsys
):
    """A constant (positive) uncertainty leaves Pearson's rho undefined. Catches: the check of
    the metrics gone (a ``null`` in ``metrics.json``, or the figures and report written before
    the JSON writer refuses the NaN)."""
    unc = write_release_uncertainty(tmp_path / "u.json", np.full((N, 21), 1e-4))
    out = tmp_path / "out"
    _refused(capsys, ["--gt", inputs / "gt", "--pred", inputs / "pred.json", "--uncertainty",
                      unc, "--bootstrap", 0, "--out", out],
             f"handuq evaluate: error: {unc}: metric pearson is nan: not defined for these "
             "inputs (an error or uncertainty that is constant or near 0, or too few hands?); "
             "nothing written", out)  # fmt: skip


def test_numpy_warnings_do_not_add_lines(inputs, tmp_path):
    """Uncertainties near 0 underflow in the correlations. Catches: numpy's RuntimeWarnings
    printed before the one line (the metrics are computed with its warnings off; what they
    warn of comes out non-finite and is refused). A subprocess: pytest captures warnings."""
    rng = np.random.default_rng(3)
    unc = write_release_uncertainty(tmp_path / "u.json", rng.random((N, 21)) * 1e-300 + 1e-310)
    out = tmp_path / "out"
    args = ["--gt", inputs / "gt", "--pred", inputs / "pred.json", "--uncertainty", unc,
            "--bootstrap", 0, "--out", out]  # fmt: skip
    result = subprocess.run(
        [sys.executable, "-m", "handuq.cli", "evaluate", *map(str, args)],
        capture_output=True, text=True,
    )  # fmt: skip
    assert result.returncode == 2
    assert result.stderr == (
        f"handuq evaluate: error: {unc}: metric pearson_within_joint is nan: not defined for "
        "these inputs (an error or uncertainty that is constant or near 0, or too few hands?); "
        "nothing written\n"
    )
    assert not out.exists() or not list(out.iterdir())


def test_an_npz_without_the_prediction_digest_needs_unpaired(inputs, tmp_path, capsys):
    """Catches: an archive without ``pred_sha256`` evaluated silently (the same-run check
    skipped), ``--unpaired`` not accepting it, or accepting it without the note."""
    unc = tmp_path / "other.npz"
    np.savez(unc, cov=random_full_cov(N, seed=5))
    pred, out = inputs / "pred.json", tmp_path / "out"
    args = ["--gt", inputs / "gt", "--pred", pred, "--uncertainty", unc, "--bootstrap", 0]
    _refused(capsys, [*args, "--out", out],
             f"handuq evaluate: error: {unc}: no pred_sha256 entry: nothing shows that it "
             f"belongs to {pred}; add the SHA-256 of that file's bytes as pred_sha256 (handuq "
             "infer writes it) or give --unpaired to evaluate the two unchecked", out)  # fmt: skip
    assert _run(*args, "--unpaired", "--out", out) == 0
    captured = capsys.readouterr()
    assert captured.err == (
        f"handuq evaluate: note: {unc}: no pred_sha256; evaluated with {pred} unchecked "
        "(--unpaired)\n"
    )
    assert "nll" in json.loads((out / "metrics.json").read_text())
    assert _run("--gt", inputs / "gt", "--pred", pred, "--uncertainty", inputs / "cov.npz",
                "--bootstrap", 0, "--unpaired", "--out", tmp_path / "paired") == 0  # fmt: skip
    assert capsys.readouterr().err == ""  # a paired archive: no note


@pytest.mark.parametrize(
    ("flags", "problem"),
    [(["--bootstrap", "-1"], "--bootstrap must be in [0, 100000], got -1"),
     (["--bootstrap", "1000000000"], "--bootstrap must be in [0, 100000], got 1000000000"),
     (["--seed", "-1"], "--seed must be in [0, 4294967295], got -1"),
     (["--seed", str(2**70)], f"--seed must be in [0, 4294967295], got {2**70}")],
)  # fmt: skip
def test_bad_numbers_are_refused_before_reading(inputs, tmp_path, capsys, flags, problem):
    """Catches: a bootstrap of 1e9 replicates drawn (a (B, N) table, out of memory), a seed
    numpy refuses (a bare 'expected non-negative integer') or one beyond train's range."""
    out = tmp_path / "out"
    _refused(capsys, ["--gt", inputs / "gt", "--pred", inputs / "pred.json", *flags,
                      "--out", out], f"handuq evaluate: error: {problem}", out)  # fmt: skip
