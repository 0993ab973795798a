"""Ship the demo's kinematic-tree checkpoint as ``handuq-wide-synth-tree`` (weights only, with a
manifest), the default checkpoint of ``handuq track`` and ``handuq predict``.

    make demo   # writes runs/demo/checkpoints/kinematic_tree.ckpt
    .venv/bin/python benchmarks/ship_tracking_checkpoint.py --demo runs/demo \
        --motion benchmarks/results/track_motion.json

The manifest records the demo's command and settings, the checkpoint's held-out metrics from the
demo's ``eval/kinematic_tree/metrics.json``, and the tracker's motion models (``motion``:
fitted by ``benchmarks/track_study.py``, its command in ``motion_fit``).
"""

from __future__ import annotations

import argparse
from pathlib import Path

import torch

from handuq.fileio import read_json, sha256_file, write_json
from handuq.inference.tracker import DEFAULT_CHECKPOINT, TrackMotion
from handuq.models import load_model, save_model_checkpoint
from handuq.training.pretrain import heldout_metrics
from handuq.weights import SHIPPED_DIR

HELD_OUT_KEYS = ("n_samples", "mpjpe_mm", "pa_mpjpe_mm", "ausc", "ause", "pearson")
RENDERED = {"hands": 200, "seed": 20261217, "scene": "front-occluded", "image_px": 128}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--demo", type=Path, default=Path("runs/demo"))
    parser.add_argument("--motion", type=Path, required=True)
    args = parser.parse_args()
    checkpoint = args.demo / "checkpoints" / "kinematic_tree.ckpt"
    out = SHIPPED_DIR / f"{DEFAULT_CHECKPOINT}.ckpt"
    model = load_model(checkpoint).eval()
    settings = read_json(args.demo / "demo_settings.json")
    save_model_checkpoint(model, out, config=None)
    metrics = read_json(args.demo / "eval" / "kinematic_tree" / "metrics.json")
    with torch.no_grad():
        rendered = heldout_metrics(
            model, RENDERED["hands"], seed=RENDERED["seed"], scene=RENDERED["scene"],
            image_px=RENDERED["image_px"],
        )  # fmt: skip
    motion_file = read_json(args.motion)
    for fit in motion_file["motion"].values():
        TrackMotion.from_dict(fit)  # checked before it is shipped
    manifest = {
        "name": DEFAULT_CHECKPOINT,
        "file": out.name,
        "sha256": sha256_file(out),
        "bytes": out.stat().st_size,
        "command": "make demo",
        "checkpoint": "runs/demo/checkpoints/kinematic_tree.ckpt",
        "model": {"preset": model.preset, "head": "kinematic_tree"},
        "backbone": settings["preset"]["backbone"],
        "demo_settings": settings,
        "trained_on": "synthetic hands only (handuq synth, scene front-occluded)",
        "heldout": {key: metrics[key] for key in HELD_OUT_KEYS if key in metrics}
        | {"coverage": metrics.get("coverage"), "nll": metrics.get("nll")},
        "heldout_rendered": rendered,
        "motion": motion_file["motion"],
        "motion_fit": {k: v for k, v in motion_file.items() if k != "motion"},
    }
    write_json(out.with_suffix(".json"), manifest, pretty=True)
    print(f"wrote {out} ({manifest['bytes']:,} bytes) and its manifest")


if __name__ == "__main__":
    main()
