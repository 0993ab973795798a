"""A head's training step side by side: forward and backward of the head and its exact NLL for
32 hands (the pose model's output taken as given), the MANO tangent head in its two regimes
(every hand linear, every hand drawn through MANO) against Diagonal and the kinematic tree::

    .venv/bin/python benchmarks/bench_mano_tangent_step.py --repeats 9

Prints the median time of each and its ratio to Diagonal's.
"""

from __future__ import annotations

import argparse
import math
import statistics
import time

import torch

from handuq.hand import build_hand_layer
from handuq.hand.tangent import HandPose, so3_exp
from handuq.uncertainty.heads import make_head
from handuq.uncertainty.heads.mano_tangent import LINEAR_MAX_STD_RAD
from handuq.uncertainty.losses import UncertaintyLoss


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=9)
    parser.add_argument("--batch", type=int, default=32)
    parser.add_argument("--features", type=int, default=1024)
    args = parser.parse_args()
    torch.set_num_threads(1)
    gen = torch.Generator().manual_seed(0)
    b = args.batch
    pose = HandPose(
        build_hand_layer(None),
        so3_exp(0.3 * torch.randn(b, 1, 3, generator=gen)),
        so3_exp(0.3 * torch.randn(b, 15, 3, generator=gen)),
        0.5 * torch.randn(b, 10, generator=gen),
    )
    features = torch.randn(b, args.features, generator=gen)
    mean = pose.posed().joints_m
    target = mean + 0.005 * torch.randn(mean.shape, generator=gen)
    loss = UncertaintyLoss(nll="exact")
    cases = [
        ("diagonal", None),
        ("kinematic_tree", None),
        ("mano_tangent, linear", 0.5 * LINEAR_MAX_STD_RAD),
        ("mano_tangent, drawn", 2.0 * LINEAR_MAX_STD_RAD),
    ]
    medians = {}
    for label, rotation_std in cases:
        head = make_head(label.split(",")[0], args.features, regress_mean=False)
        if rotation_std is not None:
            with torch.no_grad():
                head.rotation_log_std.bias.fill_(math.log(rotation_std))
        times = []
        for _ in range(args.repeats):
            start = time.perf_counter()
            _, dist = head(features, mean, pose)
            loss(dist, target)["loss"].backward()
            times.append(time.perf_counter() - start)
        medians[label] = statistics.median(times)
    for label, seconds in medians.items():
        ratio = seconds / medians["diagonal"]
        print(f"| {label} | {1000 * seconds:.1f} ms | {ratio:.1f}x |")


if __name__ == "__main__":
    main()
