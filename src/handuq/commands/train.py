"""``handuq train``: train a model with Lightning from one YAML run config plus overrides.

Examples::

    handuq synth --out data/synth ...            # a synthetic FreiHAND-layout set
    handuq train --preset tiny --set data.train.0.root=data/synth --out runs/tiny
    handuq train --config run.yaml --set optim.lr=1e-5 --out runs/a
    handuq train --out runs/a --resume           # continue from runs/a/checkpoints/last.ckpt
    handuq train --config paper.yaml --devices 8 --strategy ddp --out runs/paper

The flags ``--devices``, ``--num-nodes``, ``--strategy``, ``--precision`` and ``--accelerator``
are shorthands for ``--set trainer.<name>=VALUE``. See ``docs/training.md``.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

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
    parser.add_argument(
        "--resume",
        action="store_true",
        help="continue from OUT/checkpoints/last.ckpt (config from OUT/config.yaml unless given)",
    )
    parser.add_argument("--devices", type=int, help="devices per node")
    parser.add_argument("--num-nodes", type=int, help="number of nodes")
    parser.add_argument("--strategy", help="Lightning strategy, e.g. ddp")
    parser.add_argument("--precision", help="e.g. bf16-mixed, 32-true (default: auto)")
    parser.add_argument("--accelerator", help="cpu, gpu or auto")
    parser.add_argument("--max-steps", type=int, help="total optimiser steps")


def run(args: argparse.Namespace) -> int:
    from lightning.pytorch.utilities.exceptions import SIGTERMException

    from handuq.models.checkpoint import read_checkpoint
    from handuq.training.callbacks import LAST_CHECKPOINT
    from handuq.training.config import load_config
    from handuq.training.run import CONFIG_FILE, checkpoint_folder, train

    config_path = args.config
    if config_path is None and args.resume and (args.out / CONFIG_FILE).is_file():
        config_path = args.out / CONFIG_FILE
    overrides = list(args.overrides)
    for name in _TRAINER_FLAGS:
        value = getattr(args, name)
        if value is not None:
            overrides.append(f"trainer.{name}={value}")
    config = load_config(config_path, overrides, preset=args.preset)
    try:
        last = train(config, args.out, resume=args.resume)
    except SIGTERMException:
        last = checkpoint_folder(args.out) / LAST_CHECKPOINT
        step = read_checkpoint(last)["global_step"]
        print(
            f"handuq train: stopped by SIGTERM at step {step}; checkpoint {last}; "
            "continue with --resume",
            file=sys.stderr,
        )
        return 0
    print(last)
    return 0
