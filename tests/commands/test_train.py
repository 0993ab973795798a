"""``handuq train`` refuses a bad config before it imports torch, Lightning or a model."""

import subprocess
import sys

import pytest


@pytest.mark.parametrize(
    ("override", "message"),
    [
        ("optim.lr=nan", "optim.lr must be a finite number > 0, got nan"),
        ("model.head=nope", "model.head: unknown head kind 'nope'; valid: deterministic,"),
        ("model.preset=nope", "model.preset: unknown model preset 'nope'; valid: hamer,"),
        ("data.train.0.kind=rendered", None),  # a valid config: not refused
        ("loss.nll=release", "loss.nll: release needs a head of the paper's release"),
    ],
)
def test_a_bad_config_is_refused_before_torch_is_imported(tmp_path, override, message):
    """Catches torch, Lightning or the training code imported before the config is checked
    (a refusal took 7-9 s on the 2-core machine, then 3-4 s with torch alone; without either
    about 0.25 s: ``benchmarks/refusal_time.py``)."""
    code = (
        "import sys\n"
        "from handuq.training.config import load_config\n"
        "from handuq.errors import InputError\n"
        "try:\n"
        "    load_config(None, sys.argv[1:], preset='tiny')\n"
        "    print('accepted')\n"
        "except InputError as error:\n"
        "    print('refused', error)\n"
        "loaded = sorted(m for m in sys.modules if m.split('.')[0] in ('torch', 'lightning'))\n"
        "print(loaded)\n"
    )
    result = subprocess.run([sys.executable, "-c", code, override],
                            capture_output=True, text=True, timeout=120)  # fmt: skip
    verdict, loaded = result.stdout.strip().splitlines()
    assert loaded == "[]", result.stdout + result.stderr
    if message is None:
        assert verdict == "accepted"
    else:
        assert verdict.startswith("refused") and message in verdict, verdict


@pytest.mark.parametrize("command", ["train", "pretrain"])
def test_the_command_refuses_before_it_imports_torch_or_writes(tmp_path, command):
    """Catches the command's own imports (pretrain's torch thread setting) before the check."""
    code = (
        "import sys\n"
        "from handuq.cli import main\n"
        "code = main([sys.argv[1], '--set', 'trainer.seed=-1', '--out', sys.argv[2]])\n"
        "print(code, sorted(m for m in sys.modules if m.split('.')[0] in ('torch', 'lightning')))\n"
    )
    result = subprocess.run([sys.executable, "-c", code, command, str(tmp_path / "run")],
                            capture_output=True, text=True, timeout=120)  # fmt: skip
    assert result.stdout.strip() == "2 []", result.stdout + result.stderr
    assert result.stderr == (
        f"handuq {command}: error: override 'trainer.seed=-1': trainer.seed must be in "
        "[0, 4294967295], got -1\n"
    )
    assert not (tmp_path / "run").exists()
