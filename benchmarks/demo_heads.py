"""How the quick demo's uncertainty heads learn in its short fine-tune: side by side settings.

Run from the repository root (it renders the quick preset's data and the shipped backbone's
features into OUT once, then fine-tunes one head per setting on them, as ``make demo`` does)::

    .venv/bin/python benchmarks/demo_heads.py --out runs/demo_heads \
        --setting fresh:1 --setting pose_decoder:1 --setting fresh:10 --setting pose_decoder:10

OUT's data and features belong to one backbone (``--backbone``, default the shipped one), one
training-set size (``--n-train``, default the preset's 6,000) and one scene (``--scene``, a
name of :data:`handuq.data.scenes.SCENES`, default the preset's ``front-occluded``, with
its ``clean_fraction`` and ``occluder_scale`` replaced by ``--clean-fraction`` and
``--occluder-scale`` when given) and one seed (``--seed``, the data's and the fine-tunes',
default the demo's 0): use a new OUT for another.
A setting is ``UNCERTAINTY_INIT:HEAD_LR_SCALE[:STEPS]`` (``model.uncertainty_init``,
``optim.head_lr_scale``, the steps; default the preset's). Everything else is the quick
preset's (its learning rate, batch, data sizes); ``--unfreeze`` trains the backbone as well,
on the images. Prints one Markdown row per setting: the head's PA-MPJPE (on all held-out hands,
then on the clean and on the corrupted images), Pearson's rho pooled and within joints, NLL,
AUSC and AUSE on the held-out hands, and the fine-tune's wall seconds.
Settings already run in OUT are read back, not rerun (their seconds then read 0).
"""

from __future__ import annotations

import argparse
import time
from dataclasses import asdict, replace
from pathlib import Path

import torch

from handuq.data.scenes import SCENES
from handuq.demo.layout import DemoLayout, load_predictions
from handuq.demo.presets import SHIPPED_BACKBONE, VARIANTS, get_demo_preset
from handuq.demo.run import (
    ensure_data,
    evaluate_stage,
    features_stage,
    train_stage,
    variant_config,
)
from handuq.evaluation.uncertainty import joint_errors_mm
from handuq.fileio import read_json
from handuq.training.module import NonFiniteLossError

COLUMNS = (
    ("pa_mpjpe_mm", "PA-MPJPE (mm)", 2), ("pearson", "rho", 3),
    ("pearson_within_joint", "rho within joints", 3), ("nll", "NLL", 1), ("ausc", "AUSC", 0),
    ("ause", "AUSE", 0),
)  # fmt: skip


def clean_and_corrupted_pa_mpjpe_mm(layout: DemoLayout, name: str) -> list[str]:
    """Mean PA-MPJPE (mm) of ``name``'s held-out predictions on the images without corruption
    (severity 0) and on the others, as table cells (``-`` for an empty group)."""
    arrays = load_predictions(layout, name)
    pa_mm = joint_errors_mm(arrays["gt_joints_m"], arrays["joints_m"], "procrustes").mean(1)
    clean = arrays["extra_severity"] == 0
    return [f"{pa_mm[g].mean():.2f}" if g.any() else "-" for g in (clean, ~clean)]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, required=True, help="a folder for data and runs")
    parser.add_argument("--setting", action="append", required=True,
                        help="UNCERTAINTY_INIT:HEAD_LR_SCALE[:STEPS] (repeatable)")  # fmt: skip
    parser.add_argument("--head", default="diagonal", help="the variant to fine-tune")
    parser.add_argument(
        "--backbone", default=SHIPPED_BACKBONE, help="the checkpoint to fine-tune from"
    )
    parser.add_argument(
        "--n-train", type=int, default=None, help="training hands (default the preset's)"
    )
    parser.add_argument(
        "--unfreeze", action="store_true",
        help="fine-tune the backbone too, on the un-augmented images (the quick preset keeps "
        "it frozen and trains on its cached features of the same crops)",
    )  # fmt: skip
    parser.add_argument(
        "--scene", choices=sorted(SCENES), default=None,
        help="the data's scene (default the preset's)",
    )  # fmt: skip
    parser.add_argument("--clean-fraction", type=float, default=None,
                        help="the scene's share of clean images")  # fmt: skip
    parser.add_argument("--occluder-scale", type=float, default=None,
                        help="the scene's multiple of the occluders' radii")  # fmt: skip
    parser.add_argument(
        "--seed", type=int, default=0, help="the data's and the fine-tune's seed (the demo's)"
    )
    parser.add_argument("--threads", type=int, default=1, help="torch threads")
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    base = replace(
        get_demo_preset("quick"), uncertainty_init="fresh", head_lr_scale=1.0,
        backbone=args.backbone,
    )  # fmt: skip
    if args.n_train is not None:
        base = replace(base, n_train=args.n_train)
    scene = SCENES[args.scene] if args.scene is not None else base.scene
    for field_name in ("clean_fraction", "occluder_scale"):
        if getattr(args, field_name) is not None:
            scene = replace(scene, **{field_name: getattr(args, field_name)})
    base = replace(base, scene=scene)
    layout = DemoLayout(args.out)
    args.out.mkdir(parents=True, exist_ok=True)
    data_root = ensure_data(layout.data, base, args.seed, None, False)
    drawn = read_json(data_root / "training_synth.json")["scene"]
    if drawn != asdict(scene):
        parser.error(f"{args.out} holds data of another scene ({drawn}); use a new --out")
    features = features_stage(base, data_root, layout.features)
    variant = next(v for v in VARIANTS if v.name == args.head)
    print(
        f"| {args.head}: uncertainty decoder start | head lr scale | steps | "
        + " | ".join(label for _, label, _ in COLUMNS[:1])
        + " | PA-MPJPE clean (mm) | PA-MPJPE corrupted (mm) | "
        + " | ".join(label for _, label, _ in COLUMNS[1:]) + " | seconds |"
    )  # fmt: skip
    print("|---" * (len(COLUMNS) + 6) + "|")
    for setting in args.setting:
        start, scale, *rest = setting.split(":")
        steps = int(rest[0]) if rest else base.finetune_steps
        preset = replace(
            base, uncertainty_init=start, head_lr_scale=float(scale), finetune_steps=steps,
            freeze_backbone=not args.unfreeze,
        )  # fmt: skip
        name = f"{args.head}-{start}-{float(scale):g}-{preset.finetune_steps}"
        if args.unfreeze:
            name += "-unfrozen"
            config = variant_config(variant, preset, data_root, None, args.seed, None, False)
            config.data.augment = False
        else:
            config = variant_config(variant, preset, data_root, features, args.seed, None, False)
        began = time.perf_counter()
        try:
            train_stage(config, layout.run_dir(name), layout.checkpoint(name))
        except NonFiniteLossError as error:
            print(f"| {start} | {float(scale):g} | {steps} | {str(error).split(' (')[0]} |")
            continue
        metrics = evaluate_stage(layout, name, preset, args.seed, False)
        cells = [f"{float(metrics[key]):.{digits}f}" for key, _, digits in COLUMNS]
        cells[1:1] = clean_and_corrupted_pa_mpjpe_mm(layout, name)
        print(f"| {start} | {float(scale):g} | {preset.finetune_steps} | " + " | ".join(cells)
              + f" | {time.perf_counter() - began:.0f} |", flush=True)  # fmt: skip


if __name__ == "__main__":
    main()
