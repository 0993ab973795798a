"""Write ``benchmarks/RESULTS_pretrain.md`` from a pre-training run and the shipped manifest.

Run from the repository root::

    .venv/bin/python benchmarks/pretrain_report.py --run runs/pretrain \\
        --manifest src/handuq/weights/handuq-tiny-synth.json --notes benchmarks/pretrain_notes.md

It copies the run's ``curve.png`` to ``benchmarks/images/pretrain_curve.png`` and writes the
learning curve (every row of ``curve.csv``), the shipped weights' manifest (the command,
seed, steps, hours and held-out metrics) and the hand-written ``--notes`` (what was measured
to choose the recipe) into one file.
"""

from __future__ import annotations

import argparse
import json
import shutil
from pathlib import Path

from handuq.fileio import atomic_open
from handuq.training.curve import read_curve


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--run", type=Path, required=True)
    parser.add_argument("--manifest", type=Path, required=True)
    parser.add_argument("--notes", type=Path, default=Path("benchmarks/pretrain_notes.md"))
    parser.add_argument("--out", type=Path, default=Path("benchmarks/RESULTS_pretrain.md"))
    args = parser.parse_args()
    manifest = json.loads(args.manifest.read_text())
    rows = read_curve(args.run / "curve.csv")
    image = Path("benchmarks/images/pretrain_curve.png")
    image.parent.mkdir(parents=True, exist_ok=True)
    shutil.copyfile(args.run / "curve.png", image)
    table = [
        "| step | distinct hands | hours | PA-MPJPE | Procrustes mean | ratio | RR-MPJPE |"
        " mean pose | ratio |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        table.append(
            f"| {int(r['step'])} | {int(r['samples'])} | {r['hours']:.2f} | {r['pa_mpjpe_mm']:.2f}"
            f" | {r['procrustes_mean_pa_mpjpe_mm']:.2f} | {r['pa_ratio']:.3f} |"
            f" {r['mpjpe_mm']:.2f} | {r['mean_pose_mpjpe_mm']:.2f} | {r['mpjpe_ratio']:.3f} |"
        )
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
    text = "\n".join(
        [
            "# Pre-training the shipped backbone (`handuq-tiny-synth`)",
            "",
            f"The shipped weights: `src/handuq/weights/{manifest['file']}`"
            f" ({manifest['bytes']} bytes, sha256 `{manifest['sha256']}`), step"
            f" {manifest['steps']} of the run below, {manifest['distinct_hands_seen']} distinct"
            f" rendered hands seen (batch {manifest['batch_size']}, seed {manifest['seed']}),"
            f" {manifest['wall_hours']} wall-clock hours on the 2-core development machine"
            " (shared with other jobs; see the notes).",
            "",
            "Reproduce them: `handuq pretrain --out RUN --max-steps"
            f" {manifest['steps']}` (the `pretrain` preset; the resolved config is in the"
            " manifest), then `handuq pretrain --out RUN --export handuq-tiny-synth.ckpt`. A run"
            " may be interrupted and continued with `--resume` any number of times: the sample"
            " order, augmentation and random draws are functions of seed and step.",
            "",
            "## Held-out metrics in the manifest",
            "",
            *held,
            "",
            "## Learning curve (500 held-out rendered hands of the training views)",
            "",
            "![learning curve](images/pretrain_curve.png)",
            "",
            *table,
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
