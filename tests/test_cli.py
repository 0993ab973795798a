import importlib
import subprocess
import sys
import time

import pytest

from handuq.cli import COMMANDS, DESCRIPTION, command_help, main


def test_help_lists_every_command(capsys):
    assert main([]) == 2
    out = capsys.readouterr().out
    for name in COMMANDS:
        assert name in out


def test_each_command_help_is_its_module_help(capsys):
    """The help lines live in the command modules; ``handuq --help`` reads them unimported."""
    for name, module in COMMANDS.items():
        text = importlib.import_module(f"handuq.commands.{module}").HELP
        assert command_help(name) == text
        assert main([name, "--help"]) == 0
        assert text in " ".join(capsys.readouterr().out.split())


def test_console_script_runs():
    result = subprocess.run(
        [sys.executable, "-m", "handuq.cli", "--version"], capture_output=True, text=True
    )
    assert result.returncode == 0
    assert "handuq" in result.stdout


def test_predict_and_track_help_import_nothing_heavy():
    """Catches: a flag's default (``DEFAULT_MAX_HANDS``, the checkpoint) read from a module that
    imports numpy or torch, which makes ``--help`` take seconds."""
    script = (
        "import contextlib, io, sys\n"
        "from handuq.cli import main\n"
        "for name in ('predict', 'track'):\n"
        "    with contextlib.redirect_stdout(io.StringIO()):\n"
        "        assert main([name, '--help']) == 0\n"
        "print(' '.join(m for m in ('numpy', 'torch') if m in sys.modules))\n"
    )
    result = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True)
    assert result.returncode == 0, result.stderr
    assert result.stdout.strip() == ""


def test_help_speaks_to_users_and_lists_commands_as_they_meet_them(capsys):
    """``handuq --help``: one line of what handuq does (not the module's developer docstring
    with its RST markup), then the commands: first use, training and evaluation, the tools."""
    assert main(["--help"]) == 0
    out = capsys.readouterr().out
    assert "``" not in out and ":func:" not in out and ":mod:" not in out
    assert " ".join(out.split("\n\n")[1].split()) == DESCRIPTION  # after the usage line
    listed = [
        line.split()[0] for line in out.splitlines() if line.startswith("    ") and line.split()
    ]
    listed = [name for name in listed if name in COMMANDS]
    assert listed == [
        "demo", "predict", "track",
        "synth", "train", "pretrain", "infer", "evaluate",
        "import-checkpoint", "convert-mano", "export-onnx", "params",
    ]  # fmt: skip


def _warning_command(monkeypatch, fails):
    """A command whose run() warns through numpy, then fails (``fails``) or succeeds."""
    import types

    import numpy as np

    import handuq.cli

    def run(args):
        np.float64(1e300) * np.float64(1e300)  # numpy's RuntimeWarning, 3 lines with its source
        if fails:
            raise ValueError("x.npz: sample 3: the one line")
        return 0

    module = types.SimpleNamespace(add_arguments=lambda parser: None, run=run)
    monkeypatch.setattr(handuq.cli, "_load", lambda name: module)
    monkeypatch.delenv("PYTHONWARNINGS", raising=False)


def test_an_error_is_one_line_without_other_libraries_warnings(monkeypatch, capfd):
    """Catches: numpy's (PIL's, Lightning's) warning printed before the error's one line."""
    import warnings

    _warning_command(monkeypatch, fails=True)
    with warnings.catch_warnings(record=True) as shown:
        warnings.simplefilter("always")
        assert main(["params"]) == 2
    assert shown == []
    assert capfd.readouterr().err == "handuq params: error: x.npz: sample 3: the one line\n"


def test_a_success_shows_other_libraries_warnings_at_the_end(monkeypatch):
    import warnings

    _warning_command(monkeypatch, fails=False)
    with warnings.catch_warnings(record=True) as shown:
        warnings.simplefilter("always")
        assert main(["params"]) == 0
    assert ["overflow" in str(w.message) for w in shown] == [True]


# each command that writes a folder, its inputs missing: the lock is refused before any check
_WRITERS = {
    name: argv.split()
    for name, argv in {
        "demo": "demo --out {out}",
        "predict": "predict m.png --checkpoint m.ckpt --out {out}",
        "track": "track m.mp4 --checkpoint m.ckpt --out {out}",
        "synth": "synth --out {out} --n 2",
        "train": "train --out {out} --set optim.lr=nan",
        "pretrain": "pretrain --out {out}",
        "infer": "infer --checkpoint m.ckpt --dataset synthetic --root m --out {out}",
        "evaluate": "evaluate --pred m --gt m --out {out}",
    }.items()
}


@pytest.mark.parametrize("command", sorted(_WRITERS))
def test_a_folder_being_written_is_refused_to_a_second_writer(command, tmp_path, capsys):
    """Catches: two ``train`` (any writer) into one run folder at once, both exiting 0 with
    one's ``config.yaml`` beside the other's ``last.ckpt``."""
    from handuq.cli import WRITES_FOLDER
    from handuq.fileio import hold_folder

    assert set(_WRITERS) == WRITES_FOLDER
    out = tmp_path / "run"
    with hold_folder(out):
        code = main([a.replace("{out}", str(out)) for a in _WRITERS[command]])
    err = capsys.readouterr().err
    assert code == 2, err
    assert err == (
        f"handuq {command}: error: {out}: another handuq command is writing this folder "
        f"(it holds {tmp_path / '.run.lock'})\n"
    )
    assert list(tmp_path.iterdir()) == []


def _locked_inodes() -> set[int]:
    """The inodes of the files with a ``flock`` lock on this machine (``/proc/locks``)."""
    with open("/proc/locks") as handle:
        return {int(line.split()[5].split(":")[2]) for line in handle if " FLOCK " in line}


def test_two_synth_into_one_folder_the_second_is_refused(tmp_path, capsys):
    """Catches: the second of two concurrent writers of a folder running too (two processes)."""
    out = tmp_path / "out"
    lock = tmp_path / ".out.lock"
    # more hands than it can render in the test's time: it holds the lock until it is killed
    argv = ["synth", "--out", str(out), "--n", "100000", "--n-eval", "0", "--size", "64"]
    first = subprocess.Popen(
        [sys.executable, "-m", "handuq.cli", *argv, "--quiet"], stderr=subprocess.PIPE, text=True
    )
    try:
        deadline = time.monotonic() + 60
        while not (lock.exists() and lock.stat().st_ino in _locked_inodes()):
            assert first.poll() is None and time.monotonic() < deadline, first.stderr.read()
            time.sleep(0.05)
        assert main([*argv, "--n", "2"]) == 2
        assert first.poll() is None  # the first writer still running: it was refused by it
    finally:
        first.kill()
        first.communicate(timeout=60)
    assert capsys.readouterr().err.startswith(
        f"handuq synth: error: {out}: another handuq command is writing this folder"
    )
