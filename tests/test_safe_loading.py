"""No file a user hands to handuq runs code: a checkpoint whose pickle calls ``os.system``.

Each malicious file would create a marker file when unpickled by the standard library. Every
command that reads a checkpoint is run on one file of each format (a legacy non-zip torch
file, a plain pickle, a ``torch.save`` zip); each must exit 2 with one line naming the file,
and the marker must not exist. This catches any reader that falls back to ``pickle.load``
(as ``torch.load``'s legacy format does through ``pickle_module.load``).
"""

from __future__ import annotations

import os
import pickle
import subprocess
import sys
from pathlib import Path

import pytest
import torch

from handuq.cli import main
from handuq.data.synth import generate_dataset
from handuq.models.checkpoint import read_checkpoint

FORMATS = ("legacy", "plain-pickle", "zip")


class _Payload:
    """Unpickling this calls ``os.system(command)``."""

    def __init__(self, command: str) -> None:
        self.command = command

    def __reduce__(self) -> tuple:
        return (os.system, (self.command,))


def _malicious(path: Path, marker: Path, kind: str) -> Path:
    payload = {"state_dict": {"x": torch.zeros(1)}, "handuq": _Payload(f"touch {marker}")}
    if kind == "legacy":
        torch.save(payload, path, _use_new_zipfile_serialization=False)
    elif kind == "zip":
        torch.save(payload, path)
    else:
        path.write_bytes(pickle.dumps(payload))
    return path


def test_the_payload_really_runs_under_plain_pickle(tmp_path):
    """The fixture itself: unpickled by the standard library, the file does create the marker
    (otherwise every test below would pass for nothing)."""
    marker = tmp_path / "ran"
    path = _malicious(tmp_path / "evil.pkl", marker, "plain-pickle")
    subprocess.run(
        [sys.executable, "-c", f"import pickle; pickle.load(open({str(path)!r}, 'rb'))"],
        check=False,
    )
    assert marker.exists()


@pytest.mark.parametrize("kind", FORMATS)
def test_read_checkpoint_never_runs_the_payload(tmp_path, kind):
    marker = tmp_path / "ran"
    path = _malicious(tmp_path / "evil.ckpt", marker, kind)
    try:
        read_checkpoint(path)
    except Exception:  # noqa: BLE001 - refusing is fine; running is not
        pass
    assert not marker.exists()


@pytest.fixture(scope="module")
def data_root(tmp_path_factory) -> Path:
    root = tmp_path_factory.mktemp("safe") / "synth"
    generate_dataset(root, 4, 4, seed=0, size_px=64)
    return root


def _commands(evil: Path, data: Path, out: Path) -> dict[str, list[str]]:
    image = next((data / "evaluation" / "rgb").glob("*.jpg"))
    return {
        "import-checkpoint": ["import-checkpoint", str(evil), "--out", str(out / "m.ckpt")],
        "infer": ["infer", "--checkpoint", str(evil), "--dataset", "synthetic", "--root",
                  str(data), "--out", str(out / "pred")],
        "predict": ["predict", str(image), "--checkpoint", str(evil), "--out", str(out / "p")],
        "export-onnx": ["export-onnx", str(evil), str(out / "m.onnx")],
        "train init_checkpoint": ["train", "--preset", "tiny", "--set",
                                  f"data.train.0.root={data}", "--set",
                                  f"model.init_checkpoint={evil}", "--max-steps", "1",
                                  "--out", str(out / "run")],
    }  # fmt: skip


@pytest.mark.parametrize("kind", FORMATS)
@pytest.mark.parametrize(
    "command", ["import-checkpoint", "infer", "predict", "export-onnx", "train init_checkpoint"]
)
def test_every_command_refuses_without_running_the_payload(
    tmp_path, data_root, capsys, kind, command
):
    marker = tmp_path / "ran"
    evil = _malicious(tmp_path / "evil.ckpt", marker, kind)
    code = main(_commands(evil, data_root, tmp_path)[command])
    err = capsys.readouterr().err.strip()
    assert code == 2
    assert not marker.exists()
    assert len(err.splitlines()) == 1 and str(evil) in err, err


@pytest.mark.parametrize("kind", FORMATS)
def test_resume_from_a_malicious_last_ckpt_does_not_run_it(tmp_path, data_root, capsys, kind):
    marker = tmp_path / "ran"
    run = tmp_path / "run"
    (run / "checkpoints").mkdir(parents=True)
    evil = _malicious(run / "checkpoints" / "last.ckpt", marker, kind)
    code = main(["train", "--preset", "tiny", "--set", f"data.train.0.root={data_root}",
                 "--max-steps", "2", "--out", str(run), "--resume"])  # fmt: skip
    err = capsys.readouterr().err.strip()
    assert code == 2
    assert not marker.exists()
    assert str(evil) in err, err
