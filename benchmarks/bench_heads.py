"""Forward+backward time and peak memory of each uncertainty head with its loss.

Run from the repository root (about 4 minutes for 3 rounds on a loaded 2-core machine)::

    .venv/bin/python benchmarks/bench_heads.py --rounds 3 --out benchmarks/RESULTS_heads.md

A step is ``make_head(kind, 1024)`` (mean regressed, Table 1's layout, the same mean readout
and L1 mean loss for every head) + :class:`handuq.uncertainty.losses.UncertaintyLoss` +
``backward()`` on
a batch of 64, for out-dim 63 (21 joints) and 2334 (778 vertices), N in {1, 25} and MC vs
closed-form MSE; "masked" passes a joint mask of ones, as training does (it selects the
fused MSE's draws path instead of its Gram path).

Time: CPU time (``time.process_time``) of one step on one thread, which other processes'
load inflates less than wall-clock time. Each round is one fresh process per out-dim that
builds every case, runs ``--warmup`` untimed steps of each, then ``--repeats`` passes over
all cases, the order reversed on every other pass, so the cases are timed side by side and
a burst of load hits them alike. A case's time is its median step; its ratio to Diagonal is
taken within the round, and the table gives the medians over rounds. At out-dim 63 the same
passes also time the pieces of ours' extra cost (the normals alone, the fused MSE with its
normals, one matmul of the draws' shape) and ours' N=25 MC step with the MSE computed from the
draws themselves, as it was before the fused path.

Peak memory is the growth of the peak resident set (``ru_maxrss``) over ``--memory-steps``
steps in a fresh process per case: activations, gradients and workspace of a step
(parameters and inputs are allocated before the baseline). The Full head at out-dim 2334 is
not run (2.8 G parameters, 11 GB in float32); its needs are computed instead.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import resource
import statistics
import subprocess
import sys
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass
from pathlib import Path

import torch

from handuq.fileio import atomic_open
from handuq.topology import OUT_DIM, VERTEX_OUT_DIM
from handuq.uncertainty.heads import make_head, parameter_count
from handuq.uncertainty.losses import (
    LAMBDA_MSE,
    LAMBDA_NLL,
    UncertaintyLoss,
    _sample_mse_of_draws,
    paper_nll,
)
from handuq.uncertainty.sample_mse import shared_linear_sample_mse

BATCH = 64
IN_FEATURES = 1024
GIB = 1024**3
LARGE_REPEATS_DIVISOR = 10  # out-dim 2334 steps cost 20-300x more: fewer passes


@dataclass(frozen=True)
class Case:
    kind: str
    out_dim: int
    num_samples: int
    mse: str
    masked: bool = False

    @property
    def label(self) -> str:
        if not self.kind.startswith("ours"):
            return self.kind
        return f"{self.kind} N={self.num_samples} {self.mse}" + (" masked" if self.masked else "")


def cases(out_dim: int) -> list[Case]:
    """Every measured case at ``out_dim``; N and the MSE mode only matter for ours."""
    out = [Case(kind, out_dim, 1, "mc") for kind in ("deterministic", "diagonal", "full")]
    if out_dim == VERTEX_OUT_DIM:
        out = out[:2]
    for kind in ("ours", "ours_wo_linear"):
        for num_samples in (1, 25):
            for mse in ("mc", "closed_form"):
                out.append(Case(kind, out_dim, num_samples, mse))
    out.append(Case("ours", out_dim, 25, "mc", masked=True))
    return out


def _peak_rss_bytes() -> int:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024  # Linux: KiB


UncertaintyTerm = Callable[..., torch.Tensor]  # (dist, target, mask, N, generator) -> scalar


def make_step(
    case: Case, uncertainty_term: UncertaintyTerm | None = None
) -> tuple[Callable[[], None], torch.nn.Module]:
    """One forward+backward of ``case``'s head and loss on fixed inputs; and the head.

    ``uncertainty_term`` replaces ``UncertaintyLoss(mse=case.mse)(...)["loss"]``.
    """
    torch.manual_seed(0)
    head = make_head(case.kind, IN_FEATURES, out_dim=case.out_dim)
    loss_fn = UncertaintyLoss(num_samples=case.num_samples, mse=case.mse)
    features = torch.randn(BATCH, IN_FEATURES)
    target = 0.01 * torch.randn(BATCH, case.out_dim // 3, 3)
    mask = torch.ones(BATCH, case.out_dim // 3) if case.masked else None
    generator = torch.Generator().manual_seed(0)

    def step() -> None:
        mean, dist = head(features)
        if uncertainty_term is None:
            uncertainty = loss_fn(dist, target, mask, generator=generator)["loss"]
        else:
            uncertainty = uncertainty_term(dist, target, mask, case.num_samples, generator)
        ((mean - target).abs().sum() + uncertainty).backward()
        head.zero_grad(set_to_none=False)

    return step, head


def _loss_through_draws(dist, target, mask, num_samples, generator) -> torch.Tensor:
    """The paper's loss with the MSE computed from the draws (before the fused path)."""
    full_mask = torch.ones(target.shape[:2]) if mask is None else mask
    mse = _sample_mse_of_draws(dist, target, full_mask, num_samples, generator)
    return LAMBDA_NLL * paper_nll(dist, target, mask).sum() + LAMBDA_MSE * mse.sum()


def _pieces(num_samples: int = 25, dim: int = OUT_DIM) -> dict[str, Callable[[], None]]:
    """Parts of ours' N=25 MC step at out-dim 63 and its former path, timed beside the steps."""
    generator = torch.Generator().manual_seed(0)
    residual = (0.01 * torch.randn(BATCH, dim)).requires_grad_()
    log_var = (-7.0 + torch.randn(BATCH, dim)).requires_grad_()
    weight = (torch.randn(dim, dim) / dim**0.5).requires_grad_()
    rows = torch.randn(num_samples * BATCH, dim)
    frozen = weight.detach()

    def fused_mse() -> None:
        mse = shared_linear_sample_mse(residual, log_var, weight, num_samples, None, generator)
        mse.sum().backward()

    return {
        f"normals: torch.randn({num_samples}, {BATCH}, {dim})": lambda: torch.randn(
            (num_samples, BATCH, dim), generator=generator
        ),
        "fused MSE fwd+bwd, normals included": fused_mse,
        "ours N=25 mc step, MSE from the draws (before)": make_step(
            Case("ours", dim, num_samples, "mc"), _loss_through_draws
        )[0],
        f"one ({num_samples * BATCH}, {dim}) @ ({dim}, {dim}) matmul": lambda: rows @ frozen.mT,
    }


def time_round(out_dim: int, warmup: int, repeats: int) -> dict:
    """Median CPU time (ms) of every case (and piece) at ``out_dim``, timed side by side."""
    torch.set_num_threads(1)
    timed: dict[str, Callable[[], None]] = {}
    params: dict[str, int] = {}
    for case in cases(out_dim):
        step, head = make_step(case)
        timed[case.label] = step
        params[case.label] = parameter_count(head.parameters())
    if out_dim == OUT_DIM:
        timed.update(_pieces())
    order = list(timed)
    for name in order:
        for _ in range(warmup):
            timed[name]()
    times: dict[str, list[float]] = {name: [] for name in order}
    for i in range(repeats):
        for name in order if i % 2 == 0 else reversed(order):
            start = time.process_time()
            timed[name]()
            times[name].append(time.process_time() - start)
    return {
        "time_ms": {name: 1e3 * statistics.median(t) for name, t in times.items()},
        "params": params,
        "load": os.getloadavg()[0],
    }


def memory_case(case: Case, steps: int) -> float:
    """Peak-RSS growth (MiB) over ``steps`` steps of ``case`` in this (fresh) process."""
    torch.set_num_threads(1)
    step, _ = make_step(case)
    baseline = _peak_rss_bytes()
    for _ in range(steps):
        step()
    return (_peak_rss_bytes() - baseline) / 2**20


def full_head_needs(out_dim: int, batch: int = BATCH, in_features: int = IN_FEATURES) -> dict:
    """What the Full head needs in float32 at ``out_dim``, computed, not run."""
    outputs = out_dim + out_dim * (out_dim + 1) // 2  # mean + precision Cholesky entries
    params = (in_features + 1) * outputs
    weights = 4 * params
    activations = 4 * batch * (outputs + 2 * out_dim * out_dim)  # readout, L, its gradient
    forward = 4 * batch * (outputs + out_dim * out_dim)  # readout and L, no gradients
    return {
        "out_dim": out_dim,
        "params": params,
        "weights_gib": weights / GIB,
        "train_gib": (4 * weights + activations) / GIB,  # weights, grads, 2 AdamW moments
        "activations_gib": activations / GIB,
        "inference_gib": (weights + forward) / GIB,
    }


def _machine() -> str:
    cpu = platform.processor() or platform.machine()
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                cpu = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    return f"{cpu}; torch {torch.__version__}; 1 thread; Python {platform.python_version()}"


def format_results(rounds: dict[int, list[dict]], memory: dict[str, float], command: str) -> str:
    """The Markdown report: per out-dim tables, ours' cost pieces, the Full head's needs."""
    loads = [r["load"] for out_dim_rounds in rounds.values() for r in out_dim_rounds]
    lines = [
        f"Command: `{command}`",
        "",
        f"Machine: {_machine()} (CPU only, shared by other jobs); 1-minute load average"
        f" {min(loads):.2f}-{max(loads):.2f} at the end of the timing rounds.",
        "",
        f"Batch {BATCH}, in_features {IN_FEATURES}, mean regressed by the head (Table 1's layout),",
        "loss = L1 on the mean (stand-in for L_DETER) + UncertaintyLoss (paper NLL, given MSE).",
        "Time: CPU time of one step on one thread, median of the steps; every case of an",
        "out-dim timed side by side in one process (order reversed every other pass),",
        f"{len(next(iter(rounds.values())))} rounds (fresh processes); time and x Diagonal are",
        "the medians over rounds of the per-round values, ratios taken within a round. Peak:",
        "growth of the peak RSS over the steps of a fresh process per case.",
        "",
    ]
    diagonal_ms = 0.0
    for out_dim, out_dim_rounds in rounds.items():
        labels = [case.label for case in cases(out_dim)]

        def median_of(name: str, rs: list[dict] = out_dim_rounds) -> float:
            return statistics.median(r["time_ms"][name] for r in rs)

        def ratio_of(name: str, rs: list[dict] = out_dim_rounds) -> float:
            return statistics.median(r["time_ms"][name] / r["time_ms"]["diagonal"] for r in rs)

        diag_mib = memory[f"{out_dim} diagonal"]
        lines += [
            f"### out-dim {out_dim}",
            "",
            "| head | params | time (ms) | x Diagonal | peak (MiB) | x Diagonal |",
            "|---|---:|---:|---:|---:|---:|",
        ]
        for label in labels:
            mib = memory[f"{out_dim} {label}"]
            lines.append(
                f"| {label} | {out_dim_rounds[0]['params'][label]:,} | {median_of(label):.2f} |"
                f" {ratio_of(label):.2f} | {mib:.1f} | {mib / max(diag_mib, 1e-9):.2f} |"
            )
        lines.append("")
        if out_dim != OUT_DIM:
            continue
        diagonal_ms = median_of("diagonal")
        pieces = [n for n in out_dim_rounds[0]["time_ms"] if n not in labels]
        lines += [
            f"Pieces of ours' N=25 MC step at out-dim {out_dim}, timed in the same passes:",
            "",
            "| piece | time (ms) | x Diagonal's whole step |",
            "|---|---:|---:|",
        ]
        lines += [f"| {n} | {median_of(n):.3f} | {ratio_of(n):.2f} |" for n in pieces]
        lines.append("")
        ours, closed = ratio_of("ours N=25 mc"), ratio_of("ours N=25 closed_form")
        lines.append(
            f"Target (ours <= 1.2x Diagonal at out-dim {out_dim}): the paper's default, N=25 MC,"
            f" costs {ours:.2f}x ({'met' if ours <= 1.2 else 'not met'}); the closed-form MSE"
            f" costs {closed:.2f}x ({'met' if closed <= 1.2 else 'not met'}); Diagonal's step"
            f" {diagonal_ms:.2f} ms."
        )
        lines.append("")
    for out_dim in rounds:
        need = full_head_needs(out_dim)
        lines.append(
            f"Full head at out-dim {out_dim} (computed, float32): {need['params']:,} parameters,"
            f" {need['weights_gib']:.3g} GiB of weights. Training with AdamW (weights, gradients,"
            f" 2 moments, activations at batch {BATCH}): {need['train_gib']:.3g} GiB, fits in"
            f" 24 GB: {'yes' if need['train_gib'] * GIB < 24e9 else 'no'}. Inference (weights,"
            f" readout, L): {need['inference_gib']:.3g} GiB, fits in 24 GB:"
            f" {'yes' if need['inference_gib'] * GIB < 24e9 else 'no'}."
        )
        lines.append("")
    return "\n".join(lines)


def _child(*args: str) -> dict:
    result = subprocess.run(
        [sys.executable, __file__, *args], capture_output=True, text=True, check=True
    )
    return json.loads(result.stdout.strip().splitlines()[-1])


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, default=None, help="prepend the report to this file")
    parser.add_argument("--warmup", type=int, default=5)
    parser.add_argument("--repeats", type=int, default=200, help="passes at out-dim 63")
    parser.add_argument("--rounds", type=int, default=3, help="fresh timing processes")
    parser.add_argument("--memory-steps", type=int, default=3)
    parser.add_argument("--date", type=str, default=time.strftime("%Y-%m-%d"))
    parser.add_argument("--child", type=str, default=None, help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.child is not None:  # child process: JSON on stdout
        job = json.loads(args.child)
        if "case" in job:
            print(json.dumps(memory_case(Case(**job["case"]), args.memory_steps)))
        else:
            print(json.dumps(time_round(job["out_dim"], args.warmup, job["repeats"])))
        return 0
    rounds: dict[int, list[dict]] = {OUT_DIM: [], VERTEX_OUT_DIM: []}
    for round_index in range(args.rounds):
        for out_dim in rounds:
            repeats = args.repeats
            if out_dim != OUT_DIM:
                repeats = max(3, repeats // LARGE_REPEATS_DIVISOR)
            job = json.dumps({"out_dim": out_dim, "repeats": repeats})
            rounds[out_dim].append(_child("--child", job, "--warmup", str(args.warmup)))
            ms = rounds[out_dim][-1]["time_ms"]
            print(f"round {round_index} out-dim {out_dim}: diagonal {ms['diagonal']:.2f} ms,"
                  f" ours N=25 mc {ms['ours N=25 mc']:.2f} ms", flush=True)  # fmt: skip
    memory = {}
    for out_dim in rounds:
        for case in cases(out_dim):
            job = json.dumps({"case": asdict(case)})
            steps = ["--memory-steps", str(args.memory_steps)]
            memory[f"{out_dim} {case.label}"] = _child("--child", job, *steps)
    command = "python benchmarks/bench_heads.py " + " ".join(sys.argv[1:])
    section = f"## {args.date}\n\n" + format_results(rounds, memory, command.strip())
    print(section)
    if args.out is not None:
        title = "# Uncertainty heads: forward+backward cost\n\n"
        old = args.out.read_text() if args.out.exists() else ""
        old = old.removeprefix(title)
        with atomic_open(args.out) as f:
            f.write(title + section + "\n" + old)
    return 0


if __name__ == "__main__":
    sys.exit(main())
