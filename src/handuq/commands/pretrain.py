"""``handuq pretrain``: pre-train a CPU model on hands rendered on the fly, with a learning curve.

Examples::

    handuq pretrain --out runs/pretrain                    # the shipped backbone's recipe
    handuq pretrain --out runs/pretrain --resume           # continue after an interruption
    handuq pretrain --out runs/p2 --set data.train.0.scene=freihand --max-steps 20000
    handuq pretrain --out runs/pretrain --export weights.ckpt   # weights + manifest, no training

The run is :func:`handuq.training.run.train` of the ``pretrain`` training preset
(``handuq.training.config``) updated by ``--config`` and ``--set``; it writes the usual run
folder plus ``curve.csv`` and ``curve.png`` (held-out PA-MPJPE and root-relative MPJPE beside
the constants). ``--resume`` continues from ``OUT/checkpoints/last.ckpt`` with
``OUT/config.yaml`` (a config that differs in anything but ``trainer.max_steps`` and
``trainer.progress_bar`` is refused). A stop signal (SIGINT, SIGTERM, SIGHUP) saves
``last.ckpt`` at the current step and exits ``128 + signum``, printing the step and the
``--resume`` command. ``--export FILE.ckpt`` trains nothing: it writes the
run's latest checkpoint (or ``--checkpoint``) as a weights-only checkpoint with its manifest
``FILE.json`` (sha256, the command, seed, steps, hours, held-out metrics, and the stages
behind the weights when the run started from ``model.init_checkpoint``; see
:mod:`handuq.weights`). See ``benchmarks/RESULTS_pretrain.md``.
"""

from __future__ import annotations

import argparse
from pathlib import Path

from handuq.commands.arguments import add_flag

HELP = "pre-train a CPU model on hands rendered on the fly, with a learning curve"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--out", type=Path, required=True, help="the run folder")
    parser.add_argument("--config", type=Path, help="run config YAML over the pretrain preset")
    parser.add_argument(
        "--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE",
        help="override one config key, e.g. data.train.0.scene=freihand (repeatable)",
    )  # fmt: skip
    parser.add_argument("--max-steps", type=int, help="total optimiser steps")
    add_flag(parser, "--resume", "continue from OUT/checkpoints/last.ckpt with OUT/config.yaml")
    parser.add_argument(
        "--export",
        type=Path,
        metavar="FILE.ckpt",
        help="write the run's checkpoint as shippable weights + manifest",
    )
    parser.add_argument(
        "--checkpoint", type=Path, help="with --export: this checkpoint instead of OUT's latest"
    )
    parser.add_argument(
        "--threads", type=int, default=1,
        help="torch threads of the training process (the loader workers render; default 1)",
    )  # fmt: skip


def run(args: argparse.Namespace) -> int:
    from handuq.commands.train import run_resumable
    from handuq.errors import InputError

    if args.threads < 1:
        raise InputError(None, f"--threads must be at least 1, got {args.threads}")
    if args.export is not None:
        _set_threads(args.threads)
        return _export(args)
    overrides = list(args.overrides)
    if args.max_steps is not None:
        overrides.append(f"trainer.max_steps={args.max_steps}")

    def fit(*fit_args, **fit_kwargs) -> Path:
        """:func:`handuq.training.pretrain.pretrain`, imported once the config is checked."""
        from handuq.training.pretrain import pretrain

        _set_threads(args.threads)
        return pretrain(*fit_args, **fit_kwargs)

    return run_resumable("pretrain", args, overrides, fit, default_preset="pretrain")


def _set_threads(threads: int) -> None:
    import torch

    torch.set_num_threads(threads)


def _export(args: argparse.Namespace) -> int:
    import json

    from handuq.training.pretrain import export_pretrained
    from handuq.training.run import resume_checkpoint

    manifest = export_pretrained(args.checkpoint or resume_checkpoint(args.out), args.export)
    print(json.dumps({k: manifest[k] for k in ("name", "sha256", "steps", "heldout")}, indent=2))
    return 0
