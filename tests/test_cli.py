import subprocess
import sys

from handuq.cli import COMMANDS, main


def test_help_lists_every_command(capsys):
    assert main([]) == 2
    out = capsys.readouterr().out
    for name in COMMANDS:
        assert name in out


def test_console_script_runs():
    result = subprocess.run(
        [sys.executable, "-m", "handuq.cli", "--version"], capture_output=True, text=True
    )
    assert result.returncode == 0
    assert "handuq" in result.stdout
