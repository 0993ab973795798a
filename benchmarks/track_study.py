"""Hands in video, side by side: every fusion method on the same held-out synthetic videos
(``handuq.demo.video``), and the motion models fitted for the shipped tracking checkpoint.

    make demo   # the demo's Diagonal checkpoint: runs/demo/checkpoints/diagonal.ckpt
    .venv/bin/python benchmarks/track_study.py --out benchmarks/results/track_study

Writes ``OUT/data`` (``handuq synth --sequences``), ``OUT/METHOD/*.jsonl`` (the fused tracks),
``OUT/study.json`` (every pooled metric, the settings and the motion models) and
``OUT/track_motion.json`` (the kinematic tree's fitted motion models, offline and causal, for
``benchmarks/ship_tracking_checkpoint.py --motion``), and prints the table of
``benchmarks/RESULTS_tracking.md``.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import time
from pathlib import Path

from handuq.data.sequences import SequenceConfig, generate_sequences
from handuq.demo.video import METHODS, study, track_split
from handuq.fileio import write_json
from handuq.inference.detect import HandDetector
from handuq.inference.images import Predictor

CHECKPOINTS = {"tree": "handuq-wide-synth-tree", "diagonal": "runs/demo/checkpoints/diagonal.ckpt"}


def _cell(block: dict | None, *keys: str) -> str:
    value = block
    for key in keys:
        value = None if value is None else value.get(key)
    return "-" if value is None else f"{value:.3f}" if value < 10 else f"{value:.2f}"


def table(metrics: dict[str, dict]) -> str:
    rows = ["| method | RR-MPJPE (mm) | corrupted | clean | PA-MPJPE | accel err (mm/f^2) | "
            "jitter | bone-length spread (mm) | cov@95 joints | cov@95 bones | ID switches | "
            "side flips |", "|" + "---|" * 12]  # fmt: skip
    for method, pooled in metrics.items():
        out = pooled["fused"] or pooled["raw"]
        rel = out["coverage"]["wrist_relative"]
        rows.append("| " + " | ".join([
            method, _cell(out, "rr_mpjpe_mm", "all"), _cell(out, "rr_mpjpe_mm", "corrupted"),
            _cell(out, "rr_mpjpe_mm", "clean"), _cell(out, "pa_mpjpe_mm", "all"),
            _cell(out, "accel_error_mm"), _cell(out, "jitter_mm"),
            _cell(out, "bone_length_spread_mm"), _cell(rel, "joint_pooled"),
            _cell(rel, "bone_pooled"), str(pooled["identity"]["id_switches"]),
            str(pooled["identity"]["side_flips"]),
        ]) + " |")  # fmt: skip
    return "\n".join(rows)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, required=True)
    parser.add_argument("--train", type=int, default=40)
    parser.add_argument("--val", type=int, default=10)
    parser.add_argument("--eval", type=int, default=16)
    parser.add_argument("--frames", type=int, default=150)
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()
    data = args.out / "data"
    started = time.time()
    if not (data / "sequences.json").is_file():
        generate_sequences(data, args.train, args.val, args.eval, frames=args.frames,
                           seed=args.seed, config=SequenceConfig(), workers=2)  # fmt: skip
    print(f"data: {time.time() - started:.0f} s", flush=True)
    detector = HandDetector(max_hands=2)
    tracked = {}
    for name, checkpoint in CHECKPOINTS.items():
        predictor = Predictor.from_checkpoint(checkpoint)
        tracked[name] = {split: track_split(predictor, detector, data, split)
                         for split in ("validation", "evaluation")}  # fmt: skip
        print(f"tracked with {name}: {time.time() - started:.0f} s", flush=True)
    result = study(
        data,
        tracked,
        args.out,
        methods=tuple(METHODS),
        workers=2,
        progress=lambda m: print(f"{m}: {time.time() - started:.0f} s", flush=True),
    )
    summary = {
        "command": "benchmarks/track_study.py --out OUT " + " ".join(
            f"--{k} {v}" for k, v in vars(args).items() if k != "out"),
        "machine": f"{platform.machine()} {platform.platform()}, {os.cpu_count()} cores",
        "wall_s": round(time.time() - started, 1),
        "metrics": result.metrics,
        "settings": result.settings,
        "motions": {m: motion.to_dict() for m, motion in result.motions.items()},
    }  # fmt: skip
    write_json(args.out / "study.json", summary)
    motion = {
        "motion": {mode: result.motions[f"kalman_full_{mode}"].to_dict()
                   for mode in ("offline", "causal")},
        "command": summary["command"],
        "fitted_on": {"training": args.train, "validation": args.val, "frames": args.frames,
                      "seed": args.seed, "checkpoint": CHECKPOINTS["tree"]},
    }  # fmt: skip
    write_json(args.out / "track_motion.json", motion)
    print(table(result.metrics))
    print(json.dumps(result.settings))


if __name__ == "__main__":
    main()
