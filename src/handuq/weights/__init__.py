"""Model weights shipped inside the package, loadable by name.

Each entry ``NAME`` is two files beside this module: ``NAME.ckpt`` (a handuq checkpoint,
weights only) and ``NAME.json``, its manifest: ``sha256`` of the checkpoint, the exact
``command`` that made it, ``seed``, ``steps``, ``wall_hours`` and ``cpu_hours`` (wall hours
times the machine's cores: an upper bound), the data it saw, and its
held-out metrics (``heldout``: what :func:`handuq.training.pretrain.heldout_metrics` measured,
with the hands it measured them on), and ``stages``: every run behind the weights, in order
(:func:`handuq.training.pretrain.export_pretrained`). Wherever handuq takes a checkpoint path
(``model.init_checkpoint`` of a training config, ``--checkpoint``), a shipped name works too:
:func:`resolve_checkpoint`.

The backbones (``handuq-wide-synth``, ``handuq-tiny-synth``) have a deterministic head; the
uncertainty checkpoint :data:`DEFAULT_CHECKPOINT` (``handuq-wide-synth-tree``: the kinematic
tree that ``make demo`` fine-tunes on ``handuq-wide-synth``, trained on synthetic hands only)
is the default of ``handuq predict`` and ``handuq track``; its manifest records the demo's
settings, its held-out metrics and the tracker's fitted motion models (``motion``).

The hand detector's models (``detect/NAME.tflite``, :mod:`handuq.inference.detect`) have
manifests of the same kind beside them (``detect/NAME.json``: ``file``, ``sha256``, ``bytes``,
the ``command`` that extracted it and its ``source``). :func:`checked_file` reads any of these
manifests and checks the file it names.
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any

from handuq.errors import InputError

__all__ = [
    "DEFAULT_CHECKPOINT",
    "SHIPPED_DIR",
    "checked_file",
    "manifest",
    "resolve_checkpoint",
    "shipped_names",
]

DEFAULT_CHECKPOINT = "handuq-wide-synth-tree"

SHIPPED_DIR = Path(__file__).resolve().parent


def shipped_names() -> list[str]:
    """The names of the shipped checkpoints (those with both files present)."""
    return sorted(p.stem for p in SHIPPED_DIR.glob("*.ckpt") if p.with_suffix(".json").is_file())


def manifest(name: str) -> dict[str, Any]:
    """The manifest of shipped checkpoint ``name``."""
    from handuq.fileio import read_json  # not at import: the commands' --help reads this module

    if name not in shipped_names():
        raise InputError(name, f"no shipped checkpoint of that name; shipped: {shipped_names()}")
    return read_json(SHIPPED_DIR / f"{name}.json")


def checked_file(manifest_path: str | os.PathLike[str]) -> Path:
    """The file that the manifest at ``manifest_path`` names (its ``file``, beside it); a
    missing file, or one whose sha256 is not the manifest's ``sha256``, raises
    :class:`InputError` naming the file."""
    from handuq.fileio import SMALL_BYTES, read_json, sha256_file

    manifest_path = Path(manifest_path)
    described = read_json(manifest_path, max_bytes=SMALL_BYTES)
    path, expected = manifest_path.parent / described["file"], described["sha256"]
    if not path.is_file():
        raise InputError(path, f"missing (its manifest {manifest_path.name} has sha256 {expected})")
    if sha256_file(path) != expected:
        raise InputError(path, f"sha256 differs from its manifest's {expected}: a damaged file")
    return path


def resolve_checkpoint(name_or_path: str | os.PathLike[str]) -> Path:
    """A shipped checkpoint's file for its name (:func:`checked_file` of its manifest), else
    the path itself."""
    text = str(name_or_path)
    if text not in shipped_names():
        return Path(name_or_path)
    return checked_file(SHIPPED_DIR / f"{text}.json")
