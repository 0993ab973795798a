"""handuq's checkpoint format: writing it, recognising it, and rebuilding the model from it.

A handuq checkpoint (``docs/ARCHITECTURE.md``, "Checkpoints") is a ``torch.save``'d dict with
``state_dict`` (the :class:`HandPoseModel`'s tensors, keys prefixed ``model.``) and ``handuq``
``= {"format_version": 1, "model": {"preset", "head", "mano"}, "config": ...}``; a
``num_samples`` entry in ``model`` (older checkpoints) is ignored.
The hand layer's buffers (MANO itself) are never stored: the ``mano`` entry names the file
they come from (``None``: the procedural hand). A training run's checkpoints are Lightning's
with that ``handuq`` entry added; :mod:`handuq.models.hamer_import` writes the format from
HaMeR's and the paper release's checkpoints. Files are read with
:func:`handuq.safe_load.read_checkpoint` (no code from the file runs); wherever a path is
taken, a shipped checkpoint's name works too (:func:`handuq.weights.resolve_checkpoint`).
"""

from __future__ import annotations

from collections.abc import Iterable, Mapping
from os import PathLike
from typing import Any

import torch
from torch import nn

from handuq.errors import InputError
from handuq.fileio import atomic_open
from handuq.models.hamer import HandPoseModel
from handuq.models.presets import build_model
from handuq.safe_load import read_checkpoint
from handuq.weights import resolve_checkpoint

__all__ = [
    "FORMAT_VERSION",
    "HAND_LAYER_PREFIX",
    "IMPORT_HINT",
    "MODEL_PREFIX",
    "abbreviate_keys",
    "checkpoint_model_spec",
    "handuq_metadata",
    "init_from_checkpoint",
    "load_model",
    "model_spec",
    "model_state_dict",
    "read_handuq_checkpoint",
    "save_model_checkpoint",
    "write_checkpoint",
]

FORMAT_VERSION = 1
MODEL_PREFIX = "model."
HAND_LAYER_PREFIX = "hand_layer."
#: What a refusal of a file without the ``handuq`` entry suggests by default.
IMPORT_HINT = "convert HaMeR or paper-release checkpoints with `handuq import-checkpoint`"
_LIST_LIMIT = 5


def abbreviate_keys(keys: Iterable[str]) -> str:
    """The first few ``keys``, comma-separated, with a count of the rest."""
    keys = list(keys)
    more = len(keys) - _LIST_LIMIT
    return ", ".join(keys[:_LIST_LIMIT]) + (f", ... (+{more})" if more > 0 else "")


def model_state_dict(model: nn.Module) -> dict[str, torch.Tensor]:
    """``model.state_dict()`` without the hand layer's buffers (MANO is not checkpointed)."""
    return {k: v for k, v in model.state_dict().items() if not k.startswith(HAND_LAYER_PREFIX)}


def model_spec(model: HandPoseModel) -> dict[str, Any]:
    """The ``model`` entry of a checkpoint of ``model``: what :func:`load_model` builds."""
    return {
        "preset": model.preset,
        "head": model.head_kind,
        "mano": model.mano_path,
    }


def handuq_metadata(
    spec: Mapping[str, Any], config: Mapping[str, Any] | None = None
) -> dict[str, Any]:
    """The ``handuq`` entry of a checkpoint of the model ``spec`` (:func:`model_spec`) trained
    with ``config``; Lightning's checkpoint hook adds it too."""
    return {
        "format_version": FORMAT_VERSION,
        "model": dict(spec),
        "config": None if config is None else dict(config),
    }


def write_checkpoint(
    path: str | PathLike[str],
    state: Mapping[str, torch.Tensor],
    metadata: Mapping[str, Any],
    **extra: Any,
) -> None:
    """Write a handuq checkpoint at ``path``, atomically: the model tensors ``state`` (keys
    without the ``model.`` prefix), the ``handuq`` entry ``metadata`` and ``extra`` entries.

    The same contents give the same bytes (and sha256): saved through a file handle, the zip
    archive's folder is torch's fixed ``archive``, not the temporary file's random name."""
    checkpoint = {
        "state_dict": {MODEL_PREFIX + k: v for k, v in state.items()},
        "handuq": dict(metadata),
        **extra,
    }
    with atomic_open(path, "wb") as handle:
        torch.save(checkpoint, handle)


def save_model_checkpoint(
    model: HandPoseModel, path: str | PathLike[str], config: Mapping[str, Any] | None = None
) -> None:
    """Write ``model`` as a handuq checkpoint at ``path``, atomically."""
    if model.preset is None:
        raise ValueError(
            "model.preset: a checkpoint needs a named preset (build it with build_model)"
        )
    write_checkpoint(path, model_state_dict(model), handuq_metadata(model_spec(model), config))


def read_handuq_checkpoint(
    path: str | PathLike[str], map_location: Any = "cpu", hint: str = IMPORT_HINT
) -> dict[str, Any]:
    """The checkpoint at ``path`` (a file or a shipped name), checked to be a handuq
    checkpoint of :data:`FORMAT_VERSION` with a ``model`` entry.

    Raises:
        InputError: naming the file: unreadable, no ``handuq`` entry (the message ends with
            ``hint``), another ``format_version``, or no ``model`` entry.
    """
    path = resolve_checkpoint(path)
    checkpoint = read_checkpoint(path, map_location)
    entry = checkpoint.get("handuq") if isinstance(checkpoint, Mapping) else None
    if not isinstance(entry, Mapping) or "format_version" not in entry:
        raise InputError(path, f"not a handuq checkpoint (no 'handuq' entry); {hint}")
    version = entry["format_version"]
    if version != FORMAT_VERSION:
        raise InputError(path, f"handuq format_version {version!r}, expected {FORMAT_VERSION}")
    if not isinstance(entry.get("model"), Mapping):
        raise InputError(path, "the 'handuq' entry holds no 'model' entry")
    return checkpoint


def checkpoint_model_spec(path: str | PathLike[str]) -> dict[str, Any]:
    """The ``model`` entry (``preset``, ``head``, ``mano``) of the handuq
    checkpoint ``path``, without building the model."""
    return dict(read_handuq_checkpoint(path)["handuq"]["model"])


def _fit_state_dict(
    model: HandPoseModel,
    checkpoint: Mapping[str, Any],
    path: str | PathLike[str],
    allow_missing: bool,
) -> list[str]:
    """Load the ``model.*`` tensors of a read ``checkpoint`` into ``model`` (hand layer
    excluded); returns the model's keys the checkpoint lacks, sorted.

    Raises:
        InputError: naming ``path``: no model tensors, keys the model lacks, other shapes,
            (unless ``allow_missing``) keys the checkpoint lacks, or NaN or infinite values.
    """
    saved = checkpoint.get("state_dict")
    state = {
        key[len(MODEL_PREFIX) :]: value
        for key, value in (saved.items() if isinstance(saved, Mapping) else ())
        if key.startswith(MODEL_PREFIX) and not key.startswith(MODEL_PREFIX + HAND_LAYER_PREFIX)
    }
    if not state:
        raise InputError(path, "holds no model weights")
    expected = model_state_dict(model)
    missing = sorted(expected.keys() - state.keys())
    unexpected = sorted(state.keys() - expected.keys())
    mismatched = [
        f"{key} {list(state[key].shape)} vs {list(expected[key].shape)}"
        for key in sorted(expected.keys() & state.keys())
        if state[key].shape != expected[key].shape
    ]
    problems = [
        f"{len(keys)} {what}: {abbreviate_keys(keys)}"
        for what, keys in (
            ("missing", [] if allow_missing else missing),
            ("unexpected", unexpected),
            ("shape-mismatched", mismatched),
        )
        if keys
    ]
    if problems:
        entry = checkpoint.get("handuq")
        spec = entry.get("model") if isinstance(entry, Mapping) else None
        saved = spec.get("preset") if isinstance(spec, Mapping) else None
        if isinstance(saved, str) and saved != model.preset:
            problems.append(f"it holds a {saved} model (model.preset={saved})")
        raise InputError(
            path,
            f"tensors do not fit a {model.preset}/{model.head_kind} model: " + "; ".join(problems),
        )
    damaged = [
        f"{key} ({int(tensor.numel() - torch.isfinite(tensor).sum())} of {tensor.numel()})"
        for key, tensor in sorted(state.items())
        if tensor.is_floating_point() and not bool(torch.isfinite(tensor).all())
    ]
    if damaged:
        raise InputError(
            path,
            f"{len(damaged)} tensors hold NaN or infinite values: {abbreviate_keys(damaged)}; "
            "a damaged checkpoint",
        )
    model.load_state_dict(state, strict=False)
    return missing


def load_model(
    path: str | PathLike[str],
    map_location: str | torch.device = "cpu",
    hand_layer: object | str | PathLike[str] | None = None,
) -> HandPoseModel:
    """Rebuild the :class:`HandPoseModel` saved in the handuq checkpoint ``path``.

    Args:
        path: a handuq checkpoint (:func:`save_model_checkpoint`, a training run's ``.ckpt``
            or :func:`~handuq.models.hamer_import.import_checkpoint`'s output).
        map_location: device for the tensors.
        hand_layer: overrides the MANO file recorded in the checkpoint.

    Raises:
        InputError: not a handuq checkpoint, another ``format_version``, or tensors that do
            not fit the recorded model; the message names the file.
    """
    checkpoint = read_handuq_checkpoint(path, map_location)
    spec = checkpoint["handuq"]["model"]
    try:
        model = build_model(
            spec["preset"],
            head=spec["head"],
            hand_layer=spec["mano"] if hand_layer is None else hand_layer,
        )
    except (KeyError, ValueError) as error:
        raise InputError(path, f"invalid model entry {dict(spec)!r}: {error}") from None
    _fit_state_dict(model, checkpoint, path, allow_missing=False)
    return model.to(map_location)


def init_from_checkpoint(model: HandPoseModel, path: str | PathLike[str]) -> list[str]:
    """Load the ``model.*`` weights of the handuq checkpoint ``path`` into ``model``; returns
    the keys it lacks, which keep their fresh initialisation (e.g. the uncertainty head when
    starting from plain HaMeR).

    Raises:
        InputError: not a handuq checkpoint, no model weights, or keys the model lacks or of
            other shapes; the message names the file.
    """
    return _fit_state_dict(model, read_handuq_checkpoint(path), path, allow_missing=True)
