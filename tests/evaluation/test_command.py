"""``handuq evaluate`` end to end on small files in the real layouts."""

import json
import subprocess
import sys

import numpy as np
import pytest

from handuq.cli import main

from .conftest import make_hands, random_full_cov
from .files import write_gt, write_pred, write_release_uncertainty

N = 50


@pytest.fixture(scope="module")
def inputs(tmp_path_factory):
    root = tmp_path_factory.mktemp("eval")
    gt_j, gt_v, pred_j, pred_v = make_hands(N, seed=4)
    write_gt(root / "gt", gt_j, gt_v)
    write_pred(root / "pred.json", pred_j, pred_v)
    np.savez(root / "cov.npz", cov=random_full_cov(N, seed=5))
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
        np.savez(tmp_path / "bad.npz", cov=cov)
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
