"""Bad input to synth, convert-mano and import-checkpoint: one line, exit 2, nothing written.

Each case runs the real command through :func:`handuq.cli.main`; the comment on each case
says which check it guards (removing that check makes the case fail: a traceback, exit 0,
or a file written).
"""

from __future__ import annotations

import json
import os
import pickle
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from handuq.cli import main
from handuq.data.synth import remove_stale_partials
from handuq.hand import procedural_mano


def _one_line(capsys) -> str:
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1, err
    assert "Traceback" not in err
    return err


@pytest.mark.parametrize(
    ("flags", "expected"),
    [
        (["--n", "0"], "nothing to render"),  # both counts zero
        (["--n", "-1"], "--n must be at least 0"),  # negative count
        (["--n", "2", "--n-eval", "-3"], "--n-eval must be at least 0"),
        (["--n", "2", "--size", "0"], "--size must be at least 32"),  # too small an image
        (["--n", "2", "--workers", "0"], "--workers must be at least 1"),
        (["--n", "2", "--seed", "-1"], "--seed must be at least 0"),  # numpy refuses it
        (["--n", "2", "--pose-scale", "inf"], "pose-scale must be finite"),  # null joints
        (["--n", "2", "--pose-scale", "nan"], "pose-scale must be finite"),
        (["--n", "2", "--back-view-rate", "2"], "back-view-rate must be in [0, 1]"),
        (["--n", "x"], "invalid int value"),  # argparse, as one line
    ],
)
def test_synth_bad_arguments(tmp_path, capsys, flags, expected):
    out = tmp_path / "data"
    assert main(["synth", "--out", str(out), "--quiet", *flags]) == 2
    assert expected in _one_line(capsys)
    assert not out.exists()
    assert not list(tmp_path.iterdir())


@pytest.mark.parametrize("kind", ["parent-is-a-file", "unwritable"])
def test_synth_unwritable_output_names_the_path(tmp_path, capsys, kind):
    (tmp_path / "file").write_text("x")
    out = tmp_path / "file" / "data" if kind == "parent-is-a-file" else Path("/proc/handuq-x")
    assert main(["synth", "--out", str(out), "--n", "2", "--quiet"]) == 2
    assert f"{out}: cannot create the output folder" in _one_line(capsys)


def test_synth_sigterm_removes_its_partial_folder(tmp_path):
    """SIGTERM mid-render: the hidden .partial-PID folder goes with the process (the CLI's
    SIGTERM handler lets generate_dataset's cleanup run)."""
    out = tmp_path / "data"
    process = subprocess.Popen(
        [sys.executable, "-m", "handuq.cli", "synth", "--out", str(out), "--n", "4000",
         "--size", "64", "--quiet"],
        stderr=subprocess.PIPE, text=True,
    )  # fmt: skip
    deadline = time.monotonic() + 120
    while not list(tmp_path.glob(".data.partial-*/training/rgb/*.jpg")):
        assert process.poll() is None, process.communicate()[1]
        assert time.monotonic() < deadline
        time.sleep(0.05)
    process.send_signal(signal.SIGTERM)
    _, err = process.communicate(timeout=60)
    assert process.returncode == 128 + signal.SIGTERM
    assert err.strip().splitlines()[-1] == "handuq synth: stopped by SIGTERM"
    assert not list(tmp_path.iterdir())


def test_partials_of_dead_processes_are_removed_on_the_next_run(tmp_path):
    """A run killed with -9 cannot clean up; the next run over the same output removes its
    partial folder, but never one of a live process."""
    dead = subprocess.Popen([sys.executable, "-c", "pass"])
    dead.wait()
    stale = tmp_path / f".data.partial-{dead.pid}"
    live = tmp_path / f".data.partial-{os.getpid()}"
    (stale / "training").mkdir(parents=True)
    live.mkdir()
    assert remove_stale_partials(tmp_path / "data") == [stale]
    assert not stale.exists() and live.exists()


def _mano_pickle(path: Path, **changes: np.ndarray) -> Path:
    arrays = dict(procedural_mano().as_dict(), **changes)
    with open(path, "wb") as handle:
        pickle.dump(arrays, handle, protocol=2)
    return path


@pytest.mark.parametrize(
    ("key", "value", "expected"),
    [
        ("v_template", "nan", "MANO key 'v_template': 1 non-finite values"),
        ("shapedirs", "inf", "MANO key 'shapedirs': 1 non-finite values"),
        ("f", "fraction", "MANO key 'f': expected integer ids, got fractions"),
    ],
)
def test_convert_mano_refuses_non_finite_and_fractional_arrays(
    tmp_path, capsys, key, value, expected
):
    base = procedural_mano().as_dict()[key]
    bad = np.array(base, dtype=np.float64)
    bad.flat[7] = {"nan": np.nan, "inf": np.inf, "fraction": bad.flat[7] + 0.5}[value]
    source = _mano_pickle(tmp_path / "bad.pkl", **{key: bad})
    out = tmp_path / "mano.npz"
    assert main(["convert-mano", str(source), str(out)]) == 2
    err = _one_line(capsys)
    assert str(source) in err and expected in err
    assert not out.exists()


def test_an_unexpected_os_error_is_one_line_naming_the_path(tmp_path, capsys, monkeypatch):
    """An OSError from deep inside a command (here: the disk fills while the JSON labels are
    written) is one line naming the file, not a traceback."""
    import errno

    import handuq.data.synth as synth

    def full_disk(path, obj, **kwargs):  # noqa: ANN001, ANN003
        raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC), str(path))

    monkeypatch.setattr(synth, "write_json", full_disk)
    out = tmp_path / "data"
    assert main(["synth", "--out", str(out), "--n", "1", "--size", "32", "--quiet"]) == 2
    err = _one_line(capsys)
    assert "No space left on device" in err and "training_xyz.json" in err
    assert not out.exists() and not list(tmp_path.iterdir())
    json.dumps(err)  # printable


@pytest.fixture(scope="module")
def small_data(tmp_path_factory) -> Path:
    from handuq.data.synth import generate_dataset

    root = tmp_path_factory.mktemp("inputs") / "synth"
    generate_dataset(root, 4, 2, seed=0, size_px=64)
    return root


def _hamer_style_checkpoint(path: Path) -> Path:
    """The shipped model's tensors under HaMeR's names (no handuq entry), to import."""
    import torch

    from handuq.models import load_model
    from handuq.models.checkpoint import model_state_dict

    torch.save({"state_dict": model_state_dict(load_model("handuq-tiny-synth"))}, path)
    return path


def _unwritable_commands(data: Path, out: Path, tmp: Path) -> dict[str, list[str]]:
    mano = tmp / "mano.pkl"
    _mano_pickle(mano)
    hamer = _hamer_style_checkpoint(tmp / "hamer.ckpt")
    return {
        "convert-mano": ["convert-mano", str(mano), str(out / "mano.npz")],
        "import-checkpoint": ["import-checkpoint", str(hamer), "--preset", "tiny-cnn",
                              "--out", str(out / "m.ckpt")],
        "train": ["train", "--preset", "tiny", "--set", f"data.train.0.root={data}",
                  "--max-steps", "1", "--out", str(out / "run")],
        "pretrain": ["pretrain", "--max-steps", "1", "--out", str(out / "run")],
        "demo": ["demo", "--preset", "tiny", "--no-progress", "--out", str(out / "demo")],
    }  # fmt: skip


@pytest.mark.parametrize("where", ["below-a-file", "proc"])
@pytest.mark.parametrize("command", ["convert-mano", "import-checkpoint", "train", "pretrain",
                                     "demo"])  # fmt: skip
def test_an_unwritable_output_is_one_line_for_every_writing_command(
    small_data, tmp_path, capsys, command, where
):
    """The commands the reliability tests of infer, predict, evaluate, export-onnx and synth
    do not cover: an output below a regular file, or under /proc (unwritable even for root),
    is one line naming the output, exit 2, no traceback."""
    (tmp_path / "file").write_text("x")
    out = tmp_path / "file" if where == "below-a-file" else Path("/proc/handuq-test")
    argv = _unwritable_commands(small_data, out, tmp_path)[command]
    assert main(argv) == 2
    err = _one_line(capsys)
    assert str(out) in err, err
