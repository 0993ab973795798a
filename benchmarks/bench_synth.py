"""Synthetic data generation speed: images/s at 224 px, end to end, with 1 and 2 workers.

Run from the repository root (about a minute on 2 CPU cores)::

    .venv/bin/python benchmarks/bench_synth.py --out benchmarks/RESULTS_synth.md

Each round calls :func:`handuq.data.synth.generate_dataset` for ``--n`` training images into
a fresh temporary folder (hand model, posing, rendering, corruption, JPEG encoding, the JSON
annotation files and the final rename all included) and divides ``n`` by the wall time; the
best of ``--rounds`` rounds is reported (the least disturbed by other load on a shared
machine), with the load average at the start. A per-stage breakdown (CPU time per image, one
process) shows where the time goes.
"""

from __future__ import annotations

import argparse
import io
import os
import platform
import tempfile
import time
from pathlib import Path

import numpy as np
import torch
from PIL import Image

from handuq.data import corruption, render, synth
from handuq.fileio import atomic_open
from handuq.geometry import project_points
from handuq.hand import HandLayer, procedural_mano


def _cpu_seconds() -> float:
    t = os.times()
    return t.user + t.system + t.children_user + t.children_system


def end_to_end(n: int, workers: int, size: int, rounds: int) -> tuple[list[float], list[float]]:
    """Images/s (wall) and CPU milliseconds per image (all processes) of each round."""
    rates, cpu_ms = [], []
    for r in range(rounds):
        with tempfile.TemporaryDirectory() as tmp:
            start, cpu = time.perf_counter(), _cpu_seconds()
            out = Path(tmp) / "d"
            synth.generate_dataset(out, n_train=n, seed=r, size_px=size, workers=workers)
            rates.append(n / (time.perf_counter() - start))
            cpu_ms.append(1e3 * (_cpu_seconds() - cpu) / n)
    return rates, cpu_ms


def stages(n: int, size: int) -> dict[str, float]:
    """CPU milliseconds per image of each stage, in this process, one thread."""
    torch.set_num_threads(1)
    mano = procedural_mano()
    layer = HandLayer(mano, flat_hand_mean=True)
    rngs = [np.random.default_rng([0, 0, i]) for i in range(n)]
    scenes = [
        synth.sample_parameters(g, mano.hands_components, mano.hands_mean, size) for g in rngs
    ]
    times = dict.fromkeys(
        (
            "pose (batched MANO)",
            "background",
            "rasterise+shade",
            "corruption",
            "visibility",
            "jpeg",
        ),
        0.0,
    )
    t = time.process_time()
    with torch.no_grad():
        out = layer.forward_axis_angle(
            *(
                torch.tensor(np.stack([getattr(s, k) for s in scenes]), dtype=torch.float32)
                for k in ("global_orient", "hand_pose", "betas")
            )
        )
    times["pose (batched MANO)"] = time.process_time() - t
    verts0, joints0 = out.vertices_m.double().numpy(), out.joints_m.double().numpy()
    for k, (g, s) in enumerate(zip(rngs, scenes, strict=True)):
        trans = synth._place(s, verts0[k], size)
        verts, joints = verts0[k] + trans, joints0[k] + trans
        joints_2d = project_points(joints, s.K)
        t0 = time.process_time()
        background = render.procedural_background(g, (size, size))
        t1 = time.process_time()
        image, raster = render.render_mesh(verts, mano.f, s.K, background, s.tone, s.light_dir)
        t2 = time.process_time()
        c = corruption.sample_corruption(g, size)
        image, occ = corruption.apply_corruption(image, c, joints_2d, g)
        t3 = time.process_time()
        tol = corruption.tissue_tolerance(joints, verts)
        corruption.joint_visibility(joints, joints_2d, raster.depth_m, occ, tol)
        t4 = time.process_time()
        Image.fromarray(np.rint(image * 255).astype(np.uint8)).save(
            io.BytesIO(), format="JPEG", quality=92
        )
        t5 = time.process_time()
        for key, dt in zip(
            list(times)[1:], (t1 - t0, t2 - t1, t3 - t2, t4 - t3, t5 - t4), strict=True
        ):
            times[key] += dt
    return {key: 1e3 * value / n for key, value in times.items()}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--n", type=int, default=400)
    parser.add_argument("--size", type=int, default=224)
    parser.add_argument("--rounds", type=int, default=3)
    parser.add_argument("--out", type=Path, default=None)
    args = parser.parse_args()
    load = os.getloadavg()[0]
    breakdown = stages(64, args.size)
    results = {w: end_to_end(args.n, w, args.size, args.rounds) for w in (1, 2)}
    command = f"python benchmarks/bench_synth.py --n {args.n} --size {args.size}"
    command += f" --rounds {args.rounds}" + (f" --out {args.out}" if args.out else "")
    lines = [
        "# Synthetic data: generation speed",
        "",
        f"Command: `{command}`",
        "",
        f"Machine: {platform.processor() or platform.machine()}, {os.cpu_count()} CPU cores; "
        f"Python {platform.python_version()}, numpy {np.__version__}, torch {torch.__version__}; "
        f"load average {load:.1f} at the start (shared machine: other jobs slow the numbers down).",
        "",
        f"End to end: `generate_dataset(n_train={args.n}, size_px={args.size})` (hand model,",
        "posing, rendering, corruption, JPEG, JSON files, rename). images/s = n / wall time, best",
        "and median of the rounds; CPU = user + system time of all processes per image (median);",
        "idle estimate = workers / CPU time, the rate if the cores were not shared.",
        "",
        "| workers | best images/s | median images/s | CPU ms/image | idle estimate images/s |",
        "|---:|---:|---:|---:|---:|",
    ]
    for w, (rates, cpu_ms) in results.items():
        cpu = float(np.median(cpu_ms))
        lines.append(
            f"| {w} | {max(rates):.1f} | {np.median(rates):.1f} | {cpu:.1f} | {1e3 * w / cpu:.0f} |"
        )
    lines += [
        "",
        f"Per-stage CPU time per image at {args.size} px (one process, 64 images):",
        "",
        "| stage | ms/image |",
        "|---|---:|",
    ]
    lines += [f"| {k} | {v:.2f} |" for k, v in breakdown.items()]
    lines.append(f"| total | {sum(breakdown.values()):.2f} |")
    text = "\n".join(lines) + "\n"
    print(text)
    if args.out is not None:
        with atomic_open(args.out) as handle:
            handle.write(text)


if __name__ == "__main__":
    main()
