"""``handuq train`` refuses a bad config before it imports Lightning or builds a model."""

import subprocess
import sys


def test_a_bad_config_is_refused_before_lightning_is_imported(tmp_path):
    """Catches the training code imported before the config is checked (a refusal then took
    7-9 s on the 2-core machine; ``benchmarks`` have no timing of it yet)."""
    code = (
        "import sys\n"
        "from handuq.cli import main\n"
        "code = main(['train', '--set', 'optim.lr=nan', '--out', sys.argv[1]])\n"
        "loaded = sorted(m for m in sys.modules if m.split('.')[0] == 'lightning'"
        " or m == 'handuq.training.run')\n"
        "print(code, loaded)\n"
    )
    result = subprocess.run([sys.executable, "-c", code, str(tmp_path / "run")],
                            capture_output=True, text=True, timeout=120)  # fmt: skip
    assert result.stdout.strip() == "2 []", result.stdout + result.stderr
    assert "optim.lr must be a finite number > 0, got nan" in result.stderr
    assert not (tmp_path / "run").exists()
