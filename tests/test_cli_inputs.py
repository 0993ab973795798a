"""Bad input to synth, convert-mano and import-checkpoint: one line, exit 2, nothing written.

Each case runs the real command through :func:`handuq.cli.main`; the comment on each case
says which check it guards (removing that check makes the case fail: a traceback, exit 0,
or a file written).
"""

from __future__ import annotations

import contextlib
import os
import pickle
import re
import resource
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


CPUS = len(os.sched_getaffinity(0))


@pytest.mark.parametrize(
    ("flags", "expected"),
    [
        (["--n", "0"], "--n and --n-eval are both 0: nothing to render"),  # both counts zero
        (["--n", "-1"], "--n must be at least 0, got -1"),  # negative count
        (["--n", "2", "--n-eval", "-3"], "--n-eval must be at least 0, got -3"),
        (["--n", "2", "--size", "0"], "--size must be in [32, 2048], got 0"),  # too small
        # an image too large for memory (the renderer holds ~100 bytes per pixel)
        (["--n", "2", "--size", "100000"], "--size must be in [32, 2048], got 100000"),
        (["--n", "2", "--size", "2049"], "--size must be in [32, 2048], got 2049"),
        (["--n", "2", "--workers", "0"],
         f"--workers must be in [1, {CPUS}] (the CPUs this process may use), got 0"),
        # a thousand processes that hung after SIGTERM
        (["--n", "2", "--workers", "1000"],
         f"--workers must be in [1, {CPUS}] (the CPUs this process may use), got 1000"),
        (["--n", "2", "--workers", str(CPUS + 1)],
         f"--workers must be in [1, {CPUS}] (the CPUs this process may use), got {CPUS + 1}"),
        # train's range (numpy refuses -1; 2**70 was accepted)
        (["--n", "2", "--seed", "-1"], "--seed must be in [0, 4294967295], got -1"),
        (["--n", "2", "--seed", str(2**32)], f"--seed must be in [0, 4294967295], got {2**32}"),
        (["--n", "2", "--seed", str(2**70)], f"--seed must be in [0, 4294967295], got {2**70}"),
        (["--n", "2", "--pose-scale", "inf"], "--pose-scale must be finite, got inf"),  # nulls
        (["--n", "2", "--pose-scale", "nan"], "--pose-scale must be finite, got nan"),
        (["--n", "2", "--back-view-rate", "2"], "--back-view-rate must be in [0, 1], got 2.0"),
        # finite, but overflowing the pose or the view into NaN joints
        (["--n", "2", "--pose-scale", "1e308"], "--pose-scale must be in [0, 10], got 1e+308"),
        (["--n", "2", "--tilt-std-deg", "1e308"],
         "--tilt-std-deg must be in [0, 180], got 1e+308"),
        (["--n", "2", "--occluder-scale", "11"], "--occluder-scale must be in [0, 10], got 11.0"),
        (["--n", "x"], "argument --n: invalid int value: 'x' (see handuq synth --help)"),
    ],
)  # fmt: skip
def test_synth_bad_arguments(tmp_path, capsys, flags, expected):
    out = tmp_path / "data"
    assert main(["synth", "--out", str(out), "--quiet", *flags]) == 2
    assert _one_line(capsys) == f"handuq synth: error: {expected}"
    assert not out.exists()
    assert not list(tmp_path.iterdir())


def test_synth_refuses_what_the_disk_cannot_hold_before_rendering(tmp_path, capsys, monkeypatch):
    """Catches: the free-space estimate gone (the run would render until the disk is full)."""
    import collections

    import handuq.data.synth as synth

    usage = collections.namedtuple("usage", "total used free")
    monkeypatch.setattr(synth.shutil, "disk_usage", lambda path: usage(10**6, 10**6 - 1000, 1000))
    monkeypatch.setattr(synth, "_rendered", lambda *args: pytest.fail("rendering started"))
    out = tmp_path / "data"
    assert main(["synth", "--out", str(out), "--n", "2", "--size", "32", "--quiet"]) == 2
    assert _one_line(capsys) == (
        f"handuq synth: error: {out}: 2 samples of 32 px need at least 50.5 kB, but only "
        "1.0 kB is free there"
    )
    assert not list(tmp_path.iterdir())


def test_synth_refuses_to_write_a_nan_label(tmp_path, capsys, monkeypatch):
    """Whatever the scene options let through, no ``null`` is written with exit 0. Catches: the
    check of each chunk's JSON rows gone."""
    import handuq.data.synth as synth

    rows = synth._label_rows

    def with_a_nan(records):
        labels = rows(records)
        labels["verts"][3, 5, 1] = np.nan
        return labels

    monkeypatch.setattr(synth, "_label_rows", with_a_nan)
    out = tmp_path / "data"
    assert main(["synth", "--out", str(out), "--n", "40", "--size", "32", "--quiet"]) == 2
    assert _one_line(capsys) == (
        f"handuq synth: error: {out / 'training_verts.json'}: sample 3: verts: a NaN or "
        "infinite value (the scene options overflowed?); nothing written"
    )
    assert not list(tmp_path.iterdir())


def test_synth_of_a_billion_samples_is_refused_at_once_in_little_memory(tmp_path):
    """``--n 1000000000`` allocated 4.4 GB (a task per chunk) before rendering. Catches: the
    free-space check gone (the command then renders: the timeout fails the test)."""
    out = tmp_path / "data"
    code = (
        "import resource, sys; from handuq.cli import main; "
        f"code = main(['synth', '--out', {str(out)!r}, '--n', '1000000000', '--quiet']); "
        "print(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss); sys.exit(code)"
    )
    result = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                            timeout=120)  # fmt: skip
    assert result.returncode == 2, result.stderr
    assert re.fullmatch(
        rf"handuq synth: error: {re.escape(str(out))}: 1000000000 samples of 224 px need at "
        r"least 37\.5 TB, but only \d+\.\d [kMGT]?B is free there\n",
        result.stderr,
    ), result.stderr
    assert int(result.stdout) < 2 * 2**20  # KiB: the interpreter and torch, nothing per sample
    assert not list(tmp_path.iterdir())


@pytest.mark.parametrize("kind", ["parent-is-a-file", "unwritable"])
def test_synth_unwritable_output_names_the_path(tmp_path, capsys, kind):
    (tmp_path / "file").write_text("x")
    out = tmp_path / "file" / "data" if kind == "parent-is-a-file" else Path("/proc/handuq-x")
    assert main(["synth", "--out", str(out), "--n", "2", "--quiet"]) == 2
    problem = {
        "parent-is-a-file": f"cannot write: {tmp_path / 'file'} is a file, not a folder",
        "unwritable": "cannot write in /proc: a system folder, not storage",
    }[kind]
    assert _one_line(capsys) == f"handuq synth: error: {out}: {problem}"


def test_synth_refuses_a_file_as_its_output_folder(tmp_path, capsys):
    """Catches: a file given as --out reported as a non-empty folder."""
    out = tmp_path / "data"
    out.write_text("x")
    assert main(["synth", "--out", str(out), "--n", "2", "--quiet"]) == 2
    assert _one_line(capsys) == (
        f"handuq synth: error: {out}: exists and is a file, not a folder; give a folder"
    )
    assert out.read_text() == "x"


def _synth_process(out: Path, workers: int, **popen) -> subprocess.Popen:
    return subprocess.Popen(
        [sys.executable, "-m", "handuq.cli", "synth", "--out", str(out), "--n", "4000",
         "--size", "64", "--quiet", "--workers", str(workers)],
        stderr=subprocess.PIPE, text=True, **popen,
    )  # fmt: skip


def _wait_for_images(process: subprocess.Popen, folder: Path) -> None:
    deadline = time.monotonic() + 120
    while not list(folder.glob(".data.partial-*/training/rgb/*.jpg")):
        assert process.poll() is None, process.communicate()[1]
        assert time.monotonic() < deadline
        time.sleep(0.05)


def _session_ended(session: int) -> bool:
    """Whether no process of the session (its process group) is left, within 10 s."""
    deadline = time.monotonic() + 10
    while time.monotonic() < deadline:
        try:
            os.killpg(session, 0)
        except ProcessLookupError:
            return True
        time.sleep(0.05)
    return False


needs_two_cpus = pytest.mark.skipif(CPUS < 2, reason="--workers 2 needs two CPUs")


@pytest.mark.parametrize(
    ("signum", "workers"),
    [(signal.SIGTERM, 1), (signal.SIGHUP, 1), (signal.SIGINT, 1),
     pytest.param(signal.SIGTERM, 2, marks=needs_two_cpus),
     pytest.param(signal.SIGHUP, 2, marks=needs_two_cpus)],
)  # fmt: skip
def test_a_stop_signal_removes_the_partial_folder(tmp_path, signum, workers):
    """Any stop signal mid-render, to the main process: exit 128 + signum, its one line, no
    .partial-PID folder, no worker left. Catches: the workers not killed and joined before the
    folder is removed (they write into it after the removal), a worker's traceback."""
    out = tmp_path / "data"
    process = _synth_process(out, workers, start_new_session=True)
    try:
        _wait_for_images(process, tmp_path)
        process.send_signal(signum)
        _, err = process.communicate(timeout=60)
    finally:
        with contextlib.suppress(ProcessLookupError):
            os.killpg(process.pid, signal.SIGKILL)
    assert process.returncode == 128 + signum
    assert err == f"handuq synth: stopped by {signal.Signals(signum).name}\n"
    assert _session_ended(process.pid)
    assert not list(tmp_path.iterdir())


@needs_two_cpus
@pytest.mark.parametrize("signum", [signal.SIGTERM, signal.SIGINT, signal.SIGHUP])
def test_a_stop_signal_to_the_process_group_ends_the_workers_silently(tmp_path, signum):
    """A signal to the whole group (Ctrl-C, a scheduler's stop) reaches the workers too.
    Catches: workers without the pool policy (each prints a traceback of the main process's
    handler), and a pool whose shared queue lock a dying worker can leave held (SIGTERM to the
    group hung ``Pool.terminate``: the timeout fails the test)."""
    out = tmp_path / "data"
    process = _synth_process(out, 2, start_new_session=True)
    try:
        _wait_for_images(process, tmp_path)
        os.killpg(process.pid, signum)
        _, err = process.communicate(timeout=60)
    finally:
        with contextlib.suppress(ProcessLookupError):
            os.killpg(process.pid, signal.SIGKILL)
    assert process.returncode == 128 + signum
    assert err == f"handuq synth: stopped by {signal.Signals(signum).name}\n"
    assert _session_ended(process.pid)
    assert not list(tmp_path.iterdir())


@needs_two_cpus
def test_a_clean_run_with_workers_prints_nothing_on_stderr(tmp_path):
    """``demo`` printed a ForkPoolWorker traceback on a clean exit (``Pool.terminate`` sent
    SIGTERM to workers holding the CLI's raising handler)."""
    result = subprocess.run(
        [sys.executable, "-m", "handuq.cli", "synth", "--out", str(tmp_path / "data"), "--n",
         "40", "--size", "32", "--quiet", "--workers", "2"],
        capture_output=True, text=True, timeout=120,
    )  # fmt: skip
    assert result.returncode == 0 and result.stderr == ""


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


def _file_size_limited(limit_bytes: int):  # noqa: ANN202 - a preexec_fn
    def limit() -> None:
        resource.setrlimit(resource.RLIMIT_FSIZE, (limit_bytes, limit_bytes))
        signal.signal(signal.SIGXFSZ, signal.SIG_IGN)  # a write past it fails with EFBIG

    return limit


@pytest.mark.parametrize(
    ("limit_bytes", "workers", "failing"),
    [(100_000, 1, "training_verts.json"),  # a label file, written by this process
     pytest.param(500, 2, "training/rgb/00000000.jpg", marks=needs_two_cpus)],  # by a worker
)  # fmt: skip
def test_a_failed_write_names_the_output_file_not_the_hidden_folder(
    tmp_path, limit_bytes, workers, failing
):
    """A write that fails (here past a file-size limit, as on a full disk) is one line naming
    the file under OUT, as the user knows it. Catches: the error naming
    OUT/.OUT.partial-PID/..., a worker's error not handed to the main process."""
    out = tmp_path / "data"
    result = subprocess.run(
        [sys.executable, "-m", "handuq.cli", "synth", "--out", str(out), "--n", "40",
         "--size", "32", "--quiet", "--workers", str(workers)],
        capture_output=True, text=True, timeout=120, preexec_fn=_file_size_limited(limit_bytes),
    )  # fmt: skip
    assert result.returncode == 2
    assert result.stderr == f"handuq synth: error: {out / failing}: File too large\n"
    assert not list(tmp_path.iterdir())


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
