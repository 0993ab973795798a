"""``handuq train``: train a model with Lightning from one YAML run config plus overrides.

Examples::

    handuq synth --out data/synth ...            # a synthetic FreiHAND-layout set
    handuq train --preset tiny --set data.train.0.root=data/synth --out runs/tiny
    handuq train --config run.yaml --set optim.lr=1e-5 --out runs/a
    handuq train --out runs/a --resume           # continue from runs/a/checkpoints/last.ckpt
    handuq train --config paper.yaml --devices 8 --strategy ddp --out runs/paper

The flags ``--devices``, ``--num-nodes``, ``--strategy``, ``--precision`` and ``--accelerator``
are shorthands for ``--set trainer.<name>=VALUE``. ``--resume`` refuses a config that differs
from ``OUT/config.yaml`` in anything but ``trainer.max_steps`` and ``trainer.progress_bar``.

Exit codes: 0 trained; 2 a bad config or input, a non-finite loss or weights (the run folder
keeps only finite checkpoints); 129, 130 or 143 stopped by SIGHUP, SIGINT (Ctrl-C) or SIGTERM
after saving ``last.ckpt`` at the current step (the line printed says the step and the
``--resume`` command). See ``docs/training.md``.
"""

from __future__ import annotations

import argparse
import signal
from collections.abc import Callable
from pathlib import Path

from handuq.commands.arguments import add_flag

HELP = "train a model with Lightning"

_TRAINER_FLAGS = ("devices", "num_nodes", "strategy", "precision", "accelerator", "max_steps")


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--config", type=Path, help="run config YAML (any subset of the keys)")
    parser.add_argument("--preset", help="base preset: tiny, small or paper (default: tiny)")
    parser.add_argument(
        "--set",
        dest="overrides",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="override one config key, e.g. optim.lr=1e-5 (repeatable)",
    )
    parser.add_argument("--out", type=Path, required=True, help="the run folder")
    add_flag(
        parser,
        "--resume",
        "continue from OUT/checkpoints/last.ckpt with OUT/config.yaml (--config/--set may "
        "change only trainer.max_steps and trainer.progress_bar)",
    )
    parser.add_argument("--devices", type=int, help="devices per node")
    parser.add_argument("--num-nodes", type=int, help="number of nodes")
    parser.add_argument("--strategy", help="Lightning strategy, e.g. ddp")
    parser.add_argument("--precision", help="e.g. bf16-mixed, 32-true (default: auto)")
    parser.add_argument("--accelerator", help="cpu, gpu or auto")
    parser.add_argument("--max-steps", type=int, help="total optimiser steps")


def run(args: argparse.Namespace) -> int:
    overrides = list(args.overrides)
    for name in _TRAINER_FLAGS:
        value = getattr(args, name)
        if value is not None:
            overrides.append(f"trainer.{name}={value}")
    return run_resumable("train", args, overrides, _train)


def _train(*args, **kwargs) -> Path:
    """:func:`handuq.training.run.train`, imported once the config has been checked."""
    from handuq.training.run import train

    return train(*args, **kwargs)


def run_resumable(
    command: str,
    args: argparse.Namespace,
    overrides: list[str],
    fit: Callable[..., Path],
    default_preset: str | None = None,
) -> int:
    """Resolve the run config and call ``fit(config, args.out, resume=args.resume)``.

    The config: ``--config``, else the run's own ``config.yaml`` on ``--resume``, else the
    preset (``--preset`` where the command has it, else ``default_preset``), updated by
    ``overrides``. A stop signal (SIGINT, SIGTERM, SIGHUP; :mod:`handuq.signals`) ends the run
    after the current step: the checkpoint is saved, one line says how to resume, and the
    exit code is ``128 + signum`` (130 for Ctrl-C, 143 for SIGTERM).
    """
    from handuq import signals
    from handuq.training.config import CONFIG_FILE, load_config

    config_path = args.config
    if config_path is None and args.resume and (args.out / CONFIG_FILE).is_file():
        config_path = args.out / CONFIG_FILE
    preset = getattr(args, "preset", None)
    if preset is None and config_path is None:
        preset = default_preset
    config = load_config(config_path, overrides, preset=preset)  # refused before Lightning loads
    from lightning.pytorch.utilities.exceptions import SIGTERMException

    from handuq.training.run import stop_report

    try:
        last = fit(config, args.out, resume=args.resume)
    except SIGTERMException:  # Lightning's stop after a step, whichever signal it was
        signum = signals.received() or signal.SIGTERM
        return signals.report(f"handuq {command}", signum, stop_report(command, args.out))
    print(last)
    return 0
