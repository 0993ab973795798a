import importlib
import subprocess
import sys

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
