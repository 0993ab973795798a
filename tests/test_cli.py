import importlib
import subprocess
import sys

from handuq.cli import COMMANDS, command_help, main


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
