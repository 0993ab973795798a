"""Refusals of the commands, run for real: exit code 2, exactly one stderr line naming the
argument or path and the problem, no traceback, nothing left looking like a finished output;
and SIGTERM during a write, in a real subprocess, leaves no temporary file.

Each test's docstring names the breakage it was seen to catch.
"""

import errno
import os
import select
import signal
import stat
import subprocess
import sys

import pytest
import torch

from handuq.cli import main
from handuq.data.synth import generate_dataset
from handuq.models import build_model, save_model_checkpoint

NO_CUDA = not torch.cuda.is_available()


@pytest.fixture(scope="module")
def files(tmp_path_factory):
    """A 3-sample synthetic split, a tiny ``ours`` checkpoint, one whose uncertainty head and
    one whose every weight is 1e30 (finite weights whose activations overflow), one with a
    NaN weight, ``infer``'s output for the split and a regular file."""
    root = tmp_path_factory.mktemp("reliability")
    data = generate_dataset(root / "data", n_train=0, n_eval=3, seed=2, size_px=64)
    torch.manual_seed(0)
    model = build_model("tiny", head="ours")
    save_model_checkpoint(model, root / "ours.ckpt")
    with torch.no_grad():
        next(model.uncertainty_head.parameters()).view(-1)[0] = float("nan")
        save_model_checkpoint(model, root / "one_nan_weight.ckpt")
        for parameter in model.uncertainty_head.parameters():
            parameter.fill_(1e30)
        save_model_checkpoint(model, root / "nan_head.ckpt")
        for parameter in model.parameters():
            parameter.fill_(1e30)
        save_model_checkpoint(model, root / "nan.ckpt")
    infer = ["infer", "--checkpoint", str(root / "ours.ckpt"), "--dataset", "synthetic"]
    assert main([*infer, "--root", str(data), "--out", str(root / "pred")]) == 0
    (root / "a_file").write_text("a regular file, so nothing can be created below it\n")
    return root


def _refused(code, capsys, command, *needles):
    """Exit code 2 and exactly one ``handuq COMMAND: error: ...`` line holding ``needles``.

    ``splitlines`` also splits at ``\\r``, so a progress bar drawn on stderr fails too."""
    err = capsys.readouterr().err
    lines = err.splitlines()
    assert code == 2, err
    assert len(lines) == 1, err
    assert lines[0].startswith(f"handuq {command}: error: "), err
    assert "Traceback" not in err
    for needle in needles:
        assert needle in lines[0], (needle, lines[0])
    return lines[0]


def _infer(files, out, *extra, checkpoint="ours.ckpt"):
    return main(["infer", "--checkpoint", str(files / checkpoint), "--dataset", "synthetic",
                 "--root", str(files / "data"), "--out", str(out), *extra])  # fmt: skip


@pytest.mark.parametrize(
    ("extra", "needles"),
    [
        (["--split", "bogus"], ["--split 'bogus'", "training, evaluation"]),
        (["--batch-size", "0"], ["--batch-size 0", "positive integer"]),
        (["--batch-size", "-4"], ["--batch-size -4", "positive integer"]),
        (["--device", "nonsense"], ["--device 'nonsense'"]),
        pytest.param(
            ["--device", "cuda"], ["--device 'cuda'", "CUDA is not available"],
            marks=pytest.mark.skipif(not NO_CUDA, reason="CUDA is available here"),
        ),
    ],
)  # fmt: skip
def test_infer_refuses_bad_arguments_before_running(files, tmp_path, capsys, extra, needles):
    """Catches: the split reaching the dataset (``split must be one of``, no flag named), the
    batch size reaching the DataLoader (its ValueError, no flag named), ``--device cuda``
    reaching ``torch.load`` (reported as "not a readable torch checkpoint")."""
    out = tmp_path / "out"
    _refused(_infer(files, out, *extra), capsys, "infer", *needles)
    assert not out.exists()


# where -> (an output path that cannot be created even by root, what the early check says)
UNWRITABLE = {
    "below_a_file": (lambda files: files / "a_file" / "out", "is a file, not a folder"),
    "proc": (lambda files: "/proc/handuq_out", "cannot write in /proc"),
    "dev": (lambda files: "/dev/handuq_out", "cannot write in /dev"),
}


def _command(files, name, out):
    checkpoint = str(files / "ours.ckpt")
    data = files / "data"
    return {
        "infer": ["infer", "--checkpoint", checkpoint, "--dataset", "synthetic", "--root",
                  str(data), "--out", str(out)],
        "predict": ["predict", str(data / "evaluation" / "rgb"), "--checkpoint", checkpoint,
                    "--out", str(out)],
        "evaluate": ["evaluate", "--gt", str(data), "--pred", str(files / "pred" / "pred.json"),
                     "--uncertainty", str(files / "pred" / "uncertainty.npz"), "--bootstrap",
                     "0", "--out", str(out)],
        "export-onnx": ["export-onnx", checkpoint, str(out) + ".onnx"],
        "synth": ["synth", "--out", str(out), "--n", "1", "--size", "64", "--quiet"],
    }[name]  # fmt: skip


@pytest.mark.parametrize("where", ["below_a_file", "proc", "dev"])
@pytest.mark.parametrize("command", ["infer", "predict", "evaluate", "export-onnx", "synth"])
def test_unwritable_output_is_refused_before_any_work(files, capsys, command, where):
    """Catches: removing the early ``check_writable_*`` call (each command then did its work
    first: infer ran the model, evaluate computed every metric, and the late OSError said
    "Not a directory" or "cannot write to ...: No such file or directory")."""
    path, problem = UNWRITABLE[where]
    out = path(files)
    _refused(main(_command(files, command, out)), capsys, command, str(out), problem)


@pytest.mark.parametrize("target", ["/dev/null", "pipe", "link"])
def test_export_onnx_never_replaces_a_device_a_pipe_or_a_link(files, tmp_path, capsys, target):
    """``export-onnx CKPT /dev/null`` as root exited 0 and its rename replaced the device with
    a regular file. Catches: the output-path policy dropped from ``atomic_path`` (the pipe and
    the link then become regular files too)."""
    (tmp_path / "model.onnx").write_text("kept")
    os.mkfifo(tmp_path / "pipe")
    os.symlink(tmp_path / "model.onnx", tmp_path / "link")
    path = target if target.startswith("/") else str(tmp_path / target)
    problem = {"/dev/null": "cannot write in /dev", "pipe": "is not a regular file",
               "link": "is a symbolic link"}[target]  # fmt: skip
    _refused(
        main(["export-onnx", str(files / "ours.ckpt"), path]), capsys, "export-onnx", path, problem
    )
    assert stat.S_ISCHR(os.stat("/dev/null").st_mode)
    assert stat.S_ISFIFO((tmp_path / "pipe").lstat().st_mode)
    assert (tmp_path / "link").is_symlink() and (tmp_path / "model.onnx").read_text() == "kept"


def test_an_unexpected_exception_is_one_line_with_exit_2(files, capsys, monkeypatch):
    """Whatever the exception underneath, the user sees one line and exit 2, no traceback.
    Catches: the CLI catching only handuq's, OS and value errors (a TypeError, an
    OverflowError or a RecursionError from a library then printed its traceback)."""
    for error in (
        TypeError("unsupported operand"),
        OverflowError("int too large"),
        RecursionError(),
    ):

        def broken(*args, error=error, **kwargs):
            raise error

        monkeypatch.setattr("handuq.commands.params.run", broken)
        _refused(
            main(["params"]),
            capsys,
            "params",
            type(error).__name__ if not isinstance(error, RecursionError) else "nested too deeply",
            "HANDUQ_TRACEBACK=1",
        )


@pytest.mark.parametrize("command", ["infer", "predict", "export-onnx"])
def test_a_checkpoint_with_one_nan_weight_is_refused_when_loaded(files, tmp_path, capsys, command):
    """One NaN among the uncertainty head's weights: ``predict`` wrote JSON full of ``null``
    with exit 0. Catches the finiteness check dropped from the checkpoint loader (each command
    then depends on its own output check, and predict had none)."""
    checkpoint = files / "one_nan_weight.ckpt"
    argv = _command(files, command, tmp_path / "out")
    argv[argv.index(str(files / "ours.ckpt"))] = str(checkpoint)
    _refused(
        main(argv),
        capsys,
        command,
        f"{checkpoint}: 1 tensors hold NaN or infinite values: uncertainty_head.",
        "a damaged checkpoint",
    )
    assert not (tmp_path / "out").exists() and not (tmp_path / "out.onnx").exists()


def test_export_onnx_refuses_a_folder_as_its_output(files, tmp_path, capsys):
    """Catches: the export moving ``OUT.onnx`` into an existing folder of that name."""
    folder = tmp_path / "model.onnx"
    folder.mkdir()
    code = main(["export-onnx", str(files / "ours.ckpt"), str(folder)])
    _refused(code, capsys, "export-onnx", str(folder), "is a folder")
    assert list(folder.iterdir()) == []


@pytest.mark.parametrize(
    ("extra", "needles"),
    [
        (["--opset", "99"], ["--opset 99", "opsets 18 to"]),
        (["--opset", "0"], ["--opset 0", "opsets 18 to"]),
        (["--rtol", "-1"], ["--rtol -1", ">= 0"]),
        (["--atol", "-1"], ["--atol -1", ">= 0"]),
        (["--atol", "nan"], ["--atol nan", ">= 0"]),
    ],
)
def test_export_onnx_refuses_bad_options(files, tmp_path, capsys, extra, needles):
    """Catches: opset 0 reported as 0 but written as 18 (torch keeps 18 below it), opset 99
    failing deep in onnxruntime after the export, a negative tolerance turned into a
    "disagrees with PyTorch" mismatch that names no flag."""
    out = tmp_path / "model.onnx"
    code = main(["export-onnx", str(files / "ours.ckpt"), str(out), *extra])
    _refused(code, capsys, "export-onnx", *needles)
    assert list(tmp_path.iterdir()) == []


@pytest.mark.parametrize(
    ("checkpoint", "array"), [("nan.ckpt", "joints_m"), ("nan_head.ckpt", "joint_cov_m2")]
)
def test_infer_refuses_non_finite_predictions(files, tmp_path, capsys, checkpoint, array):
    """Finite weights whose activations overflow. Catches: removing the ``first_non_finite``
    check (exit 0 and NaN covariances written; with only the head overflowing, the joints are
    finite and only the covariance check catches it)."""
    out = tmp_path / "out"
    code = _infer(files, out, "--full-covariance", checkpoint=checkpoint)
    _refused(code, capsys, "infer", str(files / checkpoint), "sample 0", array, "NaN")
    assert not out.exists()


def _disk_full(*args):
    raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))


def test_infer_on_a_full_disk_names_the_file_and_leaves_nothing(
    files, tmp_path, capsys, monkeypatch
):
    """The disk fills up when the first output is flushed. Catches: ``atomic_path`` re-raising
    the bare OSError (the line then said only "No space left on device", naming no file)."""
    monkeypatch.setattr("handuq.fileio.os.fsync", _disk_full)
    out = tmp_path / "out"
    _refused(_infer(files, out), capsys, "infer", "uncertainty.npz", "No space left on device")
    assert list(out.iterdir()) == []  # no pred.json, no temporary file


def test_evaluate_on_a_full_disk_leaves_no_metrics(files, tmp_path, capsys, monkeypatch):
    """Catches: an OSError at the write escaping as a traceback, or a metrics.json or a
    temporary file left behind."""
    monkeypatch.setattr("handuq.fileio.os.fsync", _disk_full)
    out = tmp_path / "out"
    code = main(_command(files, "evaluate", out))
    _refused(code, capsys, "evaluate", "report.md", "No space left on device")
    assert not (out / "metrics.json").exists()
    assert not list(out.glob(".*.tmp"))


_STALLED_WRITE = """
import json, sys, time
from handuq.cli import main

def stalled_dump(obj, handle, **options):  # the metrics.json write starts, then hangs
    handle.write("{")
    handle.flush()
    print("writing", flush=True)
    time.sleep(600)

json.dump = stalled_dump
sys.exit(main(sys.argv[1:]))
"""


@pytest.mark.parametrize("signum", [signal.SIGTERM, signal.SIGINT, signal.SIGHUP])
def test_a_stop_signal_during_a_write_removes_the_temporary_file(files, tmp_path, signum):
    """``handuq evaluate`` in a subprocess receives SIGTERM, SIGINT or SIGHUP while
    ``metrics.json`` is being written: exit ``128 + signum``, one line. Catches:
    ``atomic_path`` not removing its temporary file on a BaseException (``Stopped``), or the
    CLI not turning the signal into ``Stopped`` (the process then dies at once with -15, -2
    or -1 and the ``.metrics.json.*.tmp`` file stays)."""
    out = tmp_path / "out"
    argv = _command(files, "evaluate", out)
    process = subprocess.Popen(
        [sys.executable, "-c", _STALLED_WRITE, *argv],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
    )  # fmt: skip
    try:
        ready, _, _ = select.select([process.stdout], [], [], 300)
        assert ready, "the metrics.json write did not start within 300 s"
        assert process.stdout.readline().strip() == "writing"
        assert len(list(out.glob(".metrics.json.*.tmp"))) == 1  # the write is under way
        process.send_signal(signum)
        _, err = process.communicate(timeout=60)
    finally:
        process.kill()
    assert process.returncode == 128 + signum
    assert err.splitlines() == [f"handuq evaluate: stopped by {signal.Signals(signum).name}"]
    assert not list(out.glob(".*.tmp"))
    assert not (out / "metrics.json").exists()


@pytest.mark.parametrize("seed", [-1, 2**70])
def test_demo_refuses_a_seed_out_of_range_before_any_work(tmp_path, capsys, seed):
    """``demo --seed 2**70`` rendered its data and started fine-tuning before numpy refused
    the seed in a line naming no flag. Catches the range check dropped from the command."""
    out = tmp_path / "demo"
    code = main(["demo", "--preset", "tiny", "--seed", str(seed), "--out", str(out)])
    _refused(code, capsys, "demo", f"--seed must be in [0, 4294967295], got {seed}")
    assert not out.exists()


_STALLED_IMPORT = """
import importlib.abc, sys, time
from handuq.cli import main

class StalledImport(importlib.abc.MetaPathFinder):  # the command's module takes its time
    def find_spec(self, name, path=None, target=None):
        if name == "handuq.commands.synth":
            print("importing", flush=True)
            time.sleep(600)
        return None

sys.meta_path.insert(0, StalledImport())
sys.exit(main(sys.argv[1:]))
"""


@pytest.mark.parametrize("signum", [signal.SIGTERM, signal.SIGINT, signal.SIGHUP])
def test_a_stop_signal_while_the_command_is_imported_is_one_line(tmp_path, signum):
    """A stop signal while ``handuq synth``'s module is still being imported (torch takes
    seconds): exit ``128 + signum`` and one line. Catches the signal policy installed only
    after the parser has imported the command (SIGINT was then a ``KeyboardInterrupt``
    traceback; SIGTERM and SIGHUP killed the process with no line)."""
    argv = ["synth", "--out", str(tmp_path / "set"), "--n", "4"]
    process = subprocess.Popen(
        [sys.executable, "-c", _STALLED_IMPORT, *argv],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
    )  # fmt: skip
    try:
        ready, _, _ = select.select([process.stdout], [], [], 120)
        assert ready, "the import of handuq.commands.synth did not start within 120 s"
        assert process.stdout.readline().strip() == "importing"
        process.send_signal(signum)
        _, err = process.communicate(timeout=60)
    finally:
        process.kill()
    assert process.returncode == 128 + signum
    assert err.splitlines() == [f"handuq synth: stopped by {signal.Signals(signum).name}"]
    assert not (tmp_path / "set").exists()
