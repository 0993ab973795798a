"""What a pre-training step costs: rendering hands on demand, and the model's step.

Run from the repository root (about 2 minutes)::

    .venv/bin/python benchmarks/bench_pretrain.py --rounds 3

Measured side by side in one process, each figure the median over ``--rounds`` rounds
(CPU time of this process, one torch thread):

* rendering: :class:`handuq.data.rendered.RenderedHands` items read one by one (``ds[i]``)
  against the same items read as one batch (``ds.__getitems__``, what the loader calls:
  the hand model posed once per batch), ms per hand;
* the model: one AdamW step (forward, MANO, backward) of the deterministic ``tiny`` (ViT),
  ``tiny-cnn`` (ConvNet) and ``wide-cnn`` (the ConvNet at twice the widths) presets on a
  batch of 32 crops of 128 px, ms per step.
"""

from __future__ import annotations

import argparse
import os
import platform
import statistics
import time

import torch

from handuq.data.rendered import RenderedHands
from handuq.models import build_model


def _cpu(function) -> float:  # noqa: ANN001 - a callable
    start = time.process_time()
    function()
    return time.process_time() - start


def render_ms(batch: int, rounds: int) -> tuple[float, float]:
    hands = RenderedHands(10_000, scene="front", train=True)
    hands.__getitems__(list(range(batch)))  # build the hand layer, compile the warp kernel
    single, batched = [], []
    for r in range(rounds):
        ones = list(range((2 * r + 1) * batch, (2 * r + 2) * batch))
        together = [i + batch for i in ones]
        single.append(_cpu(lambda ones=ones: [hands[i] for i in ones]))
        batched.append(_cpu(lambda together=together: hands.__getitems__(together)))
    return (1000 * statistics.median(single) / batch, 1000 * statistics.median(batched) / batch)


def step_ms(preset: str, batch: int, rounds: int) -> float:
    torch.manual_seed(0)
    model = build_model(preset, head="deterministic")
    optimiser = torch.optim.AdamW(model.parameters(), 1e-4)
    images = torch.randn(batch, 3, 128, 128)

    def step() -> None:
        output = model(images)
        loss = output.joints_m.abs().sum() + output.joints_2d_crop.abs().sum()
        optimiser.zero_grad()
        loss.backward()
        optimiser.step()

    step()
    return 1000 * statistics.median(_cpu(step) for _ in range(rounds))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--rounds", type=int, default=3)
    parser.add_argument("--batch", type=int, default=32)
    args = parser.parse_args()
    torch.set_num_threads(1)
    print(f"{platform.machine()}, {os.cpu_count()} CPUs, torch {torch.__version__}, "
          f"load {os.getloadavg()[0]:.1f}")  # fmt: skip
    single, batched = render_ms(args.batch, args.rounds)
    print(f"rendered hand, read one by one: {single:.2f} ms CPU; as a batch: {batched:.2f} ms"
          f" ({single / batched:.2f}x)")  # fmt: skip
    vit, cnn, wide = (step_ms(p, args.batch, args.rounds) for p in ("tiny", "tiny-cnn", "wide-cnn"))
    print(
        f"training step, batch {args.batch}: tiny {vit:.0f} ms CPU, tiny-cnn {cnn:.0f} ms"
        f" ({cnn / vit:.2f}x), wide-cnn {wide:.0f} ms ({wide / cnn:.2f}x tiny-cnn's);"
        f" rendering its batch: {batched * args.batch:.0f} ms"
    )
    print(f"load {os.getloadavg()[0]:.1f} at the end")


if __name__ == "__main__":
    main()
