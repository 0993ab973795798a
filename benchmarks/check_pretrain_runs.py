"""Check the pre-training states kept under ``benchmarks/pretrain_runs`` (its README says why
each is kept and how to remake the others).

Run from the repository root::

    .venv/bin/python benchmarks/check_pretrain_runs.py

- ``stage4/last.ckpt``, the state behind the shipped ``handuq-tiny-synth``: the resume reader
  accepts it with its config, and exporting it gives the shipped file's tensors exactly (the
  export's metadata holds today's resolved config, which has gained keys since the shipped
  file was made, so the bytes differ);
- ``wide-cnn/step-007500-export.ckpt``: the file stage 2 of ``handuq-wide-synth`` started from
  (its manifest's ``init_checkpoint_sha256``), so that stage can be rerun from the repository.

Prints one line per check and exits 1 if any fails.
"""

from __future__ import annotations

import subprocess
import sys
import tempfile
from pathlib import Path

import torch

from handuq.fileio import sha256_file
from handuq.safe_load import read_checkpoint
from handuq.training.config import load_config
from handuq.training.run import check_resumable, check_resumed_config
from handuq.weights import SHIPPED_DIR, manifest

RUNS = Path(__file__).resolve().parent / "pretrain_runs"


def check_stage4() -> str:
    folder = RUNS / "stage4"
    last = folder / "last.ckpt"
    check_resumable(last)
    check_resumed_config(load_config(folder / "config.yaml", []), folder, last)
    shipped = manifest("handuq-tiny-synth")
    with tempfile.TemporaryDirectory() as tmp:
        run = Path(tmp) / "run"
        (run / "checkpoints").mkdir(parents=True)
        state = run / "checkpoints" / "step-030000.ckpt"
        state.write_bytes(last.read_bytes())
        for name in ("config.yaml", "curve.csv", "lineage.json"):
            (run / name).write_bytes((folder / name).read_bytes())
        export = Path(tmp) / "handuq-tiny-synth.ckpt"
        handuq = Path(sys.executable).with_name("handuq")
        command = [str(handuq), "pretrain", "--out", str(run), "--export", str(export),
                   "--checkpoint", str(state)]  # fmt: skip
        subprocess.run(command, check=True, capture_output=True)
        exported = read_checkpoint(export)["state_dict"]
    expected = read_checkpoint(SHIPPED_DIR / shipped["file"])["state_dict"]
    if exported.keys() != expected.keys():
        raise AssertionError("the export's tensors are not named as the shipped file's")
    for key, value in expected.items():
        if not torch.equal(exported[key], value):
            raise AssertionError(f"the export's {key} differs from the shipped file's")
    return f"resumable, exports the shipped file's {len(expected)} tensors exactly"


def check_wide_start() -> str:
    start = RUNS / "wide-cnn" / "step-007500-export.ckpt"
    shipped = manifest("handuq-wide-synth")
    digest = sha256_file(start)
    if digest != shipped["init_checkpoint_sha256"]:
        raise AssertionError(f"sha256 {digest[:12]} is not the manifest's init_checkpoint_sha256")
    return f"the start of handuq-wide-synth's last stage (sha256 {digest[:12]})"


def main() -> int:
    failed = 0
    for name, check in (("stage4/last.ckpt", check_stage4),
                        ("wide-cnn/step-007500-export.ckpt", check_wide_start)):  # fmt: skip
        try:
            print(f"ok      {name}: {check()}")
        except (AssertionError, OSError, ValueError, subprocess.CalledProcessError) as error:
            failed += 1
            print(f"FAILED  {name}: {error}")
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
