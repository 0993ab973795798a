"""What the Jacobian of MANO's joints in its tangent space costs: the closed form
(``handuq.hand.tangent.joint_jacobian``) against forward-mode autodiff through MANO
(``tangent_jacobians``, joints and vertices) and one MANO forward, side by side, float32,
one thread.

    .venv/bin/python benchmarks/bench_tangent.py --batch 32
"""

from __future__ import annotations

import argparse
import time
from collections.abc import Callable

import numpy as np
import torch
from scipy.spatial.transform import Rotation

from handuq.hand import HandLayer
from handuq.hand.tangent import joint_jacobian, tangent_jacobians


def _ms(call: Callable[[], object], repeats: int) -> float:
    call()  # warm-up
    started = time.perf_counter()
    for _ in range(repeats):
        call()
    return (time.perf_counter() - started) / repeats * 1000


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--batch", type=int, default=32)
    parser.add_argument("--repeats", type=int, default=20)
    args = parser.parse_args()
    torch.set_num_threads(1)
    layer = HandLayer()
    rotvecs = np.random.default_rng(0).normal(0.0, 0.3, (args.batch * 16, 3))
    rotations = torch.from_numpy(Rotation.from_rotvec(rotvecs).as_matrix()).float()
    rotations = rotations.reshape(args.batch, 16, 3, 3)
    orient, pose = rotations[:, :1], rotations[:, 1:]
    betas = torch.zeros(args.batch, 10)
    with torch.no_grad():
        forward = _ms(lambda: layer(orient, pose, betas), args.repeats)
        closed = _ms(lambda: joint_jacobian(layer, orient, pose, betas), args.repeats)
        autodiff = _ms(lambda: tangent_jacobians(layer, orient, pose, betas), 3)
    print(f"batch {args.batch}, float32, 1 thread, torch {torch.__version__}\n")
    print("| what | ms per batch | x one MANO forward |")
    print("|---|---|---|")
    rows = (
        ("one MANO forward", forward),
        ("joint_jacobian (closed form, joints)", closed),
        ("tangent_jacobians (jacfwd, joints and vertices)", autodiff),
    )
    for name, ms in rows:
        print(f"| {name} | {ms:.2f} | {ms / forward:.1f} |")


if __name__ == "__main__":
    main()
