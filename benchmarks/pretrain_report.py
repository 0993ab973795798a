"""Write ``benchmarks/RESULTS_pretrain.md`` from a pre-training run and the shipped manifest.

Run from the repository root, naming the stages in order (each a run folder or a folder with
its ``curve.csv``; the last one made the shipped weights)::

    .venv/bin/python benchmarks/pretrain_report.py \\
        --stage "stage 1=benchmarks/pretrain_runs/stage1" --stage "stage 2=runs/pretrain-stage2" \\
        --manifest src/handuq/weights/handuq-tiny-synth.json --notes benchmarks/pretrain_notes.md

It copies the last stage's ``curve.png`` to ``images/pretrain_curve.png`` beside ``--out`` (its
name from ``--out``'s: ``RESULTS_X.md`` gets ``X_curve.png``) and writes
each stage's learning curve (every row of its ``curve.csv``), the shipped weights' manifest
(the command, seed, steps, hours and held-out metrics) and the hand-written ``--notes`` (the
stages' commands, what was measured to choose the recipe) into one file.
"""

from __future__ import annotations

import argparse
import json
import shutil
from pathlib import Path

from handuq.fileio import atomic_open
from handuq.training.curve import read_curve


def _curve_table(folder: Path) -> list[str]:
    table = [
        "| step | distinct hands | hours | PA-MPJPE | Procrustes mean | ratio | RR-MPJPE |"
        " mean pose | ratio |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    for r in read_curve(folder / "curve.csv"):
        table.append(
            f"| {int(r['step'])} | {int(r['samples'])} | {r['hours']:.2f} | {r['pa_mpjpe_mm']:.2f}"
            f" | {r['procrustes_mean_pa_mpjpe_mm']:.2f} | {r['pa_ratio']:.3f} |"
            f" {r['mpjpe_mm']:.2f} | {r['mean_pose_mpjpe_mm']:.2f} | {r['mpjpe_ratio']:.3f} |"
        )
    return table


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument(
        "--stage",
        action="append",
        required=True,
        metavar="LABEL=FOLDER",
        help="a stage's label and folder (with curve.csv), in training order",
    )
    parser.add_argument("--manifest", type=Path, required=True)
    parser.add_argument("--notes", type=Path, default=Path("benchmarks/pretrain_notes.md"))
    parser.add_argument("--out", type=Path, default=Path("benchmarks/RESULTS_pretrain.md"))
    args = parser.parse_args()
    manifest = json.loads(args.manifest.read_text())
    stages = [tuple(item.split("=", 1)) for item in args.stage]
    image = args.out.parent / "images" / f"{args.out.stem.removeprefix('RESULTS_')}_curve.png"
    image.parent.mkdir(parents=True, exist_ok=True)
    shutil.copyfile(Path(stages[-1][1]) / "curve.png", image)
    curves: list[str] = []
    for label, folder in stages:
        curves += [f"### {label} (`{folder}`)", "", *_curve_table(Path(folder)), ""]
    held = [
        "| held-out hands (seed {seed}, {hands} hands) | PA-MPJPE | Procrustes mean | ratio |"
        " RR-MPJPE | mean pose | ratio |".format(**manifest["heldout"]),
        "|---|---|---|---|---|---|---|",
    ]
    for key, label in (("heldout", "training views"), ("heldout_freihand_views",
                                                          "FreiHAND-like views")):  # fmt: skip
        m = manifest[key]
        held.append(
            f"| {label} (`{m['scene']}`) | {m['pa_mpjpe_mm']:.2f} |"
            f" {m['procrustes_mean_pa_mpjpe_mm']:.2f} | {m['pa_ratio']:.3f} | {m['mpjpe_mm']:.2f}"
            f" | {m['mean_pose_mpjpe_mm']:.2f} | {m['mpjpe_ratio']:.3f} |"
        )
    chain = manifest.get("stages", [manifest])
    last = chain[-1]
    checkpoint = f", its checkpoint `{last['checkpoint']}`" if "checkpoint" in last else ""
    text = "\n".join(
        [
            f"# Pre-training the shipped backbone (`{manifest['name']}`)",
            "",
            f"The shipped weights: `src/handuq/weights/{manifest['file']}`"
            f" ({manifest['bytes']} bytes, sha256 `{manifest['sha256']}`), step"
            f" {manifest['steps']} of {stages[-1][0]} (batch {manifest['batch_size']}, seed"
            f" {manifest['seed']}, {manifest['wall_hours']} wall-clock hours of that stage on the"
            " 2-core development machine, shared with other jobs); its command:"
            f" `{last['command']}`{checkpoint}. All {len(chain)} stages:"
            f" {manifest.get('total_steps', manifest['steps'])} steps,"
            f" {manifest.get('total_cpu_hours', manifest['cpu_hours'])} CPU-hours (wall hours"
            " times the 2 cores: an upper bound). The stages, and how to"
            " reproduce them, are in the notes below. A run may be interrupted and continued"
            " with `--resume` any number of times:"
            " the sample order, augmentation and random draws are functions of seed and step.",
            "",
            "## Held-out metrics in the manifest",
            "",
            *held,
            "",
            "## Learning curves (500 held-out rendered hands of the training views per stage)",
            "",
            f"![learning curve of {stages[-1][0]}](images/{image.name})",
            "",
            *curves,
            "",
            args.notes.read_text().strip() if args.notes.is_file() else "",
            "",
        ]
    )
    with atomic_open(args.out) as handle:
        handle.write(text)
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
